"""Speed where users wait, as ratios to anchors measured in the same run (issue: fast on a CPU).

    python benchmarks/perf.py                 # 100k references for search (about 10 minutes)
    python benchmarks/perf.py --large         # adds 1M references (HNSW build: long)

Figures (see benchmarks/README.md):
- embedding throughput: ResNet18 224 px batch 32, placerec's default backend vs ONNX Runtime
  and vs eager torch fp32 / bf16;
- indexing end to end: 1440 px JPEG -> index, vs 1 / (t_preprocess / workers + t_embed);
- exact search, single query: p50 vs the memory-bandwidth bound N x d x 4 / read bandwidth;
- approximate search: --factory auto's recall@5 vs Flat and p50, on clustered descriptors
  with noisy revisits;
- query end to end (1k references): p50 vs decode + embed at batch 1;
- memory: bytes per reference of Flat and HNSW32.

Writes benchmarks/results/perf.{json,md}.
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import faiss
import numpy as np
import torch

from placerec.core.cpus import cpu_count  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, timeit, write  # noqa: E402

from placerec.data.camera import resolve_geometry
from placerec.data.manifest import read_manifest, write_manifest  # noqa: E402
from placerec.data.omni import load_and_preprocess, reduce_factor  # noqa: E402
from placerec.index.store import PlaceIndex
from placerec.inference.backends import run_model
from placerec.inference.build import build_index  # noqa: E402
from placerec.inference.embed import embed_manifest, timed_input
from placerec.inference.options import EmbedOptions
from placerec.inference.query import IndexLocalizer  # noqa: E402
from placerec.models.embedder import load_model  # noqa: E402
from placerec.synth.scene import SceneConfig
from placerec.synth.warehouse import render_dataset

CORES = cpu_count()


def med(ts: list[float]) -> float:
    return float(np.median(ts))


def bench(fn, n: int, warm: int = 1) -> list[float]:  # type: ignore[no-untyped-def]
    return timeit(fn, repeat=n, warmup=warm)


def embedding(res: dict, rows: list[str]) -> None:
    import onnxruntime as ort

    from placerec.inference import onnx_backend

    torch.set_num_threads(CORES)
    m = load_model("resnet18", input_size=224)
    x = torch.randn(32, 3, 224, 224)
    path = Path(tempfile.mkdtemp()) / "r18.onnx"
    onnx_backend.export_onnx(m, path)
    so = ort.SessionOptions()
    so.intra_op_num_threads = CORES
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    xn = x.numpy()
    t_ort = med(bench(lambda: sess.run(None, {"images": xn}), 5))
    m.embedder.to(memory_format=torch.channels_last)
    xc = x.contiguous(memory_format=torch.channels_last)

    def eager(bf16: bool) -> None:
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            m.embedder(xc)

    t_fp32 = med(bench(lambda: eager(False), 5))
    t_bf16 = med(bench(lambda: eager(True), 3))
    from placerec.inference.backends import effective_options

    opts = effective_options(m, EmbedOptions(cache_dir=Path(tempfile.mkdtemp())))  # the default path: auto
    t_default = med(bench(lambda: run_model(m, x, opts), 5))
    r = {"onnxruntime_ips": 32 / t_ort, "torch_fp32_ips": 32 / t_fp32, "torch_bf16_ips": 32 / t_bf16,
         "placerec_default_ips": 32 / t_default, "ratio_default_vs_ort": t_ort / t_default,
         "ratio_torch_fp32_vs_ort": t_ort / t_fp32}
    res["embedding"] = r
    rows.append(f"| embedding throughput, ResNet18 224 px, batch 32 | {r['placerec_default_ips']:.1f} img/s "
                f"(default backend auto: {'torch-bf16' if opts.bf16 else opts.backend}) | ONNX Runtime {r['onnxruntime_ips']:.1f} img/s; eager torch fp32 "
                f"{r['torch_fp32_ips']:.1f}, bf16 {r['torch_bf16_ips']:.1f} | {r['ratio_default_vs_ort']:.2f} "
                f"(target >= 0.85) |")


def indexing(res: dict, rows: list[str], tmp: Path) -> None:
    cfg = SceneConfig(size=1440, rows=10)
    render_dataset(tmp / "big", cfg, sweeps=1, unlabelled=0, workers=CORES, quality=90)
    man = read_manifest(tmp / "big" / "manifest.csv")
    geo = resolve_geometry(man)
    m = load_model("resnet18", input_size=224)
    files = man.files
    red = reduce_factor(geo, 224)
    t_pre = med(bench(lambda: [load_and_preprocess(f, geo, 224, m.config.mean, m.config.std) for f in files[:10]], 3)) / 10
    x = torch.randn(32, 3, 224, 224)
    opts = EmbedOptions(workers=CORES, cache_dir=None)
    t_emb = med(bench(lambda: run_model(m, x, opts), 3)) / 32
    bound = 1.0 / (t_pre / CORES + t_emb)
    t = time.perf_counter()
    emb, _ = embed_manifest(m, man, geo, opts)
    PlaceIndex.build(emb, [{"path": str(f)} for f in files], ["path"])
    ips = len(files) / (time.perf_counter() - t)
    res["indexing"] = {"images": len(files), "t_preprocess_ms": t_pre * 1e3, "t_embed_ms": t_emb * 1e3,
                       "jpeg_reduce_factor": red, "bound_ips": bound, "ips": ips, "ratio": ips / bound}
    rows.append(f"| indexing end to end, 1440 px JPEG -> ResNet18 224 px -> Flat ({len(files)} images) | "
                f"{ips:.1f} img/s | 1 / (t_pre/{CORES} + t_embed) = {bound:.1f} img/s (t_pre {t_pre * 1e3:.1f} ms "
                f"with 1/{red} JPEG decode, t_embed {t_emb * 1e3:.1f} ms) | {ips / bound:.2f} (target >= 0.85) |")


class Bandwidth:
    """Read bandwidth (bytes/s) of all cores: each core's thread takes a BLAS dot product of its share of
    a 256 MB vector with itself, one BLAS thread each (OpenBLAS runs one ``sdot`` on one core, which read
    15 of the 29 GB/s two cores read together on a 2-core Xeon: the anchor until this version).

    Memory bandwidth on a shared virtual machine drifts by up to 2x within minutes (measured), so
    :meth:`probe` is called between the searches it is the anchor of, and the ratio is taken of medians.
    """

    def __init__(self) -> None:
        from concurrent.futures import ThreadPoolExecutor

        from threadpoolctl import threadpool_limits

        self.a = np.ones(64 * 1024 * 1024, np.float32)
        self.parts = np.array_split(self.a, CORES)
        self.pool = ThreadPoolExecutor(CORES)
        self.limit = threadpool_limits
        self.samples: list[float] = []
        for _ in range(2):
            self.probe()
        self.samples.clear()

    def probe(self) -> float:
        with self.limit(1, user_api="blas"):
            t = time.perf_counter()
            list(self.pool.map(lambda h: np.dot(h, h), self.parts))
            bw = self.a.nbytes / (time.perf_counter() - t)
        self.samples.append(bw)
        return bw

    @property
    def median(self) -> float:
        return float(np.median(self.samples))


def descriptors(n: int, d: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Low-intrinsic-dimension descriptors: places on a 16-d manifold embedded in d dims, and
    queries that revisit places with noise (as real revisits do)."""
    rng = np.random.default_rng(seed)
    basis = rng.normal(size=(16, d)).astype(np.float32)
    z = rng.normal(size=(n, 16)).astype(np.float32)
    xb = z @ basis + 0.3 * rng.normal(size=(n, d)).astype(np.float32)
    xb /= np.linalg.norm(xb, axis=1, keepdims=True)
    qi = rng.integers(0, n, 200)
    xq = (z[qi] + 0.1 * rng.normal(size=(200, 16)).astype(np.float32)) @ basis
    xq += 0.3 * rng.normal(size=(200, d)).astype(np.float32)
    xq /= np.linalg.norm(xq, axis=1, keepdims=True)
    return np.ascontiguousarray(xb), np.ascontiguousarray(xq)


