"""Adaptation from unlabelled drives against the off-the-shelf ImageNet embedding (issue: real
cameras and real places).

    python benchmarks/adapt.py                       # render, adapt, evaluate (~10 min on 2 cores)
    python benchmarks/adapt.py --data /tmp/ad        # reuse a rendering (with --adapt-drives)
    python benchmarks/adapt.py --data /tmp/adt --tuning-days 1   # adapt's whitening chosen on a tuning day

Renders the demo's warehouse (11 sweeps of the 438-cell aisle at 128 px) with 12 continuous
drives on the training days whose manifest holds no position (image, sequence, timestamp, wheel
odometry), adapts EfficientNet-Lite0 from ImageNet (64 px) three ways with `placerec adapt` (whitening
learnt from pairs of frames of one place, the default; PCA whitening; metric learning; metric learning then
the default whitening), and compares indexes of the training sweeps built
with each against the off-the-shelf weights on the 3 held-out sweeps: recall@1/5/10 and voted cell
accuracy.

Writes benchmarks/results/adapt.{json,md}. With ``--tuning-days N`` (issue #44: no default chosen on the
numbers it reports) the rendering has N days of robot queries apart from the test days (``split=tune``), and
the rows are the whitenings alone (pairs at 128, 256 and 512 dimensions, PCA at 512) and metric learning (3
epochs) before the default whitening, beside off the shelf and the untrained control: each scored by recall@1 within 1 m on the tuning day and the test days, the best on the
tuning day chosen (within a quarter point of the default: the default); written to adapt_tuning.{json,md}.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402

from placerec.evaluation.evaluate import evaluate_index  # noqa: E402
from placerec.inference.build import build_index  # noqa: E402
from placerec.inference.options import EmbedOptions
from placerec.synth.scene import SceneConfig
from placerec.synth.warehouse import render_dataset
from placerec.training.adapt import AdaptSpec, adapt  # noqa: E402
from placerec.training.trainer import OptimConfig  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, help="rendering to reuse or write (default: a temporary folder)")
    ap.add_argument("--drives", type=int, default=12)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--loss", default="ms")
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--seed", type=int, default=0, help="seed of the warehouse (another site)")
    ap.add_argument("--only-default", action="store_true", help="only the default adaptation (whitening)")
    ap.add_argument("--tuning-days", type=int, default=0, help="choose the whitening on this many tuning days")
    args = ap.parse_args()
    if args.tuning_days:
        tuning(args)
        return
    data = args.data or Path(tempfile.mkdtemp(prefix="bench_adapt_"))
    t0 = time.perf_counter()
    if not (data / "drives" / "manifest.csv").is_file():
        render_dataset(data, SceneConfig(size=128, seed=args.seed), sweeps=11, unlabelled=0, sequences=0, workers=2,
                       adapt_drives=args.drives, sequence_frames=args.frames)
    render_s = time.perf_counter() - t0
    work = data / "bench_adapt"
    work.mkdir(exist_ok=True)
    frames = data / "drives" / "manifest.csv"
    optim = OptimConfig(epochs=args.epochs, lr=args.lr, batch=32, optimizer="adam")
    variants = {  # name: (AdaptSpec, seconds) filled below
        "whitening learnt from the drives' pairs (512 dims): placerec adapt's default": AdaptSpec(),
        "PCA whitening (768 dims) of the drives' frames": AdaptSpec(whitening="pca", whiten=768),
        f"metric learning, {args.epochs} epochs (revisits mined and spread 2 m), no whitening":
            AdaptSpec(loss=args.loss, fine_tune=True, whiten=0),
        f"metric learning, {args.epochs} epochs, then the default whitening": AdaptSpec(loss=args.loss, fine_tune=True),
    }
    if args.only_default:
        variants = dict(list(variants.items())[:1])
    models: dict[str, dict[str, object]] = {
        "ImageNet EfficientNet-Lite0, off the shelf": {"model": "efficientnet_lite0", "input_size": 64}}
    # every index and query in fp32 with one backend: the rows differ by their embedders only
    opts = EmbedOptions(cache_dir=None, backend="onnx")
    seconds = {}
    for i, (name, spec) in enumerate(variants.items()):
        t0 = time.perf_counter()
        ckpt = adapt(frames, work / f"adapted{i}.pt", spec, optim, overwrite=True)
        seconds[name] = time.perf_counter() - t0
        models[name] = {"model": str(ckpt)}
    rows = []
    for i, (name, kw) in enumerate(models.items()):
        idx = work / f"idx{i}"
        shutil.rmtree(idx, ignore_errors=True)
        build_index(data / "manifest.csv", idx, split="train", options=opts, **kw, overwrite=True)  # type: ignore[arg-type]
        rep = evaluate_index(idx, data / "manifest.csv", split="test", options=opts, latency_samples=5)
        rows.append({"method": name, "recall": rep["recall"], "voted_accuracy": rep.get("accuracy"),
                     "queries": rep.get("queries"), "adapt_seconds": seconds.get(name)})
    table = ["| embedding (EfficientNet-Lite0 from ImageNet, 64 px) | recall@1 | recall@5 | recall@10 | voted cell "
             "accuracy | adaptation time |", "|---|---|---|---|---|---|"]
    for r in rows:
        rc, acc, sec = r["recall"], r["voted_accuracy"], r["adapt_seconds"]
        table.append(f"| {r['method']} | {100 * rc['1']:.1f}% | {100 * rc['5']:.1f}% | {100 * rc['10']:.1f}% | "
                     f"{100 * acc:.1f}% | {'-' if sec is None else f'{sec:.0f} s'} |")
    base = rows[0]["recall"]["1"]
    gains = {r["method"]: 100 * (r["recall"]["1"] - base) for r in rows[1:]}
    table.append("\nrecall@1 over off the shelf: " + "; ".join(f"{k.split(':')[0]} {v:+.1f}" for k, v in gains.items())
                 + f" points (goal: +10). {args.drives} drives x {args.frames} frames on the training days, no "
                 f"positions; render {render_s:.0f} s.")
    write("adapt" if args.seed == 0 and not args.only_default else f"adapt_seed{args.seed}", {"machine": machine(), "command": " ".join(["python", *sys.argv]), "rows": rows,
                    "render_seconds": render_s, "gain_recall1_points": gains,
                    "args": {k: str(v) for k, v in vars(args).items()}}, "\n".join(table))


WHITENINGS = {"pairs, 512 dims (the default)": AdaptSpec(), "pairs, 256 dims": AdaptSpec(whiten=256),
              "pairs, 128 dims": AdaptSpec(whiten=128), "PCA, 512 dims": AdaptSpec(whitening="pca", whiten=512)}
# --tuning-days: the whitenings, and metric learning first (``placerec adapt --epochs 3``: is the default of none right?)
TUNING_VARIANTS = {**WHITENINGS, "metric learning, 3 epochs, then pairs, 512 dims": AdaptSpec(fine_tune=True)}


def tuning(args: argparse.Namespace) -> None:
    """``--tuning-days``: the whitening chosen on a tuning day (the module docstring)."""
    t0 = time.perf_counter()
    data = args.data or Path(tempfile.mkdtemp(prefix="bench_adapt_tuning_"))
    if not (data / "drives" / "manifest.csv").is_file():
        render_dataset(data, SceneConfig(size=128, seed=args.seed), sweeps=11, unlabelled=0, sequences=0, workers=2,
                       adapt_drives=args.drives, sequence_frames=args.frames, tuning_days=args.tuning_days)
    render_s = time.perf_counter() - t0
    work = data / "bench_adapt_tuning"
    work.mkdir(exist_ok=True)
    opts = EmbedOptions(cache_dir=work / "cache")  # each query image embedded once per embedder
    models: dict[str, dict[str, object]] = {
        "untrained ResNet18 (control)": {"model": "resnet18", "weights": "random", "input_size": 64},
        "ImageNet EfficientNet-Lite0, off the shelf": {"model": "efficientnet_lite0", "input_size": 64}}
    seconds = {}
    for i, (name, spec) in enumerate(TUNING_VARIANTS.items()):
        t = time.perf_counter()
        models[name] = {"model": str(adapt(data / "drives" / "manifest.csv", work / f"adapted{i}.pt", spec,
                                           overwrite=True))}
        seconds[name] = time.perf_counter() - t
    rows = []
    for i, (name, kw) in enumerate(models.items()):
        idx = work / f"idx{i}"
        build_index(data / "manifest.csv", idx, split="train", options=opts, overwrite=True, **kw)  # type: ignore[arg-type]
        r1 = {s: evaluate_index(idx, data / "manifest.csv", split=s, options=opts, latency_samples=0)
              ["recall_radius"]["1"]["1"] for s in ("tune", "test")}
        rows.append({"method": name, **r1, "adapt_seconds": seconds.get(name)})
        print(rows[-1], flush=True)
    adapted = [r for r in rows if r["method"] in TUNING_VARIANTS]
    top = max(r["tune"] for r in adapted)
    default = next(r for r in adapted if r["method"] == next(iter(WHITENINGS)))
    chosen = default if default["tune"] >= top - 0.0025 else max(adapted, key=lambda r: r["tune"])
    table = ["| embedding (64 px) | recall@1 within 1 m, tuning day | test days | adaptation time |", "|---|---|---|---|"]
    for r in rows:
        mark = "**" if r is chosen else ""
        sec = r["adapt_seconds"]
        table.append(f"| {mark}{r['method']}{mark} | {100 * r['tune']:.1f}% | {100 * r['test']:.1f}% | "
                     f"{'-' if sec is None else f'{sec:.0f} s'} |")
    elapsed = time.perf_counter() - t0
    write("adapt_tuning", {"machine": machine(), "command": " ".join(["python", *sys.argv]), "rows": rows,
                           "chosen": chosen["method"], "render_seconds": render_s, "elapsed_s": elapsed},
          "\n".join(table) + f"\n\nThe demo's warehouse (8 reference sweeps, 3 test days of robot queries, "
          f"{args.tuning_days} tuning day(s)); `placerec adapt` from {args.drives} unlabelled drives x {args.frames} "
          f"frames on the training days (no positions); the index's default yaw search. "
          f"Chosen (bold) on the tuning day. Render {render_s:.0f} s, total {elapsed / 60:.1f} min.")


if __name__ == "__main__":
    main()
