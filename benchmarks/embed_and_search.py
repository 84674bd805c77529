"""Embedding throughput (fp32, bf16) and query latency per stage for 1k references.

    python benchmarks/embed_and_search.py [--size 224] [--refs 1000]

Writes benchmarks/results/embed_and_search.{json,md}.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from placerec.core.cpus import cpu_count  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, timeit, write  # noqa: E402

from placerec.data.camera import resolve_geometry
from placerec.data.manifest import read_manifest, write_manifest  # noqa: E402
from placerec.evaluation.evaluate import latency_stats  # noqa: E402
from placerec.inference.build import build_index  # noqa: E402
from placerec.inference.embed import embed_manifest
from placerec.inference.localizer import STAGES  # noqa: E402
from placerec.inference.options import EmbedOptions
from placerec.inference.query import IndexLocalizer  # noqa: E402
from placerec.models.embedder import load_model  # noqa: E402
from placerec.synth.scene import SceneConfig
from placerec.synth.warehouse import render_dataset


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=224, help="network input side")
    ap.add_argument("--image-size", type=int, default=256, help="rendered image side")
    ap.add_argument("--refs", type=int, default=1000)
    ap.add_argument("--queries", type=int, default=50)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--e2e-images", type=int, default=256, help="images for the end-to-end throughput (fp32)")
    args = ap.parse_args()
    torch.set_num_threads(cpu_count())
    tmp = Path(tempfile.mkdtemp(prefix="placerec-bench-"))
    sweeps = int(np.ceil(args.refs / 438)) + 1
    render_dataset(tmp / "wh", SceneConfig(size=args.image_size), sweeps=sweeps, unlabelled=0, workers=2)
    m = read_manifest(tmp / "wh" / "manifest.csv")
    write_manifest(tmp / "wh" / "refs.csv", m.rows[: args.refs], m.columns)
    refs = read_manifest(tmp / "wh" / "refs.csv")
    queries = m.subset(range(len(m) - args.queries, len(m)))
    geo = resolve_geometry(m)
    results: dict = {"machine": machine(), "command": "python benchmarks/embed_and_search.py " + " ".join(sys.argv[1:]),
                     "args": vars(args), "throughput": {}, "latency": {}}
    rows = []
    for name in ("resnet18", "efficientnet_lite0"):
        model = load_model(name, input_size=args.size)
        x = torch.randn(args.batch, 3, args.size, args.size).contiguous(memory_format=torch.channels_last)
        model.embedder.to(memory_format=torch.channels_last)
        for bf16 in (False, True):
            def fwd() -> None:
                with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                    model.embedder(x)

            t = timeit(fwd, repeat=3 if bf16 else 5)
            ips = args.batch / float(np.median(t))
            e2e = float("nan")
            if not bf16:  # bf16 is emulated (slow) on CPUs without AVX-512 BF16 / AMX: network figure only
                opts = EmbedOptions(batch_size=args.batch, workers=2, cache_dir=None)
                sub = refs.subset(range(min(args.e2e_images, len(refs))))
                t0 = time.perf_counter()
                embed_manifest(model, sub, geo, opts)
                e2e = len(sub) / (time.perf_counter() - t0)
            key = f"{name}_{'bf16' if bf16 else 'fp32'}"
            results["throughput"][key] = {"network_images_per_s": ips, "end_to_end_images_per_s": e2e}
            rows.append(f"| {name} | {'bf16' if bf16 else 'fp32'} | {ips:.1f} | "
                        f"{'-' if e2e != e2e else f'{e2e:.1f}'} |")
    table = ["## Embedding throughput", "",
             f"Batch {args.batch}, input {args.size} px; network = eager torch forward pass on tensors in memory; "
             f"end to end = decode {args.image_size} px JPEG, crop, mask, resize, normalise (2 DataLoader workers), "
             f"embed with the default backend (ONNX Runtime), {args.e2e_images} images.", "",
             "| model | precision | network images/s | end-to-end images/s |", "|---|---|---|---|", *rows, ""]
    lat_rows = []
    for name in ("resnet18", "efficientnet_lite0"):
        idx = tmp / f"idx_{name}"
        build_index(refs.source, idx, model=name, input_size=args.size,
                    options=EmbedOptions(batch_size=args.batch, workers=2, cache_dir=None), overwrite=True)
        loc = IndexLocalizer(idx, k=5, options=EmbedOptions(workers=0))
        timings = [loc.query_timed(f).timings for f in queries.files]
        stats = latency_stats(timings)
        results["latency"][name] = stats | {"references": len(loc.index)}
        lat_rows.append(f"| {name} | {len(loc.index)} | " + " | ".join(
            f"{stats[s]['p50_ms']:.2f} / {stats[s]['p95_ms']:.2f}" for s in (*STAGES, "total")) + " |")
    table += ["## Query latency (batch 1, ms, p50 / p95)", "",
              f"{args.queries} queries, Flat index, k = 5.", "",
              "| model | references | " + " | ".join((*STAGES, "total")) + " |", "|---" * 8 + "|", *lat_rows]
    write("embed_and_search", results, "\n".join(table))


if __name__ == "__main__":
    main()
