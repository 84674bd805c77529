"""Does radial-patch pretraining pay at a fine-tuning budget? Random init against pretext inits,
whole backbone or its first stages only, on the study warehouse (docs/RESULTS.md §2d).

Fine-tuning: a ResNet18 classifier over the 72 cells, 64 px, 6 epochs, SGD lr 0.01, batch 16, no
yaw augmentation (the sweeps keep their heading; see §2d), one run per seed. Reported: cell
accuracy of the classifier and recall@1 / voted accuracy of its embedding in an index of the
training sweeps, both on the 3 held-out sweeps.

    python benchmarks/transfer_study.py --data benchmarks/out/init_study_v2/warehouse \
        --init random --init PRETEXT.pt --init PRETEXT.pt:3 --seeds 3

``--init`` is ``random``, ``imagenet`` or a checkpoint, with ``:K`` to take only its first K
backbone stages (the rest at their random init). ``--model efficientnet_lite0`` for the ImageNet rows.
``--pretext N,LABELS,ROTATION,EPOCHS`` first pretrains one (e.g. ``4,absolute,22.5,10``) into
``--out`` and adds it (whole, and stages 1-3) to the inits.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402

from placerec.data.augment import AugmentConfig  # noqa: E402
from placerec.evaluation.evaluate import evaluate_checkpoint, evaluate_index  # noqa: E402
from placerec.inference.build import build_index  # noqa: E402
from placerec.inference.options import EmbedOptions
from placerec.training.init import TrainSpec
from placerec.training.pretext import RadialPatchTask  # noqa: E402
from placerec.training.pretrain import pretrain  # noqa: E402
from placerec.training.train import train
from placerec.training.trainer import OptimConfig  # noqa: E402


def _finished(ck: Path, epochs: int) -> bool:
    """A pretext checkpoint that completed its epochs (an interrupted run leaves fewer)."""
    log = ck.with_suffix(".log.csv")  # one line per finished epoch (the .pt may be an earlier best epoch)
    if not ck.is_file() or not log.is_file():
        return False
    return len(log.read_text().splitlines()) - 1 >= epochs


def _pretext_accuracies(init: str, seeds: int) -> str:
    """The last epoch's slot accuracy on held-out images (training accuracy in logs from before it was
    recorded) of the pretext behind ``init`` (one per seed where each seed has its own), from its
    log; ``-`` for random/imagenet."""
    path = init.partition(":")[0]
    if not path.endswith(".pt"):
        return "-"
    accs = []
    for seed in range(seeds) if "{seed}" in path else [0]:
        log = Path(path.replace("{seed}", str(seed))).with_suffix(".log.csv")
        lines = log.read_text().splitlines() if log.is_file() else []
        if len(lines) < 2:
            accs.append("?")
            continue
        head, last = lines[0].split(","), lines[-1].split(",")
        col = "val_slot_acc" if "val_slot_acc" in head else "train_slot_acc"  # held-out images where recorded
        accs.append(f"{float(last[head.index(col)]):.2f}")
    return ", ".join(accs)


def _run_name(init: str, seed: int, model: str, task: str) -> tuple[str, str]:
    """``init``'s weights path for ``seed`` (``{seed}`` filled in: a pretext per seed) and the name of
    its fine-tuning run (checkpoint, log and row files in ``--out``)."""
    path, _, k = init.partition(":")
    path = path.replace("{seed}", str(seed))
    tag = (path if path in ("random", "imagenet") else Path(path).stem) + f"_{model}" + (f"_s1-{k}" if k else "") \
        + f"_seed{seed}" + ("" if task == "classify" else f"_{task}")
    return path, tag


def _label(init: str) -> str:
    """A short name of an init for tables and legends: ``3 patches (absolute, ±30°) from imagenet,
    stages 1-4`` for ``.../pretext_3_absolute_30.0_efficientnet_lite0_imagenet.pt:4``; others as given."""
    import re

    path, _, k = init.partition(":")
    m = re.fullmatch(r"pretext_(\d+)_(\w+?)_([\d.]+)(?:_\w+?_(random|imagenet))?(?:_seed\{seed\})?\.pt",
                     Path(path).name)
    if not m:
        return init
    n, labels, rot, base = m.groups()
    return (f"{n} patches ({labels}, ±{float(rot):g}°)" + (f" from {base}" if base and base != "random" else "")
            + (f", stages 1-{k}" if k else ", whole"))


def _plot_convergence(out: Path, inits: list[str], seeds: int, model: str, task: str, path: Path) -> None:
    """The thesis's Figure 4.1 on our runs: validation loss against fine-tuning epoch, one line per
    init (mean over seeds, the band min to max), from each run's log."""
    from placerec.core.figures import plt, save_figure

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for init in inits:
        curves = []
        for seed in range(seeds):
            log = out / f"{_run_name(init, seed, model, task)[1]}.log.csv"
            if log.is_file():
                lines = [ln.split(",") for ln in log.read_text().splitlines()]
                col = lines[0].index("val_loss")
                curves.append([float(r[col]) for r in lines[1:]])
        n = min((len(c) for c in curves), default=0)
        if not n:
            continue
        a = np.array([c[:n] for c in curves])
        ep = np.arange(1, n + 1)
        label = _label(init)
        line, = ax.plot(ep, a.mean(0), marker="o", label=f"{label} ({len(curves)} seeds)")
        ax.fill_between(ep, a.min(0), a.max(0), color=line.get_color(), alpha=0.2)
    ax.set_xlabel("fine-tuning epoch")
    ax.set_ylabel("validation loss")
    ax.set_title(f"{model}, {task}: validation loss by init (band: min-max over seeds)")
    ax.legend(fontsize=7)
    save_figure(fig, path)


