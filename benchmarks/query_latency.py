"""Query latency at batch 1 on the demo's map (issue #41: "query p50 stays within 1.5x of today's"): the
built-in warehouse of ``placerec demo`` (3,504 references, 128 px images embedded at 64 px, 8 yaw views per
query), the descriptor before #41 (Lite0, last stage, GeM global) against the new default (Lite0
mb5+mb6:3x3), on the backend the index chose, with each change of 2026-12-25 on and off:
- views: a query's yaw views sent to the network in one call (before: one at a time);
- ONNX Runtime's threads sleep between runs (before: they spun, on the cores Faiss and numpy needed next);
- one BLAS thread for a single query's exact search up to 64M stored floats (before: 8M; the new
  descriptor's 3,504 x 2,736 floats lay above it, and the second thread's spinning after the pass took the
  next query's network from 10.5 to 24.7 ms).
Each configuration runs in a process of its own; the processes take turns round after round, so drift on a
shared machine falls on all alike; p50 over every round's queries. Beside: the crossover behind the BLAS
threshold (one pass of 8 query rows against N x 2,736 floats, alone and between two forward passes), and
ONNX Runtime's batch throughput (batch 32, 224 px) spinning against sleeping.

    python benchmarks/query_latency.py --work /tmp/qlat
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402

from placerec.data.manifest import read_manifest  # noqa: E402
from placerec.inference.build import build_index  # noqa: E402
from placerec.inference.options import EmbedOptions  # noqa: E402
from placerec.inference.query import IndexLocalizer  # noqa: E402

DESCRIPTORS = (("global", "before #41: Lite0, last stage, GeM global", 0),
               ("mb5+mb6:3x3", "Lite0 mb5+mb6:3x3, not re-ranked", 0),
               ("mb5+mb6:3x3", "new default: Lite0 mb5+mb6:3x3, first 10 re-ranked by local matches", 10))
BEFORE_BLAS = 8_000_000  # SINGLE_THREAD_FLOATS until 2026-12-25
# (descriptor, views in one call, ORT threads sleep, the BLAS threshold raised)
CONFIGS = ((0, False, False, False), (0, True, True, True), (1, False, False, False), (1, True, False, False),
           (1, False, True, False), (1, False, False, True), (1, True, True, True), (2, True, True, True))
AS_SHIPPED = tuple(c for c in CONFIGS if all(c[1:]))  # --shipped: the three descriptors with every change on


def index_dir(work: Path, desc: int) -> Path:
    name, _, rerank = DESCRIPTORS[desc]
    return work / (f"index_{name.replace(':', '_')}" + (f"_rerank{rerank}" if rerank else ""))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, required=True, help="the map and its indexes (kept: a rerun reuses them)")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--queries", type=int, default=20, help="queries per configuration per round")
    ap.add_argument("--name", default="query_latency")
    ap.add_argument("--shipped", action="store_true", help="only the three descriptors as shipped (no changes off, "
                                                           "no crossover, no throughput)")
    ap.add_argument("--one", type=int, nargs=4, help=argparse.SUPPRESS)
    ap.add_argument("--throughput", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        return one(args.work, *args.one, args.queries)
    if args.throughput:
        return throughput(spin=bool(os.environ.get("QLAT_SPIN")))
    data = args.work / "warehouse"
    if not (data / "manifest.csv").is_file():  # the demo's map: 11 sweeps at 128 px, seed 0
        subprocess.run(["placerec", "synth", "warehouse", str(data), "--sweeps", "11", "--size", "128",
                        "--unlabelled", "0", "--sequences", "0", "--seed", "0", "--quiet"], check=True)
    for i, (desc, _, rerank) in enumerate(DESCRIPTORS):
        idx = index_dir(args.work, i)
        if not (idx / "meta.json").is_file():
            build_index(data / "manifest.csv", idx, model="efficientnet_lite0", descriptor=desc, split="train",
                        input_size=64, options=EmbedOptions(workers=2), rerank=rerank, overwrite=True)
    configs = AS_SHIPPED if args.shipped else CONFIGS
    times: dict[tuple[int, bool, bool, bool], list[float]] = {c: [] for c in configs}
    info: dict[tuple[int, bool, bool, bool], dict[str, Any]] = {}
    for _ in range(args.rounds):
        for c in configs:
            got = json.loads(run_self(["--work", str(args.work), "--one", *map(str, map(int, c)),
                                       "--queries", str(args.queries)]))
            times[c] += got.pop("seconds")
            info[c] = got
    rates: dict[bool, list[float]] = {True: [], False: []}
    for _ in range(0 if args.shipped else 3):
        for spin in rates:
            rates[spin].append(float(run_self(["--work", str(args.work), "--throughput"], spin)))
    crossover = [] if args.shipped else blas_crossover()

    def yes(b: bool) -> str:
        return "yes" if b else "no"

    base = float(np.median(times[configs[0]])) * 1e3
    rows, results = [], {}
    for c, ts in times.items():
        got = info[c]
        p50, p95 = (float(np.percentile(ts, q)) * 1e3 for q in (50, 95))
        key = f"{DESCRIPTORS[c[0]][1]}; views in one call {yes(c[1])}; ORT sleeps {yes(c[2])}; BLAS 64M {yes(c[3])}"
        results[key] = {"p50_ms": p50, "p95_ms": p95, "samples": len(ts), **got}
        rows.append(f"| {DESCRIPTORS[c[0]][1]} | {yes(c[1])} | {yes(c[2])} | {yes(c[3])} | {got['backend']} | "
                    f"{p50:.1f} | {p95:.1f} | {p50 / base:.2f} |")
    results["ort_batch_throughput_images_per_s"] = {"spinning": rates[True], "sleeping": rates[False]}
    results["blas_crossover"] = crossover
    first = next(iter(info.values()))
    stage_rows = [f"| {DESCRIPTORS[c[0]][1]} | " + ", ".join(f"{k} {v:.1f}" for k, v in info[c]["stages_p50_ms"].items())
                  + " |" for c in configs if all(c[1:])]
    table = "\n".join([
        f"{first['references']} references, {first['rotations']} yaw views per query, batch 1, "
        f"{args.rounds} rounds x {args.queries} queries per row.", "",
        "Stage p50s of the rows as shipped (ms, the last round's queries):", "", "| descriptor | stages |",
        "|---|---|", *stage_rows, "",
        "| descriptor | views in one call | ORT threads sleep | one BLAS thread to 64M floats | backend | p50 ms | "
        "p95 ms | p50 / the first row's |", "|---|---|---|---|---|---|---|---|", *rows, "",
        "The BLAS crossover: one exact pass of 8 query rows against N x 2,736 stored floats (ms, medians of 22), alone "
        "and between two forward passes of the new default (8 views at 64 px, torch):", "",
        "| stored floats | BLAS threads | pass alone | pass after a forward | the next forward | pass + next forward |",
        "|---|---|---|---|---|---|",
        *(f"| {r['floats'] / 1e6:.0f}M | {r['threads']} | {r['alone_ms']:.1f} | {r['after_forward_ms']:.1f} | "
          f"{r['next_forward_ms']:.1f} | {r['after_forward_ms'] + r['next_forward_ms']:.1f} |" for r in crossover), "",
        f"ONNX Runtime batch throughput (the new default, batch 32 at 224 px, median of 3 processes): threads spinning "
        f"{np.median(rates[True]):.1f}, sleeping {np.median(rates[False]):.1f} images/s."])
    if args.shipped:  # neither the crossover nor the throughput was measured
        table = table.split("\n\nThe BLAS crossover")[0]
    print(table)
    write(args.name, {"machine": machine(), "command": " ".join(sys.argv), "results": results}, table)


def run_self(argv: list[str], spin: bool = False) -> str:
    """This script in a fresh process (the library's thread pools as a user's process starts them)."""
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "QLAT_SPIN")}
    if spin:
        env["QLAT_SPIN"] = "1"
    out = subprocess.run([sys.executable, __file__, *argv], check=True, capture_output=True, text=True, env=env)
    return out.stdout.strip().splitlines()[-1]


def spinning_sessions() -> None:
    """ONNX Runtime's sessions of this process spin between runs, as before 2026-12-25."""
    from placerec.inference import onnx_backend

    def spinning(threads: int | None = None, _options: Any = onnx_backend.session_options) -> Any:
        opts = _options(threads)
        opts.add_session_config_entry("session.intra_op.allow_spinning", "1")
        return opts

    onnx_backend.session_options = spinning