def interleaved(bw: Bandwidth, fns: dict[str, Callable[[int], object]], rounds: int = 4, block: int = 10
                ) -> dict[str, float]:
    """p50 seconds of each ``fn(i)`` (query i): blocks of ``block`` queries per function in turn, each
    after a bandwidth probe and two untimed queries. Blocks, not alternating queries: numpy's BLAS,
    torch and Faiss each keep their own threads spinning for a while after a call, and the next
    library's call then shares the cores with them (3-5x slower, measured)."""
    times: dict[str, list[float]] = {name: [] for name in fns}
    for r in range(rounds):
        for name, fn in fns.items():
            time.sleep(0.2)  # the previous library's threads stop spinning
            bw.probe()
            fn(0), fn(1)
            for i in range(block):
                t = time.perf_counter()
                fn(r * block + i)
                times[name].append(time.perf_counter() - t)
    return {name: float(np.median(v)) for name, v in times.items()}


def recall5(gt: np.ndarray, got: np.ndarray) -> float:
    return float(np.mean([len(set(a.tolist()) & set(b.tolist())) / 5 for a, b in zip(gt, got)]))


def search(res: dict, rows: list[str], sizes: list[int]) -> None:
    bw = Bandwidth()
    d = 512
    res["search"] = {}
    for n in sizes:
        xb, xq = descriptors(n, d)
        refs = [{"path": str(i)} for i in range(n)]
        flat = PlaceIndex.build(xb, refs, ["path"], "Flat")
        half = PlaceIndex.build(xb, refs, ["path"], "SQbf16")
        faiss.omp_set_num_threads(CORES)
        for i in range(3):  # warm: the bf16 store times its two paths and moves its codes on first use
            flat.search(xq[i:i + 1], 5), half.search(xq[i:i + 1], 5)
        bw.samples.clear()
        p = interleaved(bw, {"flat": lambda i: flat.search(xq[i:i + 1], 5),
                             "half": lambda i: half.search(xq[i:i + 1], 5),
                             "faiss": lambda i: flat.index.search(xq[i:i + 1], 5)})
        bound = n * d * 4 / bw.median
        best = n * d * 4 / max(bw.samples)  # the bound at the fastest read seen: the strict anchor
        _, gt = flat.search(xq, 5)
        got = np.vstack([half.search(xq[i:i + 1], 5)[1] for i in range(len(xq))])
        entry = {"read_bandwidth_gb_s": bw.median / 1e9, "bandwidth_spread_gb_s": [min(bw.samples) / 1e9,
                 max(bw.samples) / 1e9], "flat_p50_ms": p["flat"] * 1e3, "bound_ms": bound * 1e3,
                 "ratio_to_bound": p["flat"] / bound, "ratio_to_best_bound": p["flat"] / best,
                 "half_ratio_to_best_half_bound": p["half"] / (best / 2), "faiss_flat_p50_ms": p["faiss"] * 1e3,
                 "half_store": half.meta["factory"], "half_path": half._half_path, "half_p50_ms": p["half"] * 1e3,
                 "half_bound_ms": bound / 2 * 1e3, "half_ratio_to_half_bound": p["half"] / (bound / 2),
                 "half_recall5_vs_flat": recall5(gt, got), "flat_bytes_per_ref": 4 * d, "half_bytes_per_ref": 2 * d}
        rows.append(f"| exact search, 1 query, {n:,} x {d} | p50 {p['flat'] * 1e3:.2f} ms | bound {bound * 1e3:.2f} ms "
                    f"at {bw.median / 1e9:.1f} GB/s (faiss Flat, {CORES} threads: {p['faiss'] * 1e3:.2f} ms) | "
                    f"{p['flat'] / bound:.2f}; {p['flat'] / best:.2f} at the fastest read seen, "
                    f"{max(bw.samples) / 1e9:.1f} GB/s (target <= 1.3) |")
        rows.append(f"| exact search, bf16 store (`--factory SQbf16`), 1 query, {n:,} x {d} | p50 {p['half'] * 1e3:.2f} "
                    f"ms ({half._half_path}), recall@5 vs Flat {entry['half_recall5_vs_flat']:.3f} | half bound "
                    f"{bound / 2 * 1e3:.2f} ms | {p['half'] / (bound / 2):.2f}; {p['half'] / (best / 2):.2f} at the fastest "
                    "read (target <= 1.3) |")
        if n >= 100_000:
            t = time.perf_counter()
            rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
            auto = PlaceIndex.build(xb, refs, ["path"], "auto")
            build_s = time.perf_counter() - t
            _, got = auto.search(xq, 5)
            rec = recall5(gt, got)
            lat = [t for i in range(100) for t in bench(lambda i=i: auto.search(xq[i:i + 1], 5), 1, warm=0)]
            tmpf = Path(tempfile.mkdtemp()) / "i.faiss"
            faiss.write_index(auto.index, str(tmpf))
            size = tmpf.stat().st_size
            entry.update({"auto_factory": auto.meta["factory"], "auto_recall5_vs_flat": rec,
                          "auto_p50_ms": float(np.percentile(lat, 50)) * 1e3, "auto_build_s": build_s,
                          "auto_bytes_per_ref": size / n,
                          "faiss_hnsw32_bytes_per_ref": 4 * d + 32 * 2 * 4 * 1.0,
                          "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                          "peak_rss_delta_mb": (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024})
            rows.append(f"| approximate search, 1 query, {n:,} x {d}, --factory auto = {auto.meta['factory']} | "
                        f"p50 {entry['auto_p50_ms']:.3f} ms, recall@5 vs Flat {rec:.3f} | build {build_s:.0f} s, "
                        f"{size / n:.0f} B/ref (Faiss's figure for HNSW32: about {4 * d + 32 * 2 * 4} B/ref), peak RSS "
                        f"{entry['peak_rss_mb']:.0f} MB | target recall >= {0.99 if n <= 100_000 else 0.95} |")
        res["search"][str(n)] = entry


def query_e2e(res: dict, rows: list[str], tmp: Path) -> None:
    render_dataset(tmp / "q", SceneConfig(size=256), sweeps=3, unlabelled=0, workers=CORES)
    man = read_manifest(tmp / "q" / "manifest.csv")
    write_manifest(tmp / "q" / "refs.csv", man.rows[:1000], man.columns)
    build_index(tmp / "q" / "refs.csv", tmp / "qidx", model="resnet18", input_size=224,
                options=EmbedOptions(workers=CORES, cache_dir=None), overwrite=True)
    loc = IndexLocalizer(tmp / "qidx", k=5, options=EmbedOptions(workers=0))
    files = man.files[-40:]
    cfg = loc.model.config

    def decode_embed(f: Path) -> None:
        x, _, _ = timed_input(f, loc.geometry, cfg)
        run_model(loc.model, x, loc.options)

    for f in files[:3]:
        loc.query_timed(f)
        decode_embed(f)
    anchor, full = [], []
    for f in files:
        anchor += bench(lambda: decode_embed(f), 1, warm=0)
        full += bench(lambda: loc.query([f]), 1, warm=0)
    timed = [sum(loc.query_timed(f).timings.values()) for f in files]
    a, q, t = (float(np.median(v)) for v in (anchor, full, timed))
    res["query"] = {"decode_embed_p50_ms": a * 1e3, "query_cli_path_p50_ms": q * 1e3, "query_timed_p50_ms": t * 1e3,
                    "ratio": q / a, "ratio_timed": t / a}
    rows.append(f"| query end to end, 1 image -> answer, 1k refs | p50 {q * 1e3:.1f} ms (`IndexLocalizer.query`), "
                f"{t * 1e3:.1f} ms (staged) | decode + embed at batch 1: {a * 1e3:.1f} ms | {q / a:.2f} "
                f"(target <= 1.15) |")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--large", action="store_true", help="also 1M references")
    ap.add_argument("--skip", default="", help="comma list of sections to skip: embedding,indexing,search,query")
    args = ap.parse_args()
    cv2.setNumThreads(CORES)
    tmp = Path(tempfile.mkdtemp(prefix="placerec-perf-"))
    res: dict = {"machine": machine(), "command": "python benchmarks/perf.py " + " ".join(sys.argv[1:])}
    rows = ["| figure | placerec | anchor (same run) | ratio |", "|---|---|---|---|"]
    skip = set(args.skip.split(","))
    t0 = time.time()
    if "embedding" not in skip:
        embedding(res, rows)
    if "indexing" not in skip:
        indexing(res, rows, tmp)
    if "search" not in skip:
        search(res, rows, [100_000, 1_000_000] if args.large else [100_000])
    if "query" not in skip:
        query_e2e(res, rows, tmp)
    res["elapsed_s"] = time.time() - t0
    write("perf", res, "\n".join(rows) + f"\n\nRun time {res['elapsed_s'] / 60:.1f} min.")


if __name__ == "__main__":
    main()
