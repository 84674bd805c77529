"""Defaults chosen on a tuning day, reported on the test days (issue #44: no default chosen on the numbers it
reports).

    python benchmarks/tuning_days.py --data /tmp/btune/wh

Renders the built-in warehouse (438 cells, 6 sweeps: 4 of references, 2 of held-out robot queries, and one
tuning day of robot queries apart from both, ``split=tune``; 2 drives on the test days and 2 on the tuning
day), builds the default image index of the training sweeps, and for each setting below scores every value
on the tuning day, chooses the best there, and reports every value on the test days, the chosen one marked:

- the index's yaw search (``index build``'s query rotations, :data:`placerec.inference.build.QUERY_ROTATIONS`):
  1, 2, 4 or 8 turns, by recall@1 within 1 m;
- the tracker's yaw search (:data:`placerec.tracking.track.TRACK_ROTATIONS`): 4 or 8 turns, by the share of
  frames within 0.5 m of the truth (the particle filter with wheel odometry).

An untrained control row (a random-weight ResNet18 index, the default yaw search) keeps the table honest.
Writes benchmarks/results/tuning_days.{json,md}.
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

from placerec.core.workers import cpu_count  # noqa: E402
from placerec.evaluation.evaluate import evaluate_index  # noqa: E402
from placerec.inference.build import QUERY_ROTATIONS, build_index  # noqa: E402
from placerec.inference.query import IndexLocalizer  # noqa: E402
from placerec.synth.scene import SceneConfig  # noqa: E402
from placerec.synth.warehouse import render_dataset  # noqa: E402
from placerec.tracking.track import TRACK_ROTATIONS, evaluate_track  # noqa: E402

INDEX_ROTATIONS = (1, 2, 4, 8)
TRACKER_ROTATIONS = (4, 8)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", type=Path, default=None, help="render into (or reuse) this folder")
    ap.add_argument("--rows", type=int, default=73)
    ap.add_argument("--sweeps", type=int, default=6)
    ap.add_argument("--frames", type=int, default=300, help="frames per drive")
    args = ap.parse_args()
    t0 = time.time()
    data = args.data or Path(tempfile.mkdtemp(prefix="placerec-tuning-")) / "wh"
    t = time.time()
    render_dataset(data, SceneConfig(rows=args.rows), sweeps=args.sweeps, unlabelled=0, workers=cpu_count(),
                   sequences=2, sequence_frames=args.frames, tuning_days=1)
    render_s = time.time() - t
    man = data / "manifest.csv"
    res: dict = {"machine": machine(), "command": "python benchmarks/tuning_days.py " + " ".join(sys.argv[1:]),
                 "render_s": render_s, "settings": {}}
    idx, control = data.parent / "index_default", data.parent / "index_control"
    for d, kw in ((idx, {}), (control, {"model": "resnet18", "weights": "random"})):
        shutil.rmtree(d, ignore_errors=True)
        build_index(man, d, split="train", overwrite=True, **kw)

    def index_score(index: Path, split: str, rotations: int) -> dict:
        rep = evaluate_index(index, man, split=split, rotations=rotations, latency_samples=0)
        return {"recall@1_1m": rep["recall_radius"]["1"]["1"], "accuracy": rep["accuracy"],
                "median_m": rep["error"]["median_m"], "queries": rep["queries"]}

    lines = ["| setting | value | tuning day | test days | chosen on the tuning day | shipped default |",
             "|---|---|---|---|---|---|"]
    rows = {r: {"tune": index_score(idx, "tune", r), "test": index_score(idx, "test", r)} for r in INDEX_ROTATIONS}
    best = max(INDEX_ROTATIONS, key=lambda r: rows[r]["tune"]["recall@1_1m"])
    res["settings"]["index rotations"] = {"values": rows, "chosen": best, "default": QUERY_ROTATIONS}
    for r in INDEX_ROTATIONS:
        lines.append(f"| index yaw search (recall@1 within 1 m) | {r} | {100 * rows[r]['tune']['recall@1_1m']:.1f}% "
                     f"| {100 * rows[r]['test']['recall@1_1m']:.1f}% | {'yes' if r == best else ''} | "
                     f"{'yes' if r == QUERY_ROTATIONS else ''} |")
    ctl = {"tune": index_score(control, "tune", QUERY_ROTATIONS), "test": index_score(control, "test", QUERY_ROTATIONS)}
    res["control"] = ctl
    lines.append(f"| control: untrained ResNet18 index | {QUERY_ROTATIONS} | {100 * ctl['tune']['recall@1_1m']:.1f}% | "
                 f"{100 * ctl['test']['recall@1_1m']:.1f}% | | |")

    loc = IndexLocalizer(idx, k=10)

    def track_score(folder: str, rotations: int) -> dict:
        rep = evaluate_track(loc, data / folder / "manifest.csv", method="filter", rotations=rotations)
        tr = rep["tracker"]
        return {"within_0.5m": tr["within_fix_radius"], "accuracy": tr["accuracy"], "frames": rep["frames"]}

    trows = {r: {"tune": track_score("tune_sequences", r), "test": track_score("sequences", r)}
             for r in TRACKER_ROTATIONS}
    tbest = max(TRACKER_ROTATIONS, key=lambda r: trows[r]["tune"]["within_0.5m"])
    res["settings"]["tracker rotations"] = {"values": trows, "chosen": tbest, "default": TRACK_ROTATIONS}
    for r in TRACKER_ROTATIONS:
        lines.append(f"| tracker yaw search (frames within 0.5 m) | {r} | {100 * trows[r]['tune']['within_0.5m']:.1f}% "
                     f"| {100 * trows[r]['test']['within_0.5m']:.1f}% | {'yes' if r == tbest else ''} | "
                     f"{'yes' if r == TRACK_ROTATIONS else ''} |")
    res["elapsed_s"] = time.time() - t0
    n_tune, n_test = rows[1]["tune"]["queries"], rows[1]["test"]["queries"]
    write("tuning_days", res, "\n".join(lines) + f"\n\n{args.rows * 6} cells; references: the {args.sweeps - 2} "
          f"training sweeps; tuning day: {n_tune} robot queries and 2 drives of {args.frames} frames (split=tune, "
          f"tune_sequences/); test days: {n_test} robot queries and 2 drives (sequences/). Default index: "
          f"EfficientNet-Lite0 ImageNet, its default descriptor; tracker: particle filter with wheel odometry, "
          f"k = 10. Rendering {render_s:.0f} s; total {res['elapsed_s'] / 60:.1f} min.")


if __name__ == "__main__":
    main()
