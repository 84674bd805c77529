"""int8 embedders (``index build --int8``) against the default backend, on the built-in warehouse.

    python benchmarks/int8.py                  # ResNet18 and EfficientNet-Lite0 at 224 px (about 5 minutes)

For each model: an index built the default way (backend chosen by measurement) and one with
``--int8`` (calibrated on 64 of the references, judged on 256 others), both evaluated on the
held-out sweep: recall@1, voted cell accuracy, embedding time per query at batch 1 (the
evaluation's own latency figures), and the build's int8 check (cosine to fp32, recall@1 on the
probes, ms/image at batch 8). ResNet18 has no ImageNet weights here (random init: the
architecture's speed and the quantisation error, not a useful embedder); EfficientNet-Lite0 has
its real ImageNet weights.

Writes benchmarks/results/int8.{json,md}.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402

from placerec.core.cpus import cpu_count  # noqa: E402
from placerec.evaluation.evaluate import evaluate_index  # noqa: E402
from placerec.inference.build import build_index  # noqa: E402
from placerec.inference.options import EmbedOptions
from placerec.synth.scene import SceneConfig
from placerec.synth.warehouse import render_dataset


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--models", default="resnet18,efficientnet_lite0")
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--rows", type=int, default=73)
    args = ap.parse_args()
    t0 = time.time()
    tmp = Path(tempfile.mkdtemp(prefix="placerec-int8-"))
    data = render_dataset(tmp / "wh", SceneConfig(rows=args.rows), sweeps=4, unlabelled=0, workers=cpu_count())
    man = data / "manifest.csv"
    res: dict = {"machine": machine(), "command": "python benchmarks/int8.py " + " ".join(sys.argv[1:]), "rows": []}
    lines = ["| model | embedder | recall@1 | voted cell acc. | embed p50 ms (batch 1) | int8 check at build |",
             "|---|---|---|---|---|---|"]
    opts = EmbedOptions(workers=cpu_count(), cache_dir=None)
    for model in args.models.split(","):
        for int8 in (False, True):
            out = tmp / f"{model}_{int8}"
            idx = build_index(man, out, model=model, input_size=args.size, split="train", int8=int8, options=opts, overwrite=True)
            rep = evaluate_index(out, man, split="test", options=opts, latency_samples=40)
            b = idx.meta["backend"]
            q = b.get("int8") or {}
            row = {"model": model, "int8_requested": int8, "built_with": b["built_with"],
                   "recall_at_1": rep["recall"]["1"], "accuracy": rep["accuracy"],
                   "embed_p50_ms": rep["latency"]["embed"]["p50_ms"], "total_p50_ms": rep["latency"]["total"]["p50_ms"],
                   "int8_check": q}
            res["rows"].append(row)
            check = ""
            if q:
                check = (f"{'kept' if q['accepted'] else 'refused'}: cosine >= {q['cosine_min']:.4f}, probe recall@1 "
                         f"{100 * q.get('recall_at_1_int8', float('nan')):.1f} vs {100 * q.get('recall_at_1_fp32', float('nan')):.1f}%, "
                         f"{q['ms_per_image_int8']:.2f} vs {q['default_backend']} {q['ms_per_image_default']:.2f} ms/img (batch 8)")
            lines.append(f"| {model} {args.size} px | {b['built_with']}{' (--int8)' if int8 else ''} | "
                         f"{100 * row['recall_at_1']:.1f}% | {100 * row['accuracy']:.1f}% | {row['embed_p50_ms']:.1f} | "
                         f"{check} |")
    res["elapsed_s"] = time.time() - t0
    write("int8", res, "\n".join(lines) + f"\n\nHeld-out sweep: {args.rows * 6} queries against 3 sweeps of references. "
          f"Run time {res['elapsed_s'] / 60:.1f} min.")


if __name__ == "__main__":
    main()
