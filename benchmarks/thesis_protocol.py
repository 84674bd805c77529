"""The thesis's protocol once (issue #43, deliverable 3): a 4-patch radial-patch pretext at the published
budget, then a cell classifier fine-tuned from its stem against one from a random init at the same budget,
on robot revisits of the built-in warehouse. Every stage resumes where a killed run stopped (the pretext
and the two fine-tunings per epoch, the rest per stage), so it runs in the background over days on a CPU:

    nohup nice -n 19 python benchmarks/thesis_protocol.py --work /tmp/thesis > /tmp/thesis.log 2>&1 &

Settings, the ``full`` row of :data:`placerec.training.presets.PRESETS` (what ``placerec demo --full`` runs):
a warehouse of 11 sweeps at 256 px and 2,000 unlabelled images, network input 224 px; the pretext 4 patches,
absolute labels within a quarter slot (22.5 degrees), 100 epochs of 2 samples per image, Adam 1e-3 as the
demo's pretext, x0.1 every 20 epochs; the classifiers 100 epochs, batch 16, x0.1 every 20, the stem
(``init_stages=1``, train's default for a ResNet18 pretext) against random. Scored as ``placerec demo``:
recall@1 within 1 m of an index of the training sweeps in each classifier's backbone, on the held-out days'
robot queries, beside the untrained control's index. Each stage's measured hours go in the results, with a
projection of the unfinished ones from their first epochs.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402

from placerec.evaluation.evaluate import evaluate_index  # noqa: E402
from placerec.inference.build import build_index  # noqa: E402
from placerec.inference.options import EmbedOptions  # noqa: E402
from placerec.training.init import TrainSpec  # noqa: E402
from placerec.training.presets import PRESETS  # noqa: E402
from placerec.training.pretext import RadialPatchTask, largest_rotation  # noqa: E402
from placerec.training.pretrain import pretrain  # noqa: E402
from placerec.training.train import train  # noqa: E402
from placerec.training.trainer import OptimConfig  # noqa: E402

FULL = PRESETS["full"]


def epochs_done(ckpt: Path) -> tuple[int, float]:
    """Finished epochs of a run and their seconds, from its log (one row per epoch)."""
    log = ckpt.with_suffix(".log.csv")
    if not log.is_file():
        return 0, 0.0
    with open(log, newline="") as fh:
        rows = list(csv.DictReader(fh))
    return len(rows), sum(float(r.get("seconds") or 0) for r in rows)


def status(work: Path) -> dict[str, Any]:
    """Each long stage's epochs done, hours spent and hours left at its mean epoch so far."""
    out = {}
    for name, total in (("pretext", FULL.pretrain_epochs), ("stem", FULL.train_epochs), ("random", FULL.train_epochs)):
        done, secs = epochs_done(work / f"{name}.pt")
        out[name] = {"epochs_done": done, "epochs": total, "hours_spent": secs / 3600,
                     "hours_left": (total - done) * secs / max(done, 1) / 3600 if done else None}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, required=True, help="data, checkpoints and reports (a rerun resumes)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--status", action="store_true", help="print the stages' progress and the hours left, then stop")
    args = ap.parse_args()
    work, data = args.work, args.work / "warehouse"
    if args.status:
        print(json.dumps(status(work), indent=1))
        return
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if not (data / "manifest.csv").is_file():
        subprocess.run(["placerec", "synth", "warehouse", str(data), "--sweeps", "11", "--size", str(FULL.image_size),
                        "--unlabelled", str(FULL.unlabelled), "--sequences", "0", "--seed", str(args.seed), "--quiet"],
                       check=True)
    render_s = time.perf_counter() - t0
    pt = work / "pretext.pt"
    task = RadialPatchTask(FULL.patches, out_size=FULL.input_size, labels="absolute",
                           max_rotation_deg=largest_rotation(FULL.patches, "absolute"))
    if epochs_done(pt)[0] < FULL.pretrain_epochs:
        pretrain(data / "unlabelled", pt, task, model="resnet18", init="random",
                 optim=OptimConfig(epochs=FULL.pretrain_epochs, batch=32, lr=1e-3, optimizer="adam", step=FULL.step,
                                   seed=args.seed),
                 samples_per_image=FULL.samples_per_image, resume=pt.is_file(), overwrite=not pt.is_file())
    for name, init, stages in (("stem", str(pt), 1), ("random", "random", None)):
        ck = work / f"{name}.pt"
        if epochs_done(ck)[0] < FULL.train_epochs:
            spec = TrainSpec(task="classify", model="resnet18", init=init, label="cell", size=FULL.input_size,
                             val_fraction=0.1, init_stages=stages)
            resumable = (work / f"{name}.last.pt").is_file()
            train(data / "manifest.csv", ck, spec, OptimConfig(epochs=FULL.train_epochs, batch=FULL.batch,
                                                               step=FULL.step, seed=args.seed),
                  resume=resumable, overwrite=not resumable)
    rows = {}
    opts = EmbedOptions(workers=2)
    for label, kw in (("untrained ResNet18 (random weights, control)",
                       dict(model="resnet18", weights="random", input_size=FULL.input_size)),
                      ("fine-tuned from a random init", dict(model=str(work / "random.pt"))),
                      ("fine-tuned from the 4-patch pretext's stem", dict(model=str(work / "stem.pt")))):
        tag = label.split(" (")[0].replace(" ", "_").replace("'", "")
        idx, rep_dir = work / f"index_{tag}", work / f"report_{tag}"
        if not (rep_dir / "report.json").is_file():
            build_index(data / "manifest.csv", idx, split="train", options=opts, overwrite=True, **kw)
            evaluate_index(idx, data / "manifest.csv", split="test", positives="radius:1", out_dir=rep_dir,
                           options=opts, overwrite=True)
        rep = json.loads((rep_dir / "report.json").read_text())
        rows[label] = {"recall_at_1_within_1m": rep["recall"]["1"], "recall_at_5_within_1m": rep["recall"]["5"]}
    st = status(work)
    table = "\n".join(["| row | recall@1 within 1 m | recall@5 within 1 m |", "|---|---|---|",
                       *(f"| {k} | {100 * v['recall_at_1_within_1m']:.1f}% | {100 * v['recall_at_5_within_1m']:.1f}% |"
                         for k, v in rows.items())])
    hours = ", ".join(f"{k} {v['hours_spent']:.1f} h ({v['epochs_done']} epochs)" for k, v in st.items())
    write("thesis_protocol", {"machine": machine(), "command": " ".join(sys.argv), "preset": asdict(FULL),
                              "results": rows, "stages": st, "render_s": render_s},
          f"One seed, the `full` preset (4 patches, 224 px, 100 epochs). Hours: {hours}.\n\n" + table)


if __name__ == "__main__":
    main()
