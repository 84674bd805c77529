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

from placerec.augment import AugmentConfig  # noqa: E402
from placerec.build import build_index  # noqa: E402
from placerec.embed import EmbedOptions  # noqa: E402
from placerec.evaluate import evaluate_checkpoint, evaluate_index  # noqa: E402
from placerec.pretext import RadialPatchTask  # noqa: E402
from placerec.pretrain import pretrain  # noqa: E402
from placerec.train import TrainSpec, train  # noqa: E402
from placerec.trainer import OptimConfig  # noqa: E402


def _finished(ck: Path, epochs: int) -> bool:
    """A pretext checkpoint that completed its epochs (an interrupted run leaves fewer)."""
    log = ck.with_suffix(".log.csv")  # one line per finished epoch (the .pt may be an earlier best epoch)
    if not ck.is_file() or not log.is_file():
        return False
    return len(log.read_text().splitlines()) - 1 >= epochs


def run(data: Path, out: Path, init: str, seed: int, epochs: int, model: str) -> dict:
    path, _, k = init.partition(":")
    tag = (path if path in ("random", "imagenet") else Path(path).stem) + f"_{model}" + (f"_s1-{k}" if k else "") \
        + f"_seed{seed}"
    ck = out / f"{tag}.pt"
    done = out / f"{tag}.row.json"
    if done.is_file():  # finished by an earlier run of the study: its row, not a second training
        return json.loads(done.read_text())
    opts = EmbedOptions(workers=0, cache_dir=None)
    t = time.perf_counter()
    train(data / "manifest.csv", ck, TrainSpec(task="classify", model=model, init=path, label="cell", size=64,
                                               val_fraction=0.1, init_stages=int(k) if k else None),
          OptimConfig(epochs=epochs, batch=16, seed=seed), AugmentConfig(max_yaw_deg=0.0), workers=0)
    train_s = time.perf_counter() - t
    acc = evaluate_checkpoint(ck, data / "manifest.csv", split="test", options=opts, latency_samples=0)["accuracy"]
    idx = out / f"{tag}_index"
    build_index(data / "manifest.csv", idx, model=str(ck), split="train", options=opts)
    r = evaluate_index(idx, data / "manifest.csv", split="test", options=opts, latency_samples=0)
    row = {"model": model, "init": init, "seed": seed, "accuracy": acc, "recall@1": r["recall"]["1"],
           "voted": r["accuracy"], "train_s": train_s}
    done.write_text(json.dumps(row))
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/out/transfer_study"))
    ap.add_argument("--init", action="append", default=[])
    ap.add_argument("--pretext", action="append", default=[], help="N,LABELS,MAX_ROTATION,EPOCHS[,INIT]")
    ap.add_argument("--model", default="resnet18")
    ap.add_argument("--name", default=None, help="results file name (default: transfer_study[_MODEL])")
    ap.add_argument("--stages", type=int, default=3, help="K of the stages-1-K row added for each --pretext")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--stages-only", action="store_true",
                    help="for each --pretext, fine-tune only the stages-1-K row (whole-backbone transfer is known worse)")
    args = ap.parse_args()
    torch.set_num_threads(2)
    args.out.mkdir(parents=True, exist_ok=True)
    inits = list(args.init)
    for p in args.pretext:
        n, labels, rot, ep, *rest = p.split(",")
        base = rest[0] if rest else "random"
        suffix = "" if args.model == "resnet18" and base == "random" else f"_{args.model}_{base}"
        ck = args.out / f"pretext_{n}_{labels}_{rot}{suffix}.pt"
        if not _finished(ck, int(ep)):
            ck.unlink(missing_ok=True)  # an interrupted run's checkpoint: train it again
            pretrain(args.data / "unlabelled", ck, RadialPatchTask(int(n), out_size=64, labels=labels,
                                                                   max_rotation_deg=float(rot)),
                     model=args.model, init=base,
                     optim=OptimConfig(epochs=int(ep), batch=32, optimizer="adam", lr=1e-3), workers=0)
        inits += ([] if args.stages_only else [str(ck)]) + [f"{ck}:{args.stages}"]
    rows = []
    for init in inits:
        for seed in range(args.seeds):
            rows.append(run(args.data, args.out, init, seed, args.epochs, args.model))
            print(rows[-1], flush=True)
    table = [f"Model {args.model}, 64 px, {args.epochs} epochs.", "", "| init | seeds | cell accuracy | recall@1 | voted accuracy |", "|---|---|---|---|---|"]
    for init in inits:
        rs = [r for r in rows if r["init"] == init]
        f = {k: (100 * np.mean([r[k] for r in rs]), 100 * np.std([r[k] for r in rs]))
             for k in ("accuracy", "recall@1", "voted")}
        table.append(f"| {init} | {len(rs)} | " + " | ".join(f"{m:.1f} ± {s:.1f}%" for m, s in f.values()) + " |")
    cmd = "python benchmarks/transfer_study.py " + " ".join(sys.argv[1:])
    write(args.name or "transfer_study" + ("" if args.model == "resnet18" else f"_{args.model}"), {"machine": machine(), "command": cmd, "rows": rows}, "\n".join(table))


if __name__ == "__main__":
    main()
