"""--engine ray (issues #33, #45): what Ray costs and gives on one machine, and how it scales over nodes.

1. **Embedding throughput**: the same images embedded with ``--engine local`` (this process + 2 decoding
   workers) and ``--engine ray`` with 1 actor of 2 threads and 2 of 1 (a local Ray started for the run; its
   start is timed apart), each at two sizes, so a run's fixed cost (actors started, the model loaded and
   exported in them) and the rate past it are told apart. Nothing cached.
1b. **Scaling**: 1, 2, 4 and 8 actors on a ``ray.cluster_utils.Cluster`` of 1-CPU nodes, with efficiency.
2. **Index build of N synthetic vectors** (clustered, 128-d): IVF trained once on a sample, then every vector
   added in one process, or in S shards filled by Ray tasks and merged. Wall seconds per step, peak memory
   (RSS) of the building process and of each shard task's worker, recall@10 of both against exact search
   (nprobe 16) and whether the two indexes answer the same.
3. **Search latency** at batch 1: the merged index in this process vs its S shards held by Ray actors with
   their top-k merged (``serve --engine ray``).

    python benchmarks/scale_out.py --images 2048 --vectors 1000000 --shards 4
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402

DIM = 128
NPROBE = 16


def peak_rss_mb() -> float:
    """This process's peak resident memory (VmHWM: reset by exec, unlike getrusage's ru_maxrss)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def images(n: int, root: Path) -> Path:
    from placerec.synth.scene import SceneConfig
    from placerec.synth.warehouse import render_dataset

    rows = max(2, n // 6)
    return render_dataset(root, SceneConfig(rows=rows, cols=3, size=160, seed=1), sweeps=2, unlabelled=0, workers=2)


def _timed_embed(model: Any, files: list[Path], geo: Any, opts: Any) -> float:
    from placerec.inference.embed import embed

    t = time.perf_counter()
    embed(model, files, geo, opts)
    return time.perf_counter() - t


def _line(small: int, t_small: float, large: int, t_large: float) -> dict[str, float]:
    """Two runs of one engine at two sizes: the fixed cost of a run (the line's intercept: workers or actors
    started, the model loaded in them) and the rate past it (its slope), beside the rate of each run."""
    per = (t_large - t_small) / (large - small)
    return {"small_s": t_small, "large_s": t_large, "small_img_s": small / t_small, "large_img_s": large / t_large,
            "fixed_s": max(0.0, t_small - small * per), "marginal_img_s": 1 / per}


def embed_rates(data: Path, small: int = 510) -> dict[str, Any]:
    """``--engine local`` against ``--engine ray`` on this box's 2 CPUs, each engine run at two sizes."""
    import ray

    from placerec.core.engine import Engine
    from placerec.data.camera import resolve_geometry
    from placerec.data.manifest import read_manifest
    from placerec.inference.backends import effective_options
    from placerec.inference.options import EmbedOptions
    from placerec.models.embedder import load_model

    m = read_manifest(data / "manifest.csv")
    geo = resolve_geometry(m)
    files = list(m.files)
    model = load_model("efficientnet_lite0", weights="random")
    base = effective_options(model, EmbedOptions(workers=2, cache_dir=None))
    out: dict[str, Any] = {"images": [small, len(files)], "model": "efficientnet_lite0 224 px",
                           "backend": base.backend + ("-bf16" if base.bf16 else "")}
    _timed_embed(model, files[:64], geo, base)  # warm: this process's network and ONNX session
    out["local"] = _line(small, _timed_embed(model, files[:small], geo, base), len(files),
                         _timed_embed(model, files, geo, base))
    t = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    out["ray_start_s"] = time.perf_counter() - t
    for w in (1, 2):  # 1 actor of 2 threads; 2 actors of 1
        opts = EmbedOptions(workers=2, cache_dir=None, backend=base.backend, bf16=base.bf16,
                            engine=Engine("ray", workers=w))
        _timed_embed(model, files[:32], geo, opts)  # Ray's worker processes started, torch imported in them
        out[f"ray_{w}"] = _line(small, _timed_embed(model, files[:small], geo, opts), len(files),
                                _timed_embed(model, files, geo, opts))
    ray.shutdown()
    return out


def scaling(data: Path, actors: tuple[int, ...] = (1, 2, 4, 8)) -> dict[str, Any]:
    """Embedding on a ``ray.cluster_utils.Cluster`` of ``max(actors)`` nodes of 1 CPU and 1 GiB each (a
    raylet and object store per node, as separate machines would have), one actor of one thread per node:
    images/s at each actor count (each run at two sizes, as :func:`_line`), and efficiency = rate /
    (actors x the one-actor rate), of the whole run and past its fixed cost. On a machine with
    fewer cores than actors the nodes share them, which the table says."""
    import os

    import ray
    from ray.cluster_utils import Cluster

    from placerec.core.engine import Engine
    from placerec.data.camera import resolve_geometry
    from placerec.data.manifest import read_manifest
    from placerec.inference.backends import effective_options
    from placerec.inference.options import EmbedOptions
    from placerec.models.embedder import load_model

    m = read_manifest(data / "manifest.csv")
    geo = resolve_geometry(m)
    files = list(m.files)
    model = load_model("efficientnet_lite0", weights="random")
    base = effective_options(model, EmbedOptions(workers=1, cache_dir=None))
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0, "include_dashboard": False})
    for _ in range(max(actors)):
        cluster.add_node(num_cpus=1, memory=1 << 30, object_store_memory=256 << 20)
    ray.init(address=cluster.address, log_to_driver=False)
    cluster.wait_for_nodes()
    out: dict[str, Any] = {"nodes": max(actors), "cores": os.cpu_count(), "images": len(files), "rows": []}
    for w in actors:
        opts = EmbedOptions(workers=1, cache_dir=None, backend=base.backend, bf16=base.bf16,
                            engine=Engine("ray", workers=w))
        _timed_embed(model, files[:16 * w], geo, opts)
        half = len(files) // 2
        out["rows"].append({"actors": w, **_line(half, _timed_embed(model, files[:half], geo, opts), len(files),
                                                 _timed_embed(model, files, geo, opts))})
    one = out["rows"][0]
    for r in out["rows"]:
        r["efficiency"] = r["large_img_s"] / (r["actors"] * one["large_img_s"])
        r["marginal_efficiency"] = r["marginal_img_s"] / (r["actors"] * one["marginal_img_s"])
    ray.shutdown()
    cluster.shutdown()
    return out


