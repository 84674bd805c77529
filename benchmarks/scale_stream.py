"""A map the driver never holds (issue #45): an IVF-PQ index of N synthetic vectors built in shards by Ray
workers that read their own part files and write their own shards, merged on disk, searched.

1. **Parts**: N clustered 128-d vectors written as P ``.npy`` part files by Ray tasks (generated in blocks,
   so no process holds a part either); kept between runs.
2. **Build** (:func:`placerec.inference.distributed.stream_shards`): the quantiser trained in the driver on
   64 rows per list drawn from the parts, one task per part filling its shard and writing it beside its
   record; then :func:`placerec.index.sharded.merge_on_disk` (Faiss's ``merge_ondisk``: one on-disk
   inverted-lists file). Wall seconds per step and the driver's peak RSS (VmHWM) after each.
3. **Answers**: recall@10 of the merged index (nprobe 16 and 64) against exact search over every part
   (each part searched exactly in its own task, the top-k merged), on 200 queries; with
   ``--one-process`` also whether one process adding every vector to the same quantiser answers the same.
4. **Search latency** at batch 1, one thread: the merged on-disk index in this process, and the shards
   held by Ray actors with their top-k merged (``serve --engine ray``'s way).

    python benchmarks/scale_stream.py --work /tmp/stream --vectors 10000000 --parts 8
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402

DIM = 128
CENTRES = 2000
GEN_BLOCK = 262144


def rss_mb(field: str = "VmHWM") -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")


def gen_part(path: str, rows: int, seed: int) -> str:
    """One part file of clustered vectors, written in blocks through a memory map (Ray task body)."""
    centres = np.random.default_rng(0).normal(size=(CENTRES, DIM)).astype(np.float32)
    rng = np.random.default_rng(1000 + seed)
    tmp = path + ".tmp.npy"
    out = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float32, shape=(rows, DIM))
    for a in range(0, rows, GEN_BLOCK):
        b = min(rows, a + GEN_BLOCK)
        out[a:b] = centres[rng.integers(0, CENTRES, b - a)] + 0.35 * rng.normal(size=(b - a, DIM)).astype(np.float32)
    out.flush()
    del out
    Path(tmp).rename(path)
    return path


def queries(n: int) -> np.ndarray:
    centres = np.random.default_rng(0).normal(size=(CENTRES, DIM)).astype(np.float32)
    rng = np.random.default_rng(99)
    return (centres[rng.integers(0, CENTRES, n)] + 0.35 * rng.normal(size=(n, DIM))).astype(np.float32)


def exact_part(path: str, first_id: int, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Exact top-k of one part, read in blocks (Ray task body)."""
    import faiss

    from placerec.index import sharded

    v = np.load(path, mmap_mode="r")
    parts = []
    for a in range(0, len(v), GEN_BLOCK):
        flat = faiss.IndexFlatL2(DIM)
        flat.add(np.ascontiguousarray(v[a: a + GEN_BLOCK]))
        d, i = flat.search(q, k)
        parts.append((d, np.where(i < 0, -1, i + first_id + a)))
    return sharded.merge_results(parts, k)


def one_process(trained: bytes, parts: list[tuple[str, int]], q: np.ndarray, nprobe: int) -> dict[str, Any]:
    """Ray task body: every part added to one copy of the quantiser, then the same search."""
    import faiss

    from placerec.index import sharded

    index = sharded.from_bytes(trained)
    first = 0
    for path, count in parts:
        v = np.load(path, mmap_mode="r")
        step = sharded.block_rows(v.shape[1])
        for a in range(0, count, step):
            block = np.ascontiguousarray(v[a: a + step])
            index.add_with_ids(block, np.arange(first + a, first + a + len(block), dtype=np.int64))
        first += count
    faiss.extract_index_ivf(index).nprobe = nprobe
    d, i = index.search(q, 10)
    return {"ids": i, "dist": d}


def merge_task(trained: bytes, files: list[str], path: str) -> None:
    """Ray task body: :func:`placerec.index.sharded.merge_on_disk` (nothing sent back)."""
    from placerec.index import sharded

    sharded.merge_on_disk(trained, [Path(f) for f in files], Path(path))


def recall(got: np.ndarray, truth: np.ndarray) -> float:
    return float(np.mean([len(set(a) & set(b)) / truth.shape[1] for a, b in zip(got, truth)]))