def run(data: Path, out: Path, init: str, seed: int, epochs: int, model: str, batch: int = 16,
        yaw: float | None = 0.0, task: str = "classify") -> dict:
    path, tag = _run_name(init, seed, model, task)
    k = init.partition(":")[2]
    ck = out / f"{tag}.pt"
    done = out / f"{tag}.row.json"
    if done.is_file():  # finished by an earlier run of the study: its row, not a second training
        return json.loads(done.read_text())
    opts = EmbedOptions(workers=0, cache_dir=None)
    if init == "untrained":  # the control: the same architecture with its random init, no training
        idx = out / f"{tag}_index"
        build_index(data / "manifest.csv", idx, model=model, weights="random", input_size=64, split="train",
                    options=opts, overwrite=True)
        row = {"model": model, "init": init, "seed": seed, "accuracy": float("nan"), "train_s": 0.0,
               **_recalls(evaluate_index(idx, data / "manifest.csv", split="test", options=opts, latency_samples=0))}
        done.write_text(json.dumps(row))
        return row
    t = time.perf_counter()
    train(data / "manifest.csv", ck, TrainSpec(task=task, model=model, init=path, label="cell", size=64,
                                               val_fraction=0.1, init_stages=int(k) if k else None),
          OptimConfig(epochs=epochs, batch=batch, seed=seed), AugmentConfig(max_yaw_deg=yaw), workers=0, overwrite=True)
    train_s = time.perf_counter() - t
    rep = evaluate_checkpoint(ck, data / "manifest.csv", split="test", options=opts, latency_samples=0)
    if task == "regress":  # the thesis's second table: mean L1 per coordinate of x,y on the held-out sweeps
        row = {"model": model, "init": init, "seed": seed, "task": task, "l1_m": rep["error"]["l1_m"],
               "median_m": rep["error"]["median_m"], "train_s": train_s}
        done.write_text(json.dumps(row))
        return row
    acc = rep["accuracy"]
    idx = out / f"{tag}_index"
    build_index(data / "manifest.csv", idx, model=str(ck), split="train", options=opts, overwrite=True)
    r = evaluate_index(idx, data / "manifest.csv", split="test", options=opts, latency_samples=0)
    row = {"model": model, "init": init, "seed": seed, "accuracy": acc, "train_s": train_s, **_recalls(r)}
    done.write_text(json.dumps(row))
    return row