def synthetic(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(2000, DIM)).astype(np.float32)
    x = centres[rng.integers(0, len(centres), n)]
    x += 0.35 * rng.normal(size=x.shape).astype(np.float32)
    return x


def _one_process(n: int, factory: str, q: mp.Queue) -> None:
    from placerec.index import sharded

    x = synthetic(n)
    base = peak_rss_mb()
    t = time.perf_counter()
    trained = sharded.train(factory, x)
    t_train = time.perf_counter() - t
    t = time.perf_counter()
    trained.add(x)
    t_add = time.perf_counter() - t
    path = Path(tempfile.mkdtemp()) / "one.faiss"
    import faiss

    faiss.write_index(trained, str(path))
    q.put({"train_s": t_train, "add_s": t_add, "peak_rss_mb": peak_rss_mb(), "vectors_mb": x.nbytes / 2**20,
           "peak_rss_before_build_mb": base, "path": str(path)})


def build(n: int, shards: int, factory: str) -> dict[str, Any]:
    import faiss
    import ray

    from placerec.core.engine import Engine
    from placerec.inference.distributed import build_shards

    ctx = mp.get_context("spawn")
    q: mp.Queue = ctx.Queue()
    p = ctx.Process(target=_one_process, args=(n, factory, q))
    p.start()
    single = q.get()
    p.join()
    one = faiss.read_index(single.pop("path"))

    x = synthetic(n)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, object_store_memory=2 * x.nbytes + (256 << 20))
    t = time.perf_counter()
    res = build_shards(factory, x, Engine("ray", workers=shards))
    wall = time.perf_counter() - t
    driver_peak = peak_rss_mb()
    merged = res["index"]
    qx = synthetic(1000, seed=1)
    flat = faiss.IndexFlatL2(DIM)
    flat.add(x)
    _, truth = flat.search(qx, 10)
    out: dict[str, Any] = {"vectors": n, "dim": DIM, "factory": factory, "shards": shards, "one_process": single,
                           "sharded": {}}
    for name, ix in (("one_process", one), ("sharded", merged)):
        faiss.extract_index_ivf(ix).nprobe = NPROBE
        _, got = ix.search(qx, 10)
        out[name]["recall_at_10_vs_flat"] = float(np.mean([len(set(a) & set(b)) / 10 for a, b in zip(got, truth)]))
    _, a = one.search(qx, 10)
    _, b = merged.search(qx, 10)
    out["same_answers"] = bool((a == b).all())
    out["sharded"].update({"wall_s": wall, **res["timings"],
                           "shard_peak_rss_mb": [r / 2**20 for r in res["timings"]["shard_peak_rss"]],
                           "driver_peak_rss_mb": driver_peak})
    out["sharded"].pop("shard_peak_rss")
    out["latency"] = latency(merged, res["shards"], qx)
    ray.shutdown()
    return out


