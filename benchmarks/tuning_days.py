"""Defaults chosen on a tuning day, reported on the test days (issue #44: no default chosen on the numbers it
reports).

    python benchmarks/tuning_days.py --data /tmp/btune/wh

Renders the built-in warehouse (438 cells, 6 sweeps: 4 of references, 2 of held-out robot queries, and one
tuning day of robot queries apart from both, ``split=tune``; 2 drives on the test days and 2 on the tuning
day), builds the default image index of the training sweeps, and for each setting below scores every value
on the tuning day, chooses the best there (within a quarter point of the best, :data:`TIE`, is a tie, and a
tie keeps the shipped default; else the first listed of the best), and
reports every value on the test days, the chosen one marked:

- the index's yaw search (``index build``'s query rotations, :data:`placerec.inference.build.QUERY_ROTATIONS`):
  1, 2, 4 or 8 turns, by recall@1 within 1 m;
- the photometric treatment (:data:`placerec.data.photometric.DEFAULT`): ``model`` or ``standardise``, each
  its own index, by the mean of recall@1 within 1 m and the tracker's frames within 0.5 m;
- the tracker's yaw search (:data:`placerec.tracking.track.TRACK_ROTATIONS`): 4 or 8 turns, by the share of
  frames within 0.5 m of the truth (the particle filter with wheel odometry);
- the particle filter's evidence spread ``sigma`` and likelihood ``floor`` (:class:`FilterConfig`), by the
  mean over the filter with and without odometry of the frames within 0.5 m; its motion prior without
  odometry (``speed``), by the filter without odometry; in that order, each from the values chosen before it;
- the same floors with the untrained control's candidates (control rows: a weak matcher);
- the plane sequence matcher's window (:attr:`SeqConfig.length`): 10, 20, 40 or 80 frames, causal.

``--part filter`` instead scores the particle filter's other settings from the shipped defaults (written to
``tuning_days_filter.{json,md}``): the least share redrawn each frame (``reset``) by the mean of the frames
within 0.5 m with and without odometry; the odometry's distance and heading noise (``odom_noise``,
``turn_noise``) by the frames within 0.5 m with odometry; in that order, each from the values chosen before
it; and ``lost_below`` by how often the lost flag agrees with the truth (lost exactly where a frame is more than
0.5 m off), with and without odometry.

Untrained control rows (a random-weight ResNet18 index at the defaults, for the single image and the tracker)
keep the table honest. Writes benchmarks/results/tuning_days.{json,md}.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402

from placerec.core.workers import cpu_count  # noqa: E402
from placerec.data.photometric import DEFAULT as PHOTOMETRIC  # noqa: E402
from placerec.evaluation.evaluate import evaluate_index  # noqa: E402
from placerec.inference.build import QUERY_ROTATIONS, build_index  # noqa: E402
from placerec.inference.options import EmbedOptions  # noqa: E402
from placerec.inference.query import IndexLocalizer  # noqa: E402
from placerec.synth.scene import SceneConfig  # noqa: E402
from placerec.synth.warehouse import render_dataset  # noqa: E402
from placerec.tracking.filter import FilterConfig  # noqa: E402
from placerec.tracking.seqmatch import SeqConfig  # noqa: E402
from placerec.tracking.track import TRACK_ROTATIONS, evaluate_track  # noqa: E402

INDEX_ROTATIONS = (1, 2, 4, 8)
PHOTOMETRICS = ("model", "standardise")
TRACKER_ROTATIONS = (4, 8)
SIGMAS = (0.15, 0.3, 0.6)
FLOORS = (0.1, 0.3, 0.5)
SPEEDS = (0.75, 1.5, 3.0)
RESETS = (0.003, 0.01, 0.03)
ODOM_NOISES = (0.05, 0.1, 0.2)
TURN_NOISES = (1.0, 2.0, 4.0)
LOST_BELOWS = (0.2, 0.4, 0.6)
LENGTHS = (10, 20, 40, 80)
TIE = 0.0025  # a quarter point: about one query of the tuning day's 438, 1.5 frames of its 600; within it, a tie
SPLITS = {"tune": ("tune", "tune_sequences"), "test": ("test", "sequences")}  # (query split, drives folder)


def pct(x: float) -> str:
    return f"{100 * x:.1f}%"


class Study:
    """Each setting's values scored on both splits, the best on the tuning day chosen, and the table."""

    def __init__(self) -> None:
        self.settings: dict[str, Any] = {}
        self.lines = ["| setting | value | tuning day | test days | chosen on the tuning day | the default when run |",
                      "|---|---|---|---|---|---|"]

    def sweep(self, name: str, values: Sequence[Any], default: Any, score: Callable[[Any, str], dict],
              key: Callable[[dict], float], show: Callable[[dict], str]) -> Any:
        rows = {v: {s: score(v, s) for s in SPLITS} for v in values}
        top = max(key(rows[v]["tune"]) for v in values)
        tied = [v for v in values if key(rows[v]["tune"]) >= top - TIE]
        best = default if default in tied else next(v for v in values if key(rows[v]["tune"]) == top)
        self.settings[name] = {"values": {str(v): r for v, r in rows.items()}, "chosen": best, "default": default}
        for v in values:
            self.lines.append(f"| {name} | {v} | {show(rows[v]['tune'])} | {show(rows[v]['test'])} | "
                              f"{'yes' if v == best else ''} | {'yes' if v == default else ''} |")
        return best

    def control(self, name: str, value: Any, row: dict[str, dict], show: Callable[[dict], str]) -> None:
        self.settings[f"control: {name}"] = row
        self.lines.append(f"| control: {name} | {value} | {show(row['tune'])} | {show(row['test'])} | | |")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", type=Path, default=None, help="render into (or reuse) this folder")
    ap.add_argument("--rows", type=int, default=73)
    ap.add_argument("--sweeps", type=int, default=6)
    ap.add_argument("--frames", type=int, default=300, help="frames per drive")
    ap.add_argument("--part", choices=("defaults", "filter"), default="defaults",
                    help="defaults: the table of RESULTS §13; filter: the particle filter's other settings")
    args = ap.parse_args()
    t0 = time.time()
    data = args.data or Path(tempfile.mkdtemp(prefix="placerec-tuning-")) / "wh"
    t = time.time()
    render_dataset(data, SceneConfig(rows=args.rows), sweeps=args.sweeps, unlabelled=0, workers=cpu_count(),
                   sequences=2, sequence_frames=args.frames, tuning_days=1)
    render_s = time.time() - t
    man = data / "manifest.csv"
    indexes = {p: data.parent / f"index_{p}" for p in PHOTOMETRICS}
    control = data.parent / "index_control"
    builds: list[tuple[Path, dict[str, Any]]] = [(indexes[p], {"photometric": p}) for p in PHOTOMETRICS]
    if args.part == "filter":  # the default index and the control only
        indexes = {PHOTOMETRIC: indexes[PHOTOMETRIC]}
        builds = [(indexes[PHOTOMETRIC], {"photometric": PHOTOMETRIC})]
    for d, kw in [*builds, (control, {"model": "resnet18", "weights": "random"})]:
        shutil.rmtree(d, ignore_errors=True)
        build_index(man, d, split="train", overwrite=True, **kw)
    idx = indexes[PHOTOMETRIC]
    cached = EmbedOptions(workers=cpu_count(), cache_dir=data.parent / "cache")  # each image embedded once per index
    locs = {d: IndexLocalizer(d, k=10, options=cached) for d in [*indexes.values(), control]}

    def single(index: Path, split: str, rotations: int = QUERY_ROTATIONS) -> dict:
        rep = evaluate_index(index, man, split=SPLITS[split][0], rotations=rotations, latency_samples=0,
                             options=cached)
        return {"recall@1_1m": rep["recall_radius"]["1"]["1"], "accuracy": rep["accuracy"],
                "median_m": rep["error"]["median_m"], "queries": rep["queries"]}

    def tracked(index: Path, split: str, **kw: Any) -> dict:
        rep = evaluate_track(locs[index], data / SPLITS[split][1] / "manifest.csv", **{"method": "filter", **kw})
        tr = rep["tracker"]  # confident_wrong: not lost and more than 0.5 m off
        return {"within_0.5m": tr["within_fix_radius"], "accuracy": tr["accuracy"], "lost": tr["lost"],
                "confident_wrong": 1 - tr["lost"] - tr["fixed"], "frames": rep["frames"]}

    def filter_both(cfg: FilterConfig, split: str, index: Path | None = None) -> dict:
        return {"odometry": tracked(index or idx, split, filter_cfg=cfg),
                "none": tracked(index or idx, split, filter_cfg=cfg, use_odometry=False)}

    def both_mean(r: dict) -> float:
        return (r["odometry"]["within_0.5m"] + r["none"]["within_0.5m"]) / 2

    def both_show(r: dict) -> str:
        return f"{pct(r['odometry']['within_0.5m'])} / {pct(r['none']['within_0.5m'])}"

    st = Study()
    if args.part == "filter":
        filter_rest(st, tracked, filter_both, both_mean, both_show, idx, control)
        out: dict[str, Any] = {"machine": machine(), "command": "python benchmarks/tuning_days.py " + " ".join(sys.argv[1:]),
               "render_s": render_s, "settings": st.settings, "elapsed_s": time.time() - t0}
        write("tuning_days_filter", out, "\n".join(st.lines) + f"\n\n{args.rows * 6} cells; the particle filter "
              f"(k = 10, {TRACK_ROTATIONS} turns) on the default index of the {args.sweeps - 2} training sweeps; "
              f"tuning day: 2 drives of {args.frames} frames (tune_sequences/), test days: 2 drives (sequences/); "
              f"each setting from the shipped defaults and the values chosen above it. 'lost flag agrees': the "
              f"share of frames lost exactly where more than 0.5 m off. Rendering {render_s:.0f} s; total "
              f"{out['elapsed_s'] / 60:.1f} min.")
        return
    r1 = "recall@1_1m"
    st.sweep("index yaw search, recall@1 within 1 m", INDEX_ROTATIONS, QUERY_ROTATIONS,
             lambda r, s: single(idx, s, r), lambda x: x[r1], lambda x: pct(x[r1]))
    st.control("untrained ResNet18 index, recall@1 within 1 m", QUERY_ROTATIONS,
               {s: single(control, s) for s in SPLITS}, lambda x: pct(x[r1]))
    st.sweep("photometric, recall@1 within 1 m / tracker frames within 0.5 m", PHOTOMETRICS, PHOTOMETRIC,
             lambda p, s: {"single": single(indexes[p], s), "track": tracked(indexes[p], s)},
             lambda x: (x["single"][r1] + x["track"]["within_0.5m"]) / 2,
             lambda x: f"{pct(x['single'][r1])} / {pct(x['track']['within_0.5m'])}")
    w = "within_0.5m"
    st.sweep("tracker yaw search, frames within 0.5 m", TRACKER_ROTATIONS, TRACK_ROTATIONS,
             lambda r, s: tracked(idx, s, rotations=r), lambda x: x[w], lambda x: pct(x[w]))
    st.control("untrained ResNet18 index, tracker frames within 0.5 m", TRACK_ROTATIONS,
               {s: tracked(control, s) for s in SPLITS}, lambda x: pct(x[w]))
    shipped = base = FilterConfig()  # each filter setting varied from the values chosen before it
    base = replace(base, sigma=st.sweep("filter sigma (m), frames within 0.5 m with / without odometry", SIGMAS,
                                        shipped.sigma, lambda v, s: filter_both(replace(base, sigma=v), s), both_mean,
                                        both_show))
    base = replace(base, floor=st.sweep("filter floor, frames within 0.5 m with / without odometry", FLOORS,
                                        shipped.floor, lambda v, s: filter_both(replace(base, floor=v), s), both_mean,
                                        both_show))
    for v in FLOORS:  # the floor is the chance a frame's candidates are wrong: a weak matcher's say
        st.control(f"untrained ResNet18 index, filter floor {v}", v,
                   {s: filter_both(replace(base, floor=v), s, control) for s in SPLITS}, both_show)
    st.sweep("filter speed without odometry (m/s), frames within 0.5 m", SPEEDS, shipped.speed,
             lambda v, s: tracked(idx, s, filter_cfg=replace(base, speed=v), use_odometry=False),
             lambda x: x[w], lambda x: pct(x[w]))
    st.sweep("sequence matcher window (frames), frames within 0.5 m", LENGTHS, SeqConfig().length,
             lambda v, s: tracked(idx, s, method="seqslam", seq_cfg=replace(SeqConfig(), length=v)),
             lambda x: x[w], lambda x: pct(x[w]))
    res: dict = {"machine": machine(), "command": "python benchmarks/tuning_days.py " + " ".join(sys.argv[1:]),
                 "render_s": render_s, "settings": st.settings, "elapsed_s": time.time() - t0}
    n_tune = st.settings["index yaw search, recall@1 within 1 m"]["values"]["1"]["tune"]["queries"]
    n_test = st.settings["index yaw search, recall@1 within 1 m"]["values"]["1"]["test"]["queries"]
    write("tuning_days", res, "\n".join(st.lines) + f"\n\n{args.rows * 6} cells; references: the {args.sweeps - 2} "
          f"training sweeps; tuning day: {n_tune} robot queries and 2 drives of {args.frames} frames (split=tune, "
          f"tune_sequences/); test days: {n_test} robot queries and 2 drives (sequences/). Default index: "
          f"EfficientNet-Lite0 ImageNet, its default descriptor, {QUERY_ROTATIONS} yaw turns per query; tracker: "
          f"the particle filter with wheel odometry at {TRACK_ROTATIONS} turns, k = 10, unless the row says "
          f"otherwise; each setting varied alone from the shipped defaults, the filter's from those chosen above "
          f"it. Rendering {render_s:.0f} s; total "
          f"{res['elapsed_s'] / 60:.1f} min.")