def one(work: Path, desc: int, views: int, sleep: int, blas: int, n: int) -> None:
    """One configuration in this process: after 3 warm-up queries, the seconds of ``n`` queries at batch 1,
    as one JSON line."""
    import placerec.index.store as store

    if not sleep:
        spinning_sessions()
    if not blas:
        store.SINGLE_THREAD_FLOATS = BEFORE_BLAS
    queries = read_manifest(work / "warehouse" / "manifest.csv")
    queries = queries.subset(np.flatnonzero(queries.column("split") == "test"))
    picks = np.linspace(0, len(queries) - 1, n).round().astype(int)
    batch = 32 if views else 1  # batch_size bounds the images of one call (views.embed_views)
    loc = IndexLocalizer(index_dir(work, desc), options=EmbedOptions(workers=0, batch_size=batch))
    for i in picks[:3]:
        loc.locate_timed(queries, int(i))
    seconds, timed = [], []
    for i in picks:
        t = time.perf_counter()
        timed.append(loc.locate_timed(queries, int(i)))
        seconds.append(time.perf_counter() - t)
    stages = {s: float(np.median([r.timings[s] for r in timed])) * 1e3 for s in timed[0].timings}
    print(json.dumps({"seconds": seconds, "stages_p50_ms": stages, "rotations": loc.rotations,
                      "backend": loc.options.backend,
                      "dim": int(loc.index.dim), "references": len(loc.index)}))


