"""The initialisation study of the warehouse thesis (its Table 4.2 and Figure 4.1), on our data.

Same labelled data, same budget, same architecture; inits: random, radial-patch
self-supervised with N patches, ImageNet, and ImageNet followed by self-supervision. The
ImageNet rows need real ImageNet weights, which we have for EfficientNet-Lite0 only, so the
whole study runs on EfficientNet-Lite0 and the non-ImageNet rows run on ResNet18 as well.

Per init and seed it trains a classifier over places (accuracy on the held-out sweeps, and
retrieval recall@1/5 of the embedding taken before the classifier, indexed on the training
sweeps) and a regressor to x,y (mean L1 per coordinate, metres), and keeps the validation
loss per epoch for the convergence plot.

Default: reduced settings for 2 CPU cores (stated in the output); ``--full`` takes the
published ones (438 cells, 224 px, 100 epochs, 2 pretext samples per image).

    python benchmarks/init_study.py --out benchmarks/out/init_study
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

from placerec.core.io import write_json, write_text
from placerec.evaluation.evaluate import evaluate_checkpoint, evaluate_index
from placerec.inference.build import build_index
from placerec.inference.options import EmbedOptions
from placerec.synth.scene import SceneConfig
from placerec.synth.warehouse import render_dataset
from placerec.training.init import TrainSpec
from placerec.training.pretext import RadialPatchTask
from placerec.training.pretrain import pretrain
from placerec.training.train import train
from placerec.training.trainer import OptimConfig

log = logging.getLogger("init_study")

PUBLISHED = {  # warehouse thesis, Table 4.2 (ResNet18, 438 cells): accuracy, regression L1 (m)
    "imagenet": (96.02, 0.066), "random": (86.56, 0.089), "ss4": (93.38, 0.070), "ss2": (15.06, None),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("benchmarks/out/init_study"))
    ap.add_argument("--full", action="store_true", help="published settings (hours to days on a CPU)")
    ap.add_argument("--rows", type=int, default=12, help="grid rows along the aisle (73 = the full aisle)")
    ap.add_argument("--size", type=int, default=64, help="network input side (the pretext leaves chance at 64)")
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--pretrain-epochs", type=int, default=6)
    ap.add_argument("--unlabelled", type=int, default=600)
    ap.add_argument("--patches", default="2,4,6", help="radial-patch counts (the thesis: 2..7)")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--tasks", default="classify,regress")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--models", default="efficientnet_lite0,resnet18", help="backbones to run")
    ap.add_argument("--pretrain-lr", type=float, default=1e-3, help="Adam learning rate of the pretext")
    ap.add_argument("--inits", default=None,
                    help="only these init rows, e.g. imagenet,imagenet+ss4 (default: every row of the study)")
    args = ap.parse_args()
    if args.full:
        args.rows, args.size, args.epochs, args.pretrain_epochs, args.unlabelled = 73, 224, 100, 100, 23000
        args.patches = "2,3,4,5,6,7"
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", stream=sys.stderr)
    torch.set_num_threads(2)
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    data = out / "warehouse"
    if not (data / "manifest.csv").is_file():
        render_dataset(data, SceneConfig(rows=args.rows, size=max(96, args.size)), sweeps=11,
                       unlabelled=args.unlabelled, workers=2)
    patches = [int(p) for p in args.patches.split(",")]
    mid = patches[len(patches) // 2]
    inits = {"efficientnet_lite0": ["random", *[f"ss{n}" for n in patches], "imagenet", f"imagenet+ss{mid}"],
             "resnet18": ["random", *[f"ss{n}" for n in patches]]}
    inits = {m: [n for n in names if args.inits is None or n in args.inits.split(",")]
             for m, names in inits.items() if m in args.models.split(",")}
    results = []
    if (out / "results.json").is_file():  # resume: keep finished (model, init, seed) rows
        results = json.loads((out / "results.json").read_text()).get("results", [])
    done = {(r["model"], r["init"], r["seed"]) for r in results}
    for model, names in inits.items():
        for name in names:
            if all((model, name, s) in done for s in range(args.seeds)):
                continue
            init = _init(name, model, data, out, args)
            for seed in range(args.seeds):
                if (model, name, seed) in done:
                    continue
                results.append(_run(model, name, init, seed, data, out, args))
                write_json(out / "results.json", {"args": vars(args) | {"out": str(out)}, "results": results})
    elapsed = time.time() - t_start
    summary = _summarise(results)
    machine = f"{_cpu_name()}, {torch.get_num_threads()} threads, torch {torch.__version__}"
    write_json(out / "results.json", {"args": vars(args) | {"out": str(out)}, "results": results, "summary": summary,
                                      "elapsed_s": elapsed, "machine": machine})
    _plot(results, out / "convergence.png")
    write_text(out / "table.md", _markdown(summary, args, elapsed, machine))
    print(_markdown(summary, args, elapsed, machine))


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return f"{line.split(':', 1)[1].strip()} x{__import__('placerec.core.workers', fromlist=['cpu_count']).cpu_count()}"
    except OSError:
        pass
    return platform.machine()


def _init(name: str, model: str, data: Path, out: Path, args: argparse.Namespace) -> str:
    if name in ("random", "imagenet"):
        return name
    base = "random"
    if name.startswith("imagenet+"):
        base, name = "imagenet", name.split("+", 1)[1]
    n = int(name[2:])
    ck = out / "pretext" / f"{model}_{base}_ss{n}.pt"
    if not _done(ck, args.pretrain_epochs):
        pretrain(data / "unlabelled", ck, RadialPatchTask(n, out_size=args.size, labels="relative"), model=model, init=base,
                 optim=OptimConfig(epochs=args.pretrain_epochs, batch=32, optimizer="adam", lr=args.pretrain_lr),
                 samples_per_image=2 if args.full else 1, workers=args.workers, resume=ck.is_file(), overwrite=True)
    return str(ck)


def _pretext_accuracy(init: str) -> float | None:
    """The pretext's training slot accuracy in its last epoch (did it leave chance?)."""
    from placerec.models.embedder import read_checkpoint

    if not init.endswith(".pt"):
        return None
    hist = read_checkpoint(init)["meta"].get("history", [])
    return hist[-1].get("train_slot_acc") if hist else None


