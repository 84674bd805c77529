"""Query latency at batch 1 on the demo's map (issue #41: "query p50 stays within 1.5x of today's"): the
built-in warehouse of ``placerec demo`` (3,504 references, 128 px images embedded at 64 px, 8 yaw views per
query), today's descriptor before #41 (Lite0, last stage, GeM global) against the new default (Lite0
mb5+mb6:3x3), on the backend the index chose, with each of the two changes of 2026-12-25 on and off:
- a query's yaw views sent to the network in one call (before: one at a time);
- threads that sleep between calls (before: torch's OpenMP, Faiss's own OpenMP and ONNX Runtime's pool each
  spun after its work, on the cores the next one needed: ``OMP_WAIT_POLICY`` unset and ONNX Runtime's
  ``session.intra_op.allow_spinning`` on).
Beside, the batch throughput that the sleeping threads could cost (index build's path: batch 32, 224 px,
the new default, each backend), spinning against sleeping.
Each configuration runs in a process of its own; the processes take turns round after round, so drift on a
shared machine falls on all alike; p50 over every round's queries.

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

DESCRIPTORS = (("global", "today's default before #41: Lite0, last stage, GeM global"),
               ("mb5+mb6:3x3", "the new default: Lite0 mb5+mb6:3x3"))
# batch_size bounds the images of one call (views.embed_views): 1 sends a query's views one at a time
CALLS = {1: "one at a time", 32: "in one call"}
THREADS = {True: "spinning", False: "sleeping"}
CONFIGS = ((0, 1, True), (0, 32, False), (1, 1, True), (1, 32, True), (1, 1, False), (1, 32, False))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, required=True, help="the map and its indexes (kept: a rerun reuses them)")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--queries", type=int, default=20, help="queries per configuration per round")
    ap.add_argument("--name", default="query_latency")
    ap.add_argument("--one", nargs=2, metavar=("DESCRIPTOR", "BATCH"), help=argparse.SUPPRESS)
    ap.add_argument("--spin", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--throughput", metavar="BACKEND", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.throughput:
        return throughput(args.throughput, args.spin)
    if args.one:
        return one(args.work, args.one[0], int(args.one[1]), args.queries, args.spin)
    data = args.work / "warehouse"
    if not (data / "manifest.csv").is_file():  # the demo's map: 11 sweeps at 128 px, seed 0
        subprocess.run(["placerec", "synth", "warehouse", str(data), "--sweeps", "11", "--size", "128",
                        "--unlabelled", "0", "--sequences", "0", "--seed", "0", "--quiet"], check=True)
    manifest = data / "manifest.csv"
    for desc, _ in DESCRIPTORS:
        idx = args.work / f"index_{desc.replace(':', '_')}"
        if not (idx / "meta.json").is_file():
            build_index(manifest, idx, model="efficientnet_lite0", descriptor=desc, split="train", input_size=64,
                        options=EmbedOptions(workers=2), overwrite=True)
    times: dict[tuple[int, int, bool], list[float]] = {c: [] for c in CONFIGS}
    info: dict[tuple[int, int, bool], dict[str, Any]] = {}
    for _ in range(args.rounds):
        for c in CONFIGS:
            d, batch, spin = c
            env = {**os.environ, "OMP_WAIT_POLICY": "" if spin else "PASSIVE"}  # "": OpenMP's own default
            out = subprocess.run([sys.executable, __file__, "--work", str(args.work), "--one", DESCRIPTORS[d][0],
                                  str(batch), "--queries", str(args.queries)] + (["--spin"] if spin else []),
                                 check=True, capture_output=True, text=True, env=env)
            got = json.loads(out.stdout.strip().splitlines()[-1])
            times[c] += got.pop("seconds")
            info[c] = got
    rates: dict[tuple[str, bool], list[float]] = {(b, spin): [] for b in ("torch", "onnx") for spin in (True, False)}
    for _ in range(3):
        for backend, spin in rates:
            env = {**os.environ, "OMP_WAIT_POLICY": "" if spin else "PASSIVE"}
            out = subprocess.run([sys.executable, __file__, "--work", str(args.work), "--throughput", backend]
                                 + (["--spin"] if spin else []), check=True, capture_output=True, text=True, env=env)
            rates[(backend, spin)].append(float(out.stdout.strip().splitlines()[-1]))
    base = float(np.median(times[CONFIGS[0]])) * 1e3
    rows, results = [], {}
    for c, ts in times.items():
        got = info[c]
        label, how, threads = DESCRIPTORS[c[0]][1], CALLS[c[1]], THREADS[c[2]]
        p50, p95 = (float(np.percentile(ts, q)) * 1e3 for q in (50, 95))
        results[f"{label}; views {how}; threads {threads}"] = {"p50_ms": p50, "p95_ms": p95, "samples": len(ts), **got}
        rows.append(f"| {label} | {how} | {threads} | {got['backend']} | {p50:.1f} | {p95:.1f} | {p50 / base:.2f} |")
    first = next(iter(info.values()))
    table = "\n".join([f"{first['references']} references, {first['rotations']} yaw views per query, batch 1, "
                       f"{args.rounds} rounds x {args.queries} queries per row.", "",
                       "| descriptor | yaw views | threads between calls | backend | p50 ms | p95 ms | p50 / the first row's |",
                       "|---|---|---|---|---|---|---|", *rows, "",
                       "Batch throughput (images/s, batch 32 at 224 px, the new default; median of 3 processes):", "",
                       "| backend | threads spinning | threads sleeping |", "|---|---|---|",
                       *(f"| {b} | {np.median(rates[(b, True)]):.1f} | {np.median(rates[(b, False)]):.1f} |"
                         for b in ("torch", "onnx"))])
    results["throughput_images_per_s"] = {f"{b}; {THREADS[spin]}": v for (b, spin), v in rates.items()}
    print(table)
    write(args.name, {"machine": machine(), "command": " ".join(sys.argv), "results": results}, table)


def throughput(backend: str, spin: bool) -> None:
    """Images per second of the new default at batch 32, 224 px (after one warm-up batch), as one line."""
    import torch

    from placerec.inference.backends import run_model
    from placerec.models.embedder import load_model

    if spin:
        spinning_sessions()
    model = load_model("efficientnet_lite0", descriptor=DESCRIPTORS[1][0])
    x = torch.randn(32, 3, 224, 224).contiguous(memory_format=torch.channels_last)
    opts = EmbedOptions(backend=backend)
    run_model(model, x, opts)
    t = time.perf_counter()
    for _ in range(4):
        run_model(model, x, opts)
    print(4 * 32 / (time.perf_counter() - t))


def spinning_sessions() -> None:
    """ONNX Runtime's sessions of this process spin between runs, as before 2026-12-25."""
    from placerec.inference import onnx_backend

    def spinning(threads: int | None = None, _options: Any = onnx_backend.session_options) -> Any:
        opts = _options(threads)
        opts.add_session_config_entry("session.intra_op.allow_spinning", "1")
        return opts

    onnx_backend.session_options = spinning


def one(work: Path, desc: str, batch: int, n: int, spin: bool) -> None:
    """One configuration in this process: after 3 warm-up queries, the seconds of ``n`` queries at batch 1
    (``batch``: the most images per call of the network; ``spin``: ONNX Runtime's threads spin, as before),
    as one JSON line."""
    if spin:
        spinning_sessions()
    queries = read_manifest(work / "warehouse" / "manifest.csv")
    queries = queries.subset(np.flatnonzero(queries.column("split") == "test"))
    picks = np.linspace(0, len(queries) - 1, n).round().astype(int)
    loc = IndexLocalizer(work / f"index_{desc.replace(':', '_')}", options=EmbedOptions(workers=0, batch_size=batch))
    for i in picks[:3]:
        loc.locate_timed(queries, int(i))
    seconds = []
    for i in picks:
        t = time.perf_counter()
        loc.locate_timed(queries, int(i))
        seconds.append(time.perf_counter() - t)
    print(json.dumps({"seconds": seconds, "rotations": loc.rotations, "backend": loc.options.backend,
                      "dim": int(loc.index.dim), "references": len(loc.index)}))


if __name__ == "__main__":
    main()
