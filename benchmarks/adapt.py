"""Adaptation from unlabelled drives against the off-the-shelf ImageNet embedding (issue: real
cameras and real places).

    python benchmarks/adapt.py                       # render, adapt, evaluate (~6 min on 2 cores)
    python benchmarks/adapt.py --data /tmp/ad        # reuse a rendering (with --adapt-drives)

Renders the demo's warehouse (11 sweeps of the 438-cell aisle at 128 px) with 12 continuous
drives on the training days whose manifest holds no position (image, sequence, timestamp, wheel
odometry), runs `placerec adapt` on the drives (EfficientNet-Lite0 from ImageNet, 64 px), and
compares an index of the training sweeps built with the adapted embedder against one built with
the off-the-shelf weights on the 3 held-out sweeps: recall@1/5/10 and voted cell accuracy.

Writes benchmarks/results/adapt.{json,md}.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402

from placerec.adapt import AdaptSpec, adapt  # noqa: E402
from placerec.build import build_index  # noqa: E402
from placerec.embed import EmbedOptions  # noqa: E402
from placerec.evaluate import evaluate_index  # noqa: E402
from placerec.synth.warehouse import SceneConfig, render_dataset  # noqa: E402
from placerec.trainer import OptimConfig  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, help="rendering to reuse or write (default: a temporary folder)")
    ap.add_argument("--drives", type=int, default=12)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--loss", default="ms")
    ap.add_argument("--lr", type=float, default=1e-4)
    args = ap.parse_args()
    data = args.data or Path(tempfile.mkdtemp(prefix="bench_adapt_"))
    t0 = time.perf_counter()
    if not (data / "drives" / "manifest.csv").is_file():
        render_dataset(data, SceneConfig(size=128), sweeps=11, unlabelled=0, sequences=0, workers=2,
                       adapt_drives=args.drives, sequence_frames=args.frames)
    render_s = time.perf_counter() - t0
    work = data / "bench_adapt"
    work.mkdir(exist_ok=True)
    t0 = time.perf_counter()
    ckpt = adapt(data / "drives" / "manifest.csv", work / "adapted.pt", AdaptSpec(loss=args.loss),
                 OptimConfig(epochs=args.epochs, lr=args.lr, batch=32, optimizer="adam"))
    adapt_s = time.perf_counter() - t0
    opts = EmbedOptions(cache_dir=None)
    rows = []
    for name, kw in (("ImageNet EfficientNet-Lite0, off the shelf", {"model": "efficientnet_lite0", "input_size": 64}),
                     ("adapted from unlabelled drives (placerec adapt)", {"model": str(ckpt)})):
        idx = work / ("idx_" + name.split()[0].lower())
        import shutil

        shutil.rmtree(idx, ignore_errors=True)
        build_index(data / "manifest.csv", idx, split="train", options=opts, **kw)  # type: ignore[arg-type]
        rep = evaluate_index(idx, data / "manifest.csv", split="test", options=opts, latency_samples=5)
        rows.append({"method": name, "recall": rep["recall"], "voted_accuracy": rep.get("accuracy"),
                     "queries": rep.get("queries")})
    table = ["| embedding | recall@1 | recall@5 | recall@10 | voted cell accuracy |", "|---|---|---|---|---|"]
    for r in rows:
        rc = r["recall"]
        acc = r["voted_accuracy"]
        table.append(f"| {r['method']} | {100 * rc['1']:.1f}% | {100 * rc['5']:.1f}% | {100 * rc['10']:.1f}% | "
                     + (f"{100 * acc:.1f}% |" if isinstance(acc, float) else "n/a |"))
    gain = 100 * (rows[1]["recall"]["1"] - rows[0]["recall"]["1"])
    table.append(f"\nrecall@1 gain: {gain:+.1f} points (goal: +10). Adaptation: {adapt_s:.0f} s "
                 f"({args.epochs} epochs, {args.drives} drives x {args.frames} frames, loss {args.loss}); "
                 f"render {render_s:.0f} s.")
    write("adapt", {"machine": machine(), "command": " ".join(["python", *sys.argv]), "rows": rows,
                    "adapt_seconds": adapt_s, "render_seconds": render_s, "gain_recall1_points": gain,
                    "args": {k: str(v) for k, v in vars(args).items()}}, "\n".join(table))


if __name__ == "__main__":
    main()