def filter_rest(st: Study, tracked: Callable[..., dict], filter_both: Callable[..., dict],
                both_mean: Callable[[dict], float], both_show: Callable[[dict], str], idx: Path, control: Path) -> None:
    """``--part filter``: ``reset``, ``odom_noise``, ``turn_noise`` and ``lost_below`` (the module docstring)."""
    w = "within_0.5m"
    shipped = base = FilterConfig()

    def agree(r: dict) -> float:  # lost exactly where wrong: fixed + (lost and wrong) = 2 fixed + lost - near
        fixed = 1 - r["lost"] - r["confident_wrong"]
        return 2 * fixed + r["lost"] - r[w]

    base = replace(base, reset=st.sweep("filter reset, frames within 0.5 m with / without odometry", RESETS,
                                        shipped.reset, lambda v, s: filter_both(replace(base, reset=v), s), both_mean,
                                        both_show))
    base = replace(base, odom_noise=st.sweep(
        "filter odom_noise, frames within 0.5 m with odometry", ODOM_NOISES, shipped.odom_noise,
        lambda v, s: tracked(idx, s, filter_cfg=replace(base, odom_noise=v)), lambda x: x[w], lambda x: pct(x[w])))
    base = replace(base, turn_noise=st.sweep(
        "filter turn_noise (deg), frames within 0.5 m with odometry", TURN_NOISES, shipped.turn_noise,
        lambda v, s: tracked(idx, s, filter_cfg=replace(base, turn_noise=v)), lambda x: x[w], lambda x: pct(x[w])))
    st.sweep("filter lost_below, lost flag agrees with the truth, with / without odometry", LOST_BELOWS,
             shipped.lost_below, lambda v, s: filter_both(replace(base, lost_below=v), s),
             lambda r: (agree(r["odometry"]) + agree(r["none"])) / 2,
             lambda r: f"{pct(agree(r['odometry']))} / {pct(agree(r['none']))}")
    for v in RESETS:  # a redraw about the frame's candidates follows them when they are wrong: a weak matcher's say
        st.control(f"untrained ResNet18 index, filter reset {v}", v,
                   {s: filter_both(replace(shipped, reset=v), s, control) for s in SPLITS}, both_show)


if __name__ == "__main__":
    main()