def run(args: argparse.Namespace) -> dict[str, Any]:
    import faiss
    import ray

    from placerec.core.engine import Engine
    from placerec.index import sharded
    from placerec.inference.distributed import stream_shards

    work = args.work
    part_dir = work / "parts"
    part_dir.mkdir(parents=True, exist_ok=True)
    bounds = np.linspace(0, args.vectors, args.parts + 1).astype(int)
    parts = [(str(part_dir / f"{i:03d}.npy"), int(b - a)) for i, (a, b) in enumerate(zip(bounds[:-1], bounds[1:]))]
    out: dict[str, Any] = {"vectors": args.vectors, "dim": DIM, "parts": args.parts, "factory": args.factory,
                           "driver_rss_mb": {"start": rss_mb("VmRSS")}}
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, object_store_memory=256 << 20)
    out["driver_rss_mb"]["ray_started"] = rss_mb("VmRSS")
    t = time.perf_counter()
    gen = ray.remote(num_cpus=1)(gen_part)
    ray.get([gen.remote(p, c, i) for i, (p, c) in enumerate(parts) if not Path(p).is_file()])
    out["generate_s"] = time.perf_counter() - t
    index_dir = work / "map"
    if args.fresh and index_dir.exists():
        shutil.rmtree(index_dir)
    t = time.perf_counter()
    res = stream_shards(args.factory, parts, index_dir, Engine("ray", workers=2))
    out["build_s"] = time.perf_counter() - t
    out["timings"] = {k: v for k, v in res["timings"].items() if k != "shard_peak_rss"}
    out["shard_worker_peak_rss_mb"] = [round(v / 2**20) for v in res["timings"]["shard_peak_rss"]]
    out["shards_kept"] = res["kept"]
    out["driver_rss_mb"]["after_build"] = rss_mb("VmRSS")
    files = [index_dir / r["file"] for r in res["records"]]
    merged_path = index_dir / "index.faiss"
    for f in (merged_path, merged_path.with_suffix(".ivfdata")):
        f.unlink(missing_ok=True)
    t = time.perf_counter()  # merged by a worker too: the shards' lists are mapped there, not here
    ray.get(ray.remote(num_cpus=1)(merge_task).remote(res["trained"], [str(f) for f in files], str(merged_path)))
    out["merge_s"] = time.perf_counter() - t
    out["driver_peak_build_mb"] = rss_mb("VmHWM")
    out["on_disk_mb"] = {"shards": round(sum(f.stat().st_size for f in files) / 2**20),
                         "merged_index": round(merged_path.stat().st_size / 2**20),
                         "merged_ivfdata": round(merged_path.with_suffix(".ivfdata").stat().st_size / 2**20),
                         "parts": round(sum(Path(p).stat().st_size for p, _ in parts) / 2**20)}
    out["driver_rss_mb"]["after_merge"] = rss_mb("VmRSS")
    q = queries(200)
    t = time.perf_counter()
    ex = ray.remote(num_cpus=1)(exact_part)
    firsts = [int(a) for a in bounds[:-1]]
    _, truth = sharded.merge_results(ray.get([ex.remote(p, f, q, 10) for (p, _), f in zip(parts, firsts)]), 10)
    out["exact_s"] = time.perf_counter() - t
    index = faiss.read_index(str(merged_path))  # its inverted lists stay on disk, mapped
    out["driver_rss_mb"]["index_open"] = rss_mb("VmRSS")
    ivf = faiss.extract_index_ivf(index)
    out["recall_at_10"] = {}
    answers = {}
    for nprobe in (16, 64):
        ivf.nprobe = nprobe
        d, i = index.search(q, 10)
        answers[nprobe] = (d, i)
        out["recall_at_10"][f"nprobe_{nprobe}"] = recall(i, truth)
    if args.one_process:
        one = ray.get(ray.remote(num_cpus=1)(one_process).remote(res["trained"], parts, q, 16))
        out["same_answers_as_one_process"] = bool((one["ids"] == answers[16][1]).all()
                                                  and np.array_equal(one["dist"], answers[16][0]))
    faiss.omp_set_num_threads(1)
    ivf.nprobe = 16
    lat = []
    for j in range(200):
        t = time.perf_counter()
        index.search(q[j: j + 1], 10)
        lat.append(time.perf_counter() - t)

    @ray.remote(num_cpus=0)
    class Holder:
        def __init__(self, path: str) -> None:
            faiss.omp_set_num_threads(1)
            self.ix = faiss.read_index(path)
            faiss.extract_index_ivf(self.ix).nprobe = 16

        def search(self, x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
            return self.ix.search(x, k)

    actors = [Holder.remote(str(f)) for f in files]
    ray.get([a.search.remote(q[:1], 1) for a in actors])
    far = []
    for j in range(200):
        t = time.perf_counter()
        _, got = sharded.merge_results(ray.get([a.search.remote(q[j: j + 1], 10) for a in actors]), 10)
        far.append(time.perf_counter() - t)
        if j == 0:
            out["sharded_same_as_merged"] = bool((got == answers[16][1][:1]).all())
    out["latency_ms"] = {"merged_on_disk_p50": 1e3 * float(np.median(lat)),
                         "merged_on_disk_p95": 1e3 * float(np.percentile(lat, 95)),
                         "shards_in_actors_p50": 1e3 * float(np.median(far)),
                         "shards_in_actors_p95": 1e3 * float(np.percentile(far, 95))}
    ray.shutdown()
    out["driver_peak_rss_mb"] = rss_mb("VmHWM")
    return out


def table(r: dict[str, Any]) -> str:
    b = r["build"]
    rss = b["driver_rss_mb"]
    lines = [f"{b['vectors']:,} synthetic {b['dim']}-d vectors in {b['parts']} part files, {b['factory']}, "
             "streamed (no vector passes through the driver):", "",
             "| step | wall s |", "|---|---|",
             f"| parts written by Ray tasks | {b['generate_s']:.1f} |",
             f"| quantiser trained (driver, 64 rows a list) | {b['timings']['train_s']:.1f} |",
             f"| shards filled and written by Ray tasks ({b['shards_kept']} kept from an earlier run) | "
             f"{b['timings']['fill_s']:.1f} |",
             f"| merged on disk (merge_ondisk, in a Ray task) | {b['merge_s']:.1f} |", "",
             f"Driver peak RSS over the build (parts, training, shards, merge): **{b['driver_peak_build_mb']:.0f} MB**; "
             f"over the whole run, the search with the merged index open in the driver included: "
             f"{b['driver_peak_rss_mb']:.0f} MB (VmHWM; RSS at start "
             f"{rss['start']:.0f}, Ray started {rss['ray_started']:.0f}, after the build {rss['after_build']:.0f}, "
             f"after the merge {rss['after_merge']:.0f}, merged index open {rss['index_open']:.0f} MB). Shard "
             f"workers' peak RSS: {', '.join(str(v) for v in b['shard_worker_peak_rss_mb'])} MB. On disk: parts "
             f"{b['on_disk_mb']['parts']:,} MB, shards {b['on_disk_mb']['shards']} MB, merged index "
             f"{b['on_disk_mb']['merged_index']} MB + inverted lists {b['on_disk_mb']['merged_ivfdata']} MB.", "",
             f"recall@10 against exact search (200 queries): nprobe 16 {b['recall_at_10']['nprobe_16']:.3f}, "
             f"nprobe 64 {b['recall_at_10']['nprobe_64']:.3f}."]
    if "same_answers_as_one_process" in b:
        lines.append(f"One process adding every vector to the same quantiser answers the same (ids and distances, "
                     f"nprobe 16): {b['same_answers_as_one_process']}.")
    lat = b["latency_ms"]
    lines += ["", "Search at batch 1, nprobe 16, one thread per index (200 queries):", "",
              "| index | p50 ms | p95 ms |", "|---|---|---|",
              f"| merged, on disk, this process | {lat['merged_on_disk_p50']:.2f} | {lat['merged_on_disk_p95']:.2f} |",
              f"| {b['parts']} shards in Ray actors, top-k merged | {lat['shards_in_actors_p50']:.2f} | "
              f"{lat['shards_in_actors_p95']:.2f} |", "",
              f"The actors' merged top-k equals the merged index's: {b['sharded_same_as_merged']}."]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, required=True, help="parts and the map (kept: a rerun resumes)")
    ap.add_argument("--vectors", type=int, default=10_000_000)
    ap.add_argument("--parts", type=int, default=8)
    ap.add_argument("--factory", default="IVF4096,PQ16")
    ap.add_argument("--one-process", action="store_true", help="also build in one process and compare answers")
    ap.add_argument("--fresh", action="store_true", help="rebuild the shards (the parts are kept)")
    ap.add_argument("--name", default="scale_stream")
    args = ap.parse_args()
    r = {"machine": machine(), "command": "python benchmarks/scale_stream.py " + " ".join(sys.argv[1:]),
         "build": run(args)}
    print(write(args.name, r, table(r)).read_text())


if __name__ == "__main__":
    main()
