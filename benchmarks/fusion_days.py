"""A late fusion's subsets, day by day, and whether the radios should train with readings hidden (issue #44)

    python benchmarks/fusion_days.py /tmp/bsens3/camera_match_uwb_mmwave_lidar_scan_late_fusion.pt \
        /tmp/bsens3/wh/manifest.csv

For a late-fusion model file of camera, UWB, 60 GHz and LiDAR (``benchmarks/sensors.py`` writes them) and the
data set it was trained on: the radio members are trained again (20 epochs as ``sensors.py`` trains them, seeds
0, 1 and 2) with each present reading hidden at random in training with probability 0, 0.1, 0.25 or 0.5
(``placerec.models.sensors.READING_DROPOUT``: what an anchor down for a day looks like), the camera and LiDAR
members kept, and every subset of the members is weighed on the ``split=tune`` rows as ``train`` does
(:func:`placerec.sensors.training.fusion_minimising_nll`: a weight and a floor per sensor) and scored on each
tuning day and each test day (``split=test``; a day is a row's first folder). The dropout with the best mean
fusion of all four on the tuning days is chosen (within a quarter point of the library's value: a tie, the
library's kept); at it, seed 0's subsets are also weighed without floors (weights only, the fusion before them). Members' outputs are computed once per dropout (the camera's views come
from the embedding cache where ``sensors.py`` left them). Writes benchmarks/results/fusion_days.{json,md}.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402

import placerec.models.sensors as sensor_models  # noqa: E402
from placerec.core.io import save_torch  # noqa: E402
from placerec.data.manifest import place_labels  # noqa: E402
from placerec.sensors.training import (  # noqa: E402
    SensorModel,
    SensorSpec,
    combine_late,
    fuse_log_probs,
    fusion_minimising_nll,
    member_log_probs,
    read_rows,
    train_sensors,
)
from placerec.training.trainer import OptimConfig  # noqa: E402

DROPOUTS = (0.0, 0.1, 0.25, 0.5)
SEEDS = (0, 1, 2)  # the radios' training seeds: one training's noise moved all four's tuning score by a point
RADIOS = ("uwb", "mmwave")
TIE = 0.0025  # as benchmarks/tuning_days.py: within a quarter point of the library's value, a tie
DEFAULT_DROPOUT = sensor_models.READING_DROPOUT  # the library's; restored after each radio member's training


def member_outputs(model: SensorModel, man_path: Path, split: str) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
    """``[N, S, C]`` members' log-posteriors (0 where a row lacks the sensor), ``[N]`` place ids and days."""
    rows = read_rows(man_path, tuple(model.members)).split(split)
    data = model.read(rows)
    index = {c: i for i, c in enumerate(model.head["classes"])}
    y = np.array([index.get(c, -1) for c in place_labels(rows.rows, rows.columns, model.spec.label,
                                                         str(rows.source))])
    lp = member_log_probs(model, data)
    days = np.array([str(r.get("path", "")).split("/")[0] for r in rows.rows])
    keep = y >= 0
    return torch.from_numpy(lp[keep]), torch.from_numpy(y[keep]), days[keep]


def with_radios_at(model_path: Path, man: Path, p: float, epochs: int, tmp: Path, seed: int) -> SensorModel:
    """The late fusion of ``model_path``'s camera and LiDAR members with radio members trained anew (seed
    ``seed``) at reading dropout ``p``, fitted on the tuning rows as ``train`` does."""
    ck = torch.load(model_path, weights_only=False)
    parts: dict[str, Path] = {}
    for s, member in ck["members"].items():
        parts[s] = tmp / f"{s}_{p:g}_{seed}.pt"
        if s in RADIOS:
            sensor_models.READING_DROPOUT = p
            try:
                train_sensors(man, parts[s], SensorSpec(sensors=(s,)),
                              OptimConfig(epochs=epochs, lr=1e-3, batch=64, optimizer="adam", seed=seed),
                              overwrite=True)
            finally:
                sensor_models.READING_DROPOUT = DEFAULT_DROPOUT
        else:
            save_torch(parts[s], member)
    return SensorModel(combine_late(parts, tmp / f"late_{p:g}_{seed}.pt", man))