def latency(merged: Any, shards: list[tuple[int, bytes]], qx: np.ndarray) -> dict[str, float]:
    import faiss
    import ray

    from placerec.index import sharded

    @ray.remote(num_cpus=0)
    class Holder:
        def __init__(self, data: bytes) -> None:
            self.ix = sharded.from_bytes(data)
            faiss.extract_index_ivf(self.ix).nprobe = NPROBE

        def search(self, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
            return self.ix.search(q, k)

    actors = [Holder.remote(d) for _, d in shards]
    ray.get([a.search.remote(qx[:1], 1) for a in actors])
    faiss.omp_set_num_threads(1)
    one, far = [], []
    for i in range(200):
        q = qx[i % len(qx)][None]
        t = time.perf_counter()
        merged.search(q, 10)
        one.append(time.perf_counter() - t)
        t = time.perf_counter()
        sharded.merge_results(ray.get([a.search.remote(q, 10) for a in actors]), 10)
        far.append(time.perf_counter() - t)
    return {"single_p50_ms": 1e3 * float(np.median(one)), "single_p95_ms": 1e3 * float(np.percentile(one, 95)),
            "sharded_p50_ms": 1e3 * float(np.median(far)), "sharded_p95_ms": 1e3 * float(np.percentile(far, 95))}


def table(r: dict[str, Any]) -> str:
    e, b = r["embed"], r["build"]
    one, sh, lat = b["one_process"], b["sharded"], b["latency"]
    small, large = e["images"]

    def row(name: str, r: dict[str, float]) -> str:
        return (f"| {name} | {r['small_img_s']:.1f} | {r['large_img_s']:.1f} | {r['fixed_s']:.1f} | "
                f"{r['marginal_img_s']:.1f} | {r['large_img_s'] / e['local']['large_img_s']:.2f} |")

    lines = [f"Embedding ({e['model']}, backend {e['backend']}, nothing cached) on this box's CPUs, each engine "
             f"run at {small} and {large} images: images/s of each run, the fixed cost of a run and the rate past "
             "it (the line through the two runs), and the larger run's rate against local:", "",
             f"| engine | {small} images, img/s | {large} images, img/s | fixed s | img/s past it | x local |",
             "|---|---|---|---|---|---|",
             row("local (2 decoding workers, the network on all cores)", e["local"]),
             row("ray, 1 actor of 2 threads", e["ray_1"]), row("ray, 2 actors of 1 thread (the default)", e["ray_2"]),
             "", f"Starting a local Ray: {e['ray_start_s']:.1f} s (paid once per run, not in the rows).", ""]
    c = r.get("scaling")
    if c:
        lines += [f"Scaling on a `ray.cluster_utils.Cluster` of {c['nodes']} nodes of 1 CPU and 1 GiB each, one actor "
                  f"of one thread per node, {c['images'] // 2} and {c['images']} images; this machine has "
                  f"{c['cores']} cores, so past {c['cores']} actors the nodes share them:", "",
                  "| actors | img/s | efficiency | img/s past the fixed cost | its efficiency | fixed s |",
                  "|---|---|---|---|---|---|"]
        lines += [f"| {x['actors']} | {x['large_img_s']:.1f} | {x['efficiency']:.2f} | {x['marginal_img_s']:.1f} | "
                  f"{x['marginal_efficiency']:.2f} | {x['fixed_s']:.1f} |" for x in c["rows"]]
        lines.append("")
    lines += [
             f"Index of {b['vectors']:,} synthetic {b['dim']}-d vectors, {b['factory']}, nprobe {NPROBE}:", "",
             "| build | train s | add s | merge s | peak RSS (MB) | recall@10 vs Flat |", "|---|---|---|---|---|---|",
             f"| one process | {one['train_s']:.1f} | {one['add_s']:.1f} | - | {one['peak_rss_mb']:.0f} | "
             f"{one['recall_at_10_vs_flat']:.3f} |",
             f"| {b['shards']} shards on Ray | {sh['train_s']:.1f} | {sh['add_s']:.1f} | {sh['merge_s']:.1f} | driver "
             f"{sh['driver_peak_rss_mb']:.0f}, shard workers "
             f"{', '.join(f'{v:.0f}' for v in sh['shard_peak_rss_mb'])} | {sh['recall_at_10_vs_flat']:.3f} |", "",
             f"The two indexes answer the same: {b['same_answers']}. The vectors alone are {one['vectors_mb']:.0f} MB.",
             "", "Search at batch 1 (200 queries, one thread per index):", "",
             "| index | p50 ms | p95 ms |", "|---|---|---|",
             f"| merged, in process | {lat['single_p50_ms']:.2f} | {lat['single_p95_ms']:.2f} |",
             f"| {b['shards']} shards in Ray actors, top-k merged | {lat['sharded_p50_ms']:.2f} | "
             f"{lat['sharded_p95_ms']:.2f} |"]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--images", type=int, default=2048)
    ap.add_argument("--vectors", type=int, default=1_000_000)
    ap.add_argument("--shards", type=int, default=4)
    ap.add_argument("--factory", default="IVF1024,Flat")
    ap.add_argument("--data", type=Path, default=Path("/tmp/scale_out_images_2k"))
    args = ap.parse_args()
    if not (args.data / "manifest.csv").is_file():
        images(args.images, args.data)
    r = {"machine": machine(), "command": "python benchmarks/scale_out.py " + " ".join(sys.argv[1:]),
         "embed": embed_rates(args.data), "scaling": scaling(args.data), "build": build(args.vectors, args.shards, args.factory)}
    print(write("scale_out", r, table(r)).read_text())


if __name__ == "__main__":
    main()
