"""`train`'s yaw augmentation chosen on a tuning day, reported on the test days (issue #44)

    python benchmarks/train_yaw.py --data /tmp/btyaw/wh

`train` turns each training image about its centre by up to the spread of the headings its place was seen
with (:func:`placerec.data.augment.yaw_from_headings`) plus ``YAW_MARGIN_DEG``: on the built-in warehouse,
whose references of a place share one heading up to noise, that is +-10.5 degrees, while the robot's queries face
either way along the aisle and turn. This fine-tunes the demo's best trained row (ImageNet EfficientNet-Lite0,
the 438-cell classifier at 64 px, the demo's 3 epochs, batch 32) at several ``--max-yaw`` values, the rule's
own among them, builds each embedder's index of the training sweeps and scores recall@1 within 1 m (the
index's default yaw search) on the tuning day (``split=tune``) and on the test days. The value with the best
tuning-day recall is chosen (a tie within 0.5 points keeps the rule); the test days are reported, not chosen
on. Seeds 0 and 1 of each value, their mean is what is compared. The untrained ResNet18 index is the control.
Writes benchmarks/results/train_yaw.{json,md}.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402

from placerec.core.cpus import cpu_count  # noqa: E402
from placerec.data.augment import AugmentConfig, yaw_from_headings  # noqa: E402
from placerec.data.manifest import read_manifest  # noqa: E402
from placerec.evaluation.evaluate import evaluate_index  # noqa: E402
from placerec.inference.build import build_index  # noqa: E402
from placerec.inference.options import EmbedOptions  # noqa: E402
from placerec.synth.scene import SceneConfig  # noqa: E402
from placerec.synth.warehouse import render_dataset  # noqa: E402
from placerec.training.init import TrainSpec  # noqa: E402
from placerec.training.train import train  # noqa: E402
from placerec.training.trainer import OptimConfig  # noqa: E402

VALUES = (0.0, None, 30.0, 90.0)  # degrees; None: the rule (measured spread + YAW_MARGIN_DEG)
SEEDS = (0, 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=None, help="render into (or reuse) this folder")
    ap.add_argument("--rows", type=int, default=73)
    ap.add_argument("--sweeps", type=int, default=6)
    ap.add_argument("--epochs", type=int, default=3)
    args = ap.parse_args()
    t0 = time.time()
    data = args.data or Path(tempfile.mkdtemp(prefix="placerec-yaw-")) / "wh"
    render_dataset(data, SceneConfig(rows=args.rows), sweeps=args.sweeps, unlabelled=0, workers=cpu_count(),
                   tuning_days=1)
    render_s = time.time() - t0
    man = data / "manifest.csv"
    m = read_manifest(man).trainable()
    import numpy as np

    rule = yaw_from_headings(np.array([float(r.get("heading") or "nan") for r in m.rows]), m.labels("cell"))
    opts = EmbedOptions(workers=cpu_count())

    def scores(index: Path) -> dict[str, float]:
        return {s: evaluate_index(index, man, split=s, latency_samples=0, options=opts)["recall_radius"]["1"]["1"]
                for s in ("tune", "test")}

    control = data.parent / "index_control"
    build_index(man, control, split="train", model="resnet18", weights="random", input_size=64, options=opts,
                overwrite=True)
    rows: list[dict[str, Any]] = [{"max_yaw": "control", **scores(control)}]
    for v in VALUES:
        per_seed = []
        for seed in SEEDS:
            t = time.time()
            emb = data.parent / f"lite0_yaw{'rule' if v is None else f'{v:g}'}_s{seed}.pt"
            train(man, emb, TrainSpec(task="classify", model="efficientnet_lite0", init="imagenet", label="cell",
                                      size=64, val_fraction=0.1),
                  OptimConfig(epochs=args.epochs, batch=32, seed=seed), AugmentConfig(max_yaw_deg=v),
                  workers=cpu_count(), overwrite=True)
            index = data.parent / f"index_{emb.stem}"
            build_index(man, index, split="train", model=str(emb), options=opts, overwrite=True)
            per_seed.append({"seed": seed, **scores(index), "s": time.time() - t})
            print(v, per_seed[-1], flush=True)
        rows.append({"max_yaw": "rule" if v is None else v, "degrees": rule if v is None else v, "seeds": per_seed,
                     **{s: float(np.mean([p[s] for p in per_seed])) for s in ("tune", "test")}})
    trained = rows[1:]
    best = max(trained, key=lambda r: r["tune"])
    ruled = next(r for r in trained if r["max_yaw"] == "rule")
    chosen = ruled if best["tune"] - ruled["tune"] < 0.005 else best

    def pc(v: float) -> str:
        return f"{100 * v:.1f}%"

    lines = ["| yaw augmentation | tuning day (seeds 0, 1) | test days (seeds 0, 1) |", "|---|---|---|"]
    for r in rows:
        if r["max_yaw"] == "control":
            lines.append(f"| control: untrained ResNet18 index | {pc(r['tune'])} | {pc(r['test'])} |")
            continue
        name = f"the rule (+-{r['degrees']:.1f} deg)" if r["max_yaw"] == "rule" else f"+-{r['degrees']:g} deg"
        mark = "**" if r is chosen else ""
        lines.append(f"| {mark}{name}{mark} | {pc(r['tune'])} (" + ", ".join(pc(p["tune"]) for p in r["seeds"])
                     + f") | {pc(r['test'])} (" + ", ".join(pc(p["test"]) for p in r["seeds"]) + ") |")
    res = {"machine": machine(), "command": "python benchmarks/train_yaw.py " + " ".join(sys.argv[1:]),
           "rule_degrees": rule, "chosen": chosen["max_yaw"], "rows": rows, "render_s": render_s,
           "elapsed_s": time.time() - t0}
    write("train_yaw", res, "\n".join(lines) + f"\n\nRecall@1 within 1 m of the index of each fine-tuned embedder "
          f"(ImageNet EfficientNet-Lite0, 438-cell classifier, 64 px, {args.epochs} epochs, batch 32), "
          f"{args.sweeps - 2} reference sweeps; the tuning day's 438 robot queries choose (bold), the test days' "
          f"876 report. Rendering {render_s:.0f} s, total {res['elapsed_s'] / 60:.1f} min.")


if __name__ == "__main__":
    main()