def throughput(spin: bool) -> None:
    """Images per second of the new default through ONNX Runtime at batch 32, 224 px (after a warm-up batch)."""
    import torch

    from placerec.inference.backends import run_model
    from placerec.models.embedder import load_model

    if spin:
        spinning_sessions()
    model = load_model("efficientnet_lite0", descriptor=DESCRIPTORS[1][0])  # the network of the new default
    x = torch.randn(32, 3, 224, 224).contiguous(memory_format=torch.channels_last)
    opts = EmbedOptions(backend="onnx")
    run_model(model, x, opts)
    t = time.perf_counter()
    for _ in range(4):
        run_model(model, x, opts)
    print(4 * 32 / (time.perf_counter() - t))


def blas_crossover() -> list[dict[str, float]]:
    """One matrix pass of 8 query rows (a query's views) against N x 2,736 floats on 1 and 2 BLAS threads,
    alone and between forward passes of the new default: the measurement behind ``SINGLE_THREAD_FLOATS``."""
    import torch
    from threadpoolctl import threadpool_limits

    from placerec.models.embedder import load_model

    net = load_model("efficientnet_lite0", descriptor=DESCRIPTORS[1][0], input_size=64).embedder.eval()
    x = torch.randn(8, 3, 64, 64).contiguous(memory_format=torch.channels_last)
    rng = np.random.default_rng(0)
    out = []
    for floats in (10_000_000, 20_000_000, 40_000_000, 80_000_000):
        xb = rng.standard_normal((floats // 2736, 2736), dtype=np.float32)
        q = rng.standard_normal((8, 2736), dtype=np.float32)
        for threads in (1, 2):
            alone, after, nxt = [], [], []
            for _ in range(25):
                t = time.perf_counter()
                with threadpool_limits(threads, user_api="blas"):
                    q @ xb.T
                alone.append(time.perf_counter() - t)
            for _ in range(25):
                with torch.inference_mode():
                    net(x)
                t = time.perf_counter()
                with threadpool_limits(threads, user_api="blas"):
                    q @ xb.T
                t2 = time.perf_counter()
                with torch.inference_mode():
                    net(x)
                after.append(t2 - t)
                nxt.append(time.perf_counter() - t2)
            out.append({"floats": floats, "threads": threads, "alone_ms": float(np.median(alone[3:])) * 1e3,
                        "after_forward_ms": float(np.median(after[3:])) * 1e3,
                        "next_forward_ms": float(np.median(nxt[3:])) * 1e3})
    return out


if __name__ == "__main__":
    main()
