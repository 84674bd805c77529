"""The odometry CNN's recipe chosen on tuning drives, reported on the test drives (issue #44: no default chosen
on the numbers it reports).

    python benchmarks/odometry_tuning.py --data /tmp/bodo

docs/RESULTS.md §6 chose two parts of the recipe of ``placerec odometry train`` (the turn limit of the
azimuth alignment, :data:`placerec.odometry.lidar.MAX_TURN_DEG`, and the turn's weight in the loss,
:attr:`OdometrySpec.turn_weight`) on seq04 and seq05, the drives §10 reports. Here a rendering with §10's
settings (10 drives of 250 VLP-16 sweeps at 5 Hz, 16 x 360 range images) is split three ways by whole drives:
seq00-03 train, seq06 and seq07 are the tuning drives, seq04 and seq05 the test drives. The turn weight (0.1,
the default, against 1) is trained once each (20 epochs, bf16 where the CPU has it, seed 0; about 20 minutes
each on 2 cores) and scored on both; the one with the lowest drift (evo's RPE over 10 m, per metre: what a
tracker integrating the odometry feels, heading and distance together) on the tuning drives is chosen, and one
within 5% of the default's drift there is a tie that keeps the default. ``--all`` adds the alignment without
its turn limit (a bound against a failure measured in §6 more than a tuned value). ICP (nothing learnt; the
default without a model) is the reference row. Models already trained in ``--data`` are scored, not trained
again.

Writes benchmarks/results/odometry_tuning.{json,md}.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import sys
import time
from collections.abc import Iterator
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402
from odometry import split_drives  # noqa: E402

from placerec.core.cpus import cpu_count  # noqa: E402
from placerec.odometry import lidar  # noqa: E402
from placerec.odometry.lidar import OdometrySpec, run_odometry, train_odometry  # noqa: E402
from placerec.synth.scene import SceneConfig  # noqa: E402
from placerec.synth.warehouse import render_dataset  # noqa: E402
from placerec.training.trainer import OptimConfig  # noqa: E402

# (name, turn limit in degrees, turn weight); the first is the shipped recipe. The turn limit is a bound, not a
# tuned value: unbounded, the alignment put 8 of 5,904 straight training pairs at 179-180 deg (RESULTS §6); its
# variant ("no turn limit (180 deg)", 180.0, 0.1) runs with --all (20 more minutes on 2 cores)
VARIANTS = (("default: turn limit 90 deg, turn weight 0.1", 90.0, 0.1),
            ("turn weight 1", 90.0, 1.0))
NO_LIMIT = ("no turn limit (180 deg)", 180.0, 0.1)
TIE = 0.05  # relative drift: within 5% of the default's on the tuning drives is a tie


@contextlib.contextmanager
def turn_limit(deg: float) -> Iterator[None]:
    """The alignment's turn limit for a block (training and estimating): azimuth_shifts' default argument."""
    old = lidar.azimuth_shifts.__defaults__
    lidar.azimuth_shifts.__defaults__ = (deg,)
    try:
        yield
    finally:
        lidar.azimuth_shifts.__defaults__ = old


def scores(rep: dict) -> dict:
    return {"trans_err_mean_cm": 100 * rep["trans_err_mean_m"], "trans_err_max_cm": 100 * rep["trans_err_max_m"],
            "heading_err_mean_deg": rep["heading_err_mean_deg"], "drift_per_m": rep["drift_per_m"],
            "ms_per_estimate": rep["ms_per_estimate"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=Path("/tmp/placerec-odometry-tuning"))
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument("--all", action="store_true", help="also the variant without the turn limit")
    args = ap.parse_args()
    t0 = time.time()
    base = args.data
    cfg = SceneConfig(rows=73, size=128, sensors="camera,lidar", lidar_bins=360, drive_rate=5.0)
    data = render_dataset(base / "wh", cfg, sweeps=4, unlabelled=0, workers=cpu_count(), sequences=10,
                          sequence_frames=250)
    render_s = time.time() - t0
    seqs = data / "sequences" / "manifest.csv"
    train_csv, test_csv, _ = split_drives(seqs, base, 0, [4, 5], 4)  # seq00-03 train (the first 4 of the rest)
    _, tune_csv, _ = split_drives(seqs, base / "tune", 0, [6, 7], 0)
    splits = {"tune": tune_csv, "test": test_csv}
    icp = {s: run_odometry(None, p, methods=["icp"])["methods"]["icp"] for s, p in splits.items()}
    rows = [{"variant": "control: no motion (every step estimated as zero; its error is the step)",
             **{s: {"trans_err_mean_cm": 100 * r["mean_step_m"], "trans_err_max_cm": None,
                    "heading_err_mean_deg": None, "drift_per_m": None, "ms_per_estimate": 0.0}
                for s, r in icp.items()}},
            {"variant": "ICP (nothing learnt)", **{s: scores(r) for s, r in icp.items()}}]
    for name, limit, weight in (*VARIANTS, NO_LIMIT) if args.all else VARIANTS:
        model = base / f"odo_{limit:g}_{weight:g}.pt"
        with turn_limit(limit):
            if not model.is_file():  # else trained by an earlier run of this command: its seconds from its log
                train_odometry(train_csv, model, OdometrySpec(turn_weight=weight),
                               OptimConfig(epochs=args.epochs, lr=1e-3, batch=32, optimizer="adam", bf16=True, step=7,
                                           gamma=0.3, seed=0), overwrite=True)
            with model.with_suffix(".log.csv").open() as fh:
                train_s = sum(float(r["seconds"]) for r in csv.DictReader(fh))
            rows.append({"variant": name, "train_s": train_s,
                         **{s: scores(run_odometry(model, p, methods=["cnn"])["methods"]["cnn"])
                            for s, p in splits.items()}})
        print(rows[-1], flush=True)
    learnt = rows[2:]
    best = min(learnt, key=lambda r: r["tune"]["drift_per_m"])
    chosen = learnt[0] if learnt[0]["tune"]["drift_per_m"] <= (1 + TIE) * best["tune"]["drift_per_m"] else best
    table = ["| variant | tuning drives: mean / max error, heading, drift | test drives: the same | chosen |",
             "|---|---|---|---|"]

    def show(r: dict) -> str:
        if r["drift_per_m"] is None:  # the control: only its mean error (the mean step)
            return f"{r['trans_err_mean_cm']:.2f} cm (the mean step)"
        return (f"{r['trans_err_mean_cm']:.2f} / {r['trans_err_max_cm']:.1f} cm, {r['heading_err_mean_deg']:.2f} deg, "
                f"{100 * r['drift_per_m']:.1f}%")

    for r in rows:
        table.append(f"| {r['variant']} | {show(r['tune'])} | {show(r['test'])} | {'yes' if r is chosen else ''} |")
    elapsed = time.time() - t0
    write("odometry_tuning", {"machine": machine(), "command": "python benchmarks/odometry_tuning.py "
                              + " ".join(sys.argv[1:]), "rows": rows, "chosen": chosen["variant"],
                              "render_s": render_s, "elapsed_s": elapsed},
          "\n".join(table) + f"\n\n10 drives of 250 sweeps at 5 Hz (16 x 360 range images), split by whole drives: "
          f"seq00-03 train, seq06-07 tune, seq04-05 test; {args.epochs} epochs, bf16 autocast, seed 0, one run per "
          f"variant. Drift: evo's RPE over 10 m, per metre; chosen: the lowest on the tuning drives (within 5% of "
          f"the default's: the default). Rendering {render_s:.0f} s; total {elapsed / 60:.1f} min.")


if __name__ == "__main__":
    main()