def score(names: list[str], tune: Any, test: Any, floors: bool) -> list[dict[str, Any]]:
    """Every subset weighed on ``tune`` (with floors, as ``train`` does, or weights only) and scored day by day."""
    out = []
    for n in range(1, len(names) + 1):
        for idx in itertools.combinations(range(len(names)), n):
            cols = list(idx)
            w, e = fusion_minimising_nll(tune[0][:, cols], tune[1], floors)

            def acc(part: Any, day: str | None = None) -> float:
                m = np.ones(len(part[2]), bool) if day is None else part[2] == day
                fused = fuse_log_probs(part[0][m][:, cols], w, e)
                return float((fused.argmax(1) == part[1][m]).double().mean())

            out.append({"members": "+".join(names[i] for i in idx), "floors_fitted": floors,
                        "weights": [round(float(v), 3) for v in w], "floors": [round(float(v), 3) for v in e],
                        "tune": acc(tune), "tune_days": {d: acc(tune, d) for d in sorted(set(tune[2]))},
                        "test": acc(test), "test_days": {d: acc(test, d) for d in sorted(set(test[2]))}})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model", type=Path, help="a late-fusion sensor model file (camera, uwb, mmwave, lidar)")
    ap.add_argument("manifest", type=Path, help="its data set's manifest.csv (with split=tune and split=test rows)")
    ap.add_argument("--epochs", type=int, default=20, help="epochs of the radio members (sensors.py: 20)")
    args = ap.parse_args()
    t0 = time.time()
    choice: list[dict[str, Any]] = []
    at: dict[float, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for p in DROPOUTS:
            seeds = []
            for seed in SEEDS:
                model = with_radios_at(args.model, args.manifest, p, args.epochs, Path(tmp), seed)
                names = list(model.members)
                tune, test = member_outputs(model, args.manifest, "tune"), member_outputs(model, args.manifest, "test")
                if seed == SEEDS[0]:
                    at[p] = (names, tune, test)
                rows = score(names, tune, test, floors=True)
                three = max((r for r in rows if r["members"].count("+") == 2), key=lambda r: r["test"])
                seeds.append({"seed": seed, "all_tune": rows[-1]["tune"], "all_test": rows[-1]["test"],
                              "best_three_test": three["test"], "best_three": three["members"], "rows": rows})
                print(p, seeds[-1]["seed"], seeds[-1]["all_tune"], seeds[-1]["all_test"], three["members"],
                      three["test"], flush=True)
            choice.append({"dropout": p, "seeds": seeds,
                           **{k: float(np.mean([x[k] for x in seeds])) for k in ("all_tune", "all_test",
                                                                                  "best_three_test")}})
    top = max(c["all_tune"] for c in choice)  # chosen on the tuning days alone; a tie keeps the library's value
    lib = next(c for c in choice if c["dropout"] == DEFAULT_DROPOUT)
    best = lib if lib["all_tune"] >= top - TIE else max(choice, key=lambda c: c["all_tune"])
    names, tune, test = at[best["dropout"]]
    plain = score(names, tune, test, floors=False)

    def pc(v: float) -> str:
        return f"{100 * v:.1f}%"

    def seeds_of(c: dict[str, Any], key: str) -> str:
        return f"{pc(c[key])} (" + ", ".join(pc(x[key]) for x in c["seeds"]) + ")"

    lines = ["| radios trained with readings hidden | all four, tuning days | all four, test days | "
             "best subset of three, test days |", "|---|---|---|---|"]
    for c in choice:
        mark = "**" if c is best else ""
        lines.append(f"| {mark}{c['dropout']:g}{mark} | {seeds_of(c, 'all_tune')} | {seeds_of(c, 'all_test')} | "
                     f"{seeds_of(c, 'best_three_test')} |")
    best_rows = best["seeds"][0]["rows"]
    tune_days, test_days = sorted(set(tune[2])), sorted(set(test[2]))
    lines += ["", f"Means over the radios' training seeds {', '.join(map(str, SEEDS))} (each seed's in brackets). At "
              f"reading dropout {best['dropout']:g}, seed {SEEDS[0]} (the library's training):", "",
              "| members | fusion | weights | floors | tuning days: all (" + ", ".join(tune_days) +
              ") | test days: all (" + ", ".join(test_days) + ") |", "|---|---|---|---|---|---|"]
    for with_floors, without in zip(best_rows, plain):
        for r in (without, with_floors):
            lines.append(f"| {r['members']} | {'weights and floors' if r['floors_fitted'] else 'weights only'} | "
                         + ", ".join(f"{v:g}" for v in r["weights"]) + " | "
                         + (", ".join(f"{v:g}" for v in r["floors"]) if r["floors_fitted"] else "-") + " | "
                         + f"{pc(r['tune'])} (" + ", ".join(pc(v) for v in r["tune_days"].values())
                         + f") | {pc(r['test'])} (" + ", ".join(pc(v) for v in r["test_days"].values()) + ") |")
    res: dict[str, Any] = {"machine": machine(), "command": "python benchmarks/fusion_days.py " + " ".join(sys.argv[1:]),
                           "members": names, "chosen_dropout": best["dropout"], "choice": choice,
                           "weights_only_at_chosen": plain, "tune_rows": len(tune[1]), "test_rows": len(test[1]),
                           "elapsed_s": time.time() - t0}
    write("fusion_days", res, "\n".join(lines) + f"\n\nEach subset's weights (and floors) fitted on the {len(tune[1])} "
          f"tuning rows (the fused NLL), accuracy of the held-out cell on {len(test[1])} test rows; the radio "
          f"members trained anew at each dropout ({args.epochs} epochs), camera and LiDAR members as they were. "
          f"Total {res['elapsed_s'] / 60:.1f} min.")


if __name__ == "__main__":
    main()