def _done(ck: Path, epochs: int) -> bool:
    from placerec.models.embedder import read_checkpoint

    return ck.is_file() and len(read_checkpoint(ck)["meta"].get("history", [])) >= epochs


def _run(model: str, name: str, init: str, seed: int, data: Path, out: Path, args: argparse.Namespace) -> dict:
    res: dict = {"model": model, "init": name, "seed": seed, "pretext_train_acc": _pretext_accuracy(init)}
    opts = EmbedOptions(workers=0, cache_dir=None)
    for task in args.tasks.split(","):
        ck = out / "runs" / f"{model}_{name}_{task}_s{seed}.pt"
        t = time.time()
        if not _done(ck.with_suffix(".last.pt"), args.epochs):
            train(data / "manifest.csv", ck, TrainSpec(task=task, model=model, init=init, label="cell", size=args.size,
                                                       val_fraction=0.1),
                  OptimConfig(epochs=args.epochs, batch=16, seed=seed), workers=args.workers,
                  resume=ck.with_suffix(".last.pt").is_file(), overwrite=True)
        from placerec.models.embedder import read_checkpoint

        hist = read_checkpoint(ck.with_suffix(".last.pt"))["meta"]["history"]
        res[f"{task}_val_loss"] = [h.get("val_loss") for h in hist]
        res[f"{task}_train_s"] = time.time() - t
        rep = evaluate_checkpoint(ck, data / "manifest.csv", split="test", options=opts, latency_samples=0)
        if task == "classify":
            res["accuracy"] = rep["accuracy"]
            idx = out / "runs" / f"{model}_{name}_s{seed}_index"
            build_index(data / "manifest.csv", idx, model=str(ck), split="train", options=opts, overwrite=True)
            r = evaluate_index(idx, data / "manifest.csv", split="test", options=opts, latency_samples=0)
            res["recall@1"], res["recall@5"] = r["recall"]["1"], r["recall"]["5"]
        else:
            res["l1_m"] = rep["error"]["l1_m"]
        log.info("%s %s seed %d %s: %s", model, name, seed, task,
                 {k: v for k, v in res.items() if isinstance(v, float)})
    return res


def _summarise(results: list[dict]) -> list[dict]:
    rows = []
    keys = [(r["model"], r["init"]) for r in results]
    for model, init in dict.fromkeys(keys):
        rs = [r for r in results if r["model"] == model and r["init"] == init]
        row = {"model": model, "init": init, "seeds": len(rs), "pretext_train_acc": rs[0].get("pretext_train_acc")}
        for k in ("accuracy", "recall@1", "recall@5", "l1_m"):
            v = np.array([r[k] for r in rs if k in r], dtype=float)
            if v.size:
                row[k] = (float(v.mean()), float(v.std()))
        rows.append(row)
    return rows


def _fmt(v, pct: bool) -> str:
    if v is None:
        return "-"
    m, s = v
    return f"{100 * m:.1f} ± {100 * s:.1f}%" if pct else f"{m:.3f} ± {s:.3f}"


def _markdown(summary: list[dict], args: argparse.Namespace, elapsed: float, machine: str) -> str:
    lines = [
        f"Reduced protocol: {args.rows * 6} cells ({args.rows} rows x 6 columns, 1 ft), 8 sweeps train / 3 test, "
        f"{args.size} px input, {args.epochs} epochs, pretext {args.pretrain_epochs} epochs on {args.unlabelled} "
        f"unlabelled images, {args.seeds} seeds (mean ± std). Run time {elapsed / 60:.0f} min on {machine}.",
        "",
        "| model | init | pretext slot acc (last epoch, train) | cell accuracy | retrieval recall@1 | recall@5 | "
        "regression L1 (m) | published acc / L1 |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in summary:
        pub = PUBLISHED.get(r["init"].split("+")[0] if r["init"].startswith("ss") else r["init"])
        pub_s = "-" if pub is None else f"{pub[0]:.2f}% / {pub[1] if pub[1] is not None else '-'}"
        pa = r.get("pretext_train_acc")
        lines.append(f"| {r['model']} | {r['init']} | {'-' if pa is None else f'{pa:.3f}'} | "
                     f"{_fmt(r.get('accuracy'), True)} | "
                     f"{_fmt(r.get('recall@1'), True)} | {_fmt(r.get('recall@5'), True)} | "
                     f"{_fmt(r.get('l1_m'), False)} | {pub_s} |")
    return "\n".join(lines) + "\n"


def _plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, model in zip(axes, ("efficientnet_lite0", "resnet18")):
        for init in dict.fromkeys(r["init"] for r in results if r["model"] == model):
            curves = [r["classify_val_loss"] for r in results if r["model"] == model and r["init"] == init
                      and "classify_val_loss" in r]
            if not curves:
                continue
            c = np.array(curves, dtype=float)
            ep = np.arange(1, c.shape[1] + 1)
            ax.plot(ep, c.mean(0), marker="o", ms=3, label=init)
            ax.fill_between(ep, c.mean(0) - c.std(0), c.mean(0) + c.std(0), alpha=0.15)
        ax.set_title(f"{model}: validation loss (classification)")
        ax.set_xlabel("epoch")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


if __name__ == "__main__":
    main()