def _recalls(rep: dict) -> dict:
    """recall@1 with the report's positives (same cell) and within 0.5 / 1 m, and voted accuracy."""
    rad = rep.get("recall_radius") or {}
    return {"recall@1": rep["recall"]["1"], "recall@1_0.5m": rad.get("0.5", {}).get("1", float("nan")),
            "recall@1_1m": rad.get("1", {}).get("1", float("nan")), "voted": rep["accuracy"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/out/transfer_study"))
    ap.add_argument("--init", action="append", default=[],
                    help="random, imagenet, untrained (the control: random weights, no fine-tuning), a weights "
                         "file or a pretext checkpoint, with :K for its stages 1-K")
    ap.add_argument("--pretext", action="append", default=[], help="N,LABELS,MAX_ROTATION,EPOCHS[,INIT]")
    ap.add_argument("--model", default="resnet18")
    ap.add_argument("--name", default=None, help="results file name (default: transfer_study[_MODEL])")
    ap.add_argument("--stages", type=int, default=3, help="K of the stages-1-K row added for each --pretext")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--task", default="classify", choices=["classify", "regress"],
                    help="classify: cell accuracy and the embedding's recall; regress: x,y L1 (m)")
    ap.add_argument("--yaw", default="0", help="yaw augmentation bound, degrees, or 'measured' (train's default)")
    ap.add_argument("--whole-only", action="store_true",
                    help="for each --pretext, fine-tune only the whole-backbone row (stages 1-K at random late "
                         "stages needs more than a few epochs)")
    ap.add_argument("--pretext-per-seed", action="store_true",
                    help="train each --pretext once per seed (seed s fine-tunes from pretext seed s)")
    ap.add_argument("--stages-only", action="store_true",
                    help="for each --pretext, fine-tune only the stages-1-K row (whole-backbone transfer is known worse)")
    args = ap.parse_args()
    torch.set_num_threads(2)
    args.out.mkdir(parents=True, exist_ok=True)
    inits = list(dict.fromkeys(args.init))
    for p in args.pretext:
        n, labels, rot, ep, *rest = p.split(",")
        base = rest[0] if rest else "random"
        suffix = "" if args.model == "resnet18" and base == "random" else f"_{args.model}_{base}"
        name = f"pretext_{n}_{labels}_{rot}{suffix}" + ("_seed{seed}" if args.pretext_per_seed else "")
        for seed in range(args.seeds if args.pretext_per_seed else 1):
            ck = args.out / (name.replace("{seed}", str(seed)) + ".pt")
            if not _finished(ck, int(ep)):
                ck.unlink(missing_ok=True)  # an interrupted run's checkpoint: train it again
                pretrain(args.data / "unlabelled", ck, RadialPatchTask(int(n), out_size=64, labels=labels,
                                                                       max_rotation_deg=float(rot)),
                         model=args.model, init=base,
                         optim=OptimConfig(epochs=int(ep), batch=32, optimizer="adam", lr=1e-3, seed=seed),
                         workers=0, overwrite=True)
        ck = args.out / f"{name}.pt"
        inits += ([] if args.stages_only else [str(ck)]) + ([] if args.whole_only else [f"{ck}:{args.stages}"])
    rows = []
    for init in inits:
        for seed in range(1 if init == "untrained" else args.seeds):  # the control has no seed to vary
            rows.append(run(args.data, args.out, init, seed, args.epochs, args.model, args.batch,
                            None if args.yaw == "measured" else float(args.yaw), args.task))
            print(rows[-1], flush=True)
    table = [f"Model {args.model}, 64 px, {args.epochs} epochs, batch {args.batch}, yaw {args.yaw}, task {args.task}.",
             ""]
    if args.task == "regress":
        table += ["| init | seeds | L1 per coordinate | median error |", "|---|---|---|---|"]
        for init in inits:
            rs = [r for r in rows if r["init"] == init]
            table.append(f"| {_label(init)} | {len(rs)} | " + " | ".join(
                f"{np.mean([r[k] for r in rs]):.3f} ± {np.std([r[k] for r in rs]):.3f} m" for k in ("l1_m", "median_m"))
                + " |")
    else:
        table += ["| init | seeds | pretext slot accuracy, last epoch (per seed) | cell accuracy | recall@1 <= 0.5 m "
                  "| recall@1 <= 1 m | voted cell accuracy |", "|---|---|---|---|---|---|---|"]
        for init in inits:
            rs = [r for r in rows if r["init"] == init]
            f = {k: (100 * np.mean([r.get(k, np.nan) for r in rs]), 100 * np.std([r.get(k, np.nan) for r in rs]))
                 for k in ("accuracy", "recall@1_0.5m", "recall@1_1m", "voted")}
            table.append(f"| {_label(init)} | {len(rs)} | {_pretext_accuracies(init, args.seeds)} | "
                         + " | ".join("-" if np.isnan(m) else f"{m:.1f} ± {s:.1f}%" for m, s in f.values()) + " |")
    _plot_convergence(args.out, inits, args.seeds, args.model, args.task,
                      Path(__file__).parent / "results" / f"{args.name or 'transfer_study'}.png")
    cmd = "python benchmarks/transfer_study.py " + " ".join(sys.argv[1:])
    write(args.name or "transfer_study" + ("" if args.model == "resnet18" else f"_{args.model}"), {"machine": machine(), "command": cmd, "rows": rows}, "\n".join(table))


if __name__ == "__main__":
    main()
