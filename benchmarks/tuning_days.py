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
0.5 m off), with and without odometry; then ``radius`` (the confidence's radius, which the lost flag reads) by
the same agreement, ``heading_sigma`` and the augmented-MCL smoothing pair (``alpha_fast``, ``alpha_slow``) by
the mean of the frames within 0.5 m with and without odometry.

``--part route`` scores the route matcher's settings (:class:`placerec.tracking.seqmatch.RouteMatcher`:
``RELOCALISE``, the off-route prior ``OFF_ROUTE_Z``, and :attr:`SeqConfig.ratios`, its velocity range) on a
recorded route (written to ``tuning_days_route.{json,md}``): the index is one reference drive (1 m/s, 300
frames, rendered on one day), the tuning drives the same route driven on a day of their own and the test drives
on another (:data:`ROUTE_DRIVES`: other speeds, a speed that wanders, a kidnap), frame order the only signal;
Lite0 at 64 px (at 128 px the route case is saturated, 99-100%: benchmarks/results/sequence.md), every frame
at 8 yaw turns, by the mean of the frames fixed within 1 m, causal and offline; each setting from the shipped
defaults and the values chosen before it.

Untrained control rows (a random-weight ResNet18 index at the defaults, for the single image and the tracker)
keep the table honest. Writes benchmarks/results/tuning_days.{json,md}.
"""

from __future__ import annotations

import argparse
import contextlib
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402
from sequence import route_drive  # noqa: E402

from placerec.apps.targets import open_localizer  # noqa: E402
from placerec.core.cpus import cpu_count  # noqa: E402
from placerec.data.manifest import read_manifest  # noqa: E402
from placerec.data.photometric import DEFAULT as PHOTOMETRIC  # noqa: E402
from placerec.evaluation.evaluate import evaluate_index  # noqa: E402
from placerec.inference.build import QUERY_ROTATIONS, build_index  # noqa: E402
from placerec.inference.options import EmbedOptions  # noqa: E402
from placerec.inference.query import IndexLocalizer  # noqa: E402
from placerec.synth.scene import SceneConfig  # noqa: E402
from placerec.synth.warehouse import render_dataset  # noqa: E402
from placerec.tracking.filter import FilterConfig  # noqa: E402
from placerec.tracking.places import Places  # noqa: E402
from placerec.tracking.report import track_report  # noqa: E402
from placerec.tracking.seqmatch import RouteMatcher, SeqConfig  # noqa: E402
from placerec.tracking.track import TRACK_ROTATIONS, evaluate_track, observe, track  # noqa: E402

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
RADII = (0.25, 0.5, 1.0)
HEADING_SIGMAS = (15.0, 30.0, 60.0)
ALPHAS = ((0.05, 0.005), (0.1, 0.01), (0.2, 0.02), (0.1, 0.001))  # (fast, slow): their ratio decides the redraws
LENGTHS = (10, 20, 40, 80)
RELOCALISES = (1e-5, 1e-4, 1e-3)
OFF_ROUTE_ZS = (-1.0, -1.5, -2.0, -3.0)
RATIOS = ((0.5, 2.0), (0.3, 3.0), (0.7, 1.5), (0.0, 2.0))
# (name, split, speed m/s, frames, kidnaps, speed jitter, sweeps: the day of the drive is the first held-out
# sweep's of a rendering of that many, so 11 -> day 8 (the reference), 12 -> day 9 (test), 14 -> day 10 (tuning))
ROUTE_REFERENCE = ("reference", "", 1.0, 300, 0, 0.0, 11)
ROUTE_DRIVES = (("0.5x", "tune", 0.5, 300, 0, 0.0, 14), ("1.8x, a kidnap", "tune", 1.8, 170, 1, 0.0, 14),
                ("1x, wandering speed", "tune", 1.0, 300, 0, 0.5, 14),
                ("0.6x", "test", 0.6, 300, 0, 0.0, 12), ("1.6x", "test", 1.6, 180, 0, 0.0, 12),
                ("1.2x, wandering speed, a kidnap", "test", 1.2, 250, 1, 0.3, 12))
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
    ap.add_argument("--part", choices=("defaults", "filter", "route"), default="defaults",
                    help="defaults: the table of RESULTS §13; filter: the particle filter's other settings; "
                         "route: the route matcher's")
    args = ap.parse_args()
    t0 = time.time()
    if args.part == "route":
        route_part(args.data or Path(tempfile.mkdtemp(prefix="placerec-route-")), t0)
        return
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
    """``--part filter``: ``reset``, ``odom_noise``, ``turn_noise``, ``lost_below``, ``radius``, ``heading_sigma``
    and the ``alpha``s (the module docstring)."""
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
    def agree_mean(r: dict) -> float:
        return (agree(r["odometry"]) + agree(r["none"])) / 2

    def agree_show(r: dict) -> str:
        return f"{pct(agree(r['odometry']))} / {pct(agree(r['none']))}"

    base = replace(base, lost_below=st.sweep(
        "filter lost_below, lost flag agrees with the truth, with / without odometry", LOST_BELOWS,
        shipped.lost_below, lambda v, s: filter_both(replace(base, lost_below=v), s), agree_mean, agree_show))
    base = replace(base, radius=st.sweep(  # the confidence's radius (and the redraw's spread): the lost flag's say
        "filter radius (m), lost flag agrees with the truth, with / without odometry", RADII, shipped.radius,
        lambda v, s: filter_both(replace(base, radius=v), s), agree_mean, agree_show))
    base = replace(base, heading_sigma=st.sweep(
        "filter heading_sigma (deg), frames within 0.5 m with / without odometry", HEADING_SIGMAS,
        shipped.heading_sigma, lambda v, s: filter_both(replace(base, heading_sigma=v), s), both_mean, both_show))
    st.sweep("filter alpha_fast, alpha_slow, frames within 0.5 m with / without odometry", ALPHAS,
             (shipped.alpha_fast, shipped.alpha_slow),
             lambda v, s: filter_both(replace(base, alpha_fast=v[0], alpha_slow=v[1]), s), both_mean, both_show)
    st.control("the shipped FilterConfig: frames within 0.5 m / lost flag agrees, with / without odometry", "",
               {s: filter_both(shipped, s) for s in SPLITS},
               lambda r: f"{both_show(r)}; {agree_show(r)}")
    for v in RESETS:  # a redraw about the frame's candidates follows them when they are wrong: a weak matcher's say
        st.control(f"untrained ResNet18 index, filter reset {v}", v,
                   {s: filter_both(replace(shipped, reset=v), s, control) for s in SPLITS}, both_show)


@contextlib.contextmanager
def route_constants(**kw: float) -> Iterator[None]:
    """RouteMatcher's class constants set for a block (they are not options of SeqConfig)."""
    old = {k: getattr(RouteMatcher, k) for k in kw}
    for k, v in kw.items():
        setattr(RouteMatcher, k, v)
    try:
        yield
    finally:
        for k, v in old.items():
            setattr(RouteMatcher, k, v)


def route_part(out: Path, t0: float) -> None:
    """``--part route`` (the module docstring)."""
    out.mkdir(parents=True, exist_ok=True)
    t = time.time()
    def drive(spec: tuple) -> Path:  # sequence.py's route case: the reference route, driven again
        _, _, speed, frames, kidnaps, jitter, sweeps = spec
        return route_drive(out, speed, frames, sweeps, 128, kidnaps, jitter)

    ref = drive(ROUTE_REFERENCE)
    drives = {spec: drive(spec) for spec in ROUTE_DRIVES}
    render_s = time.time() - t
    opts = EmbedOptions(workers=cpu_count(), cache_dir=None)
    obs: dict[tuple[str, tuple], Any] = {}
    locs = {}
    for model, weights in (("efficientnet_lite0", None), ("resnet18", "random")):
        idx = out / f"route_index_{model}"
        build_index(ref, idx, model=model, weights=weights, input_size=64, options=opts, overwrite=True)
        locs[model] = loc = open_localizer(idx, k=10, options=opts)
        n = len(Places.of(loc, need_xy=False).ref_place)
        for spec, man in drives.items():
            obs[model, spec] = observe(loc, read_manifest(man).files, n, rotations=TRACK_ROTATIONS)
    embed_s = time.time() - t - render_s

    def score(split: str, model: str = "efficientnet_lite0", cfg: SeqConfig = SeqConfig(), **const: float) -> dict:
        per: dict[str, dict] = {}
        with route_constants(**const):
            for spec, man in drives.items():
                if spec[1] != split:
                    continue
                m = read_manifest(man)
                row = {}
                for mode in ("causal", "offline"):
                    res = track(locs[model], m, method="seqslam", seq_cfg=replace(cfg, offline=mode == "offline"),
                                rotations=TRACK_ROTATIONS, observed=obs[model, spec])
                    tr = track_report(res, m, "cell", 1.0)["tracker"]
                    row[mode] = {"fixed": tr["fixed"], "within_1m": tr["within_fix_radius"], "lost": tr["lost"]}
                per[spec[0]] = {**row, "frames": len(m)}
        frames = sum(r["frames"] for r in per.values())
        mean = {mode: sum(r[mode]["fixed"] * r["frames"] for r in per.values()) / frames
                for mode in ("causal", "offline")}
        return {"fixed_causal": mean["causal"], "fixed_offline": mean["offline"], "drives": per, "frames": frames}

    def key(r: dict) -> float:
        return (r["fixed_causal"] + r["fixed_offline"]) / 2

    def show(r: dict) -> str:
        return f"{pct(r['fixed_causal'])} / {pct(r['fixed_offline'])}"

    st = Study()
    st.lines[0] = st.lines[0].replace("tuning day", "tuning drives").replace("test days", "test drives")
    consts: dict[str, float] = {}
    consts["RELOCALISE"] = st.sweep("RELOCALISE, frames fixed within 1 m causal / offline", RELOCALISES,
                                    RouteMatcher.RELOCALISE, lambda v, s: score(s, RELOCALISE=v), key, show)
    consts["OFF_ROUTE_Z"] = st.sweep("OFF_ROUTE_Z (the off-route prior), frames fixed within 1 m causal / offline",
                                     OFF_ROUTE_ZS, RouteMatcher.OFF_ROUTE_Z,
                                     lambda v, s: score(s, **{**consts, "OFF_ROUTE_Z": v}), key, show)
    ratios = st.sweep("velocity range (reference frames per frame), frames fixed within 1 m causal / offline", RATIOS,
                      SeqConfig().ratios, lambda v, s: score(s, cfg=replace(SeqConfig(), ratios=v), **consts), key,
                      show)
    st.control("untrained ResNet18 index at the defaults", "", {s: score(s, "resnet18") for s in SPLITS}, show)
    chosen = {**consts, "ratios": ratios}
    res = {"machine": machine(), "command": "python benchmarks/tuning_days.py " + " ".join(sys.argv[1:]),
           "render_s": render_s, "embed_s": embed_s, "settings": st.settings, "chosen": chosen,
           "elapsed_s": time.time() - t0}
    names = {s: ", ".join(f"{d[0]} ({d[3]} frames)" for d in ROUTE_DRIVES if d[1] == s) for s in SPLITS}
    write("tuning_days_route", res, "\n".join(st.lines) + f"\n\nThe index: one reference drive of the built-in "
          f"warehouse (1 m/s, 300 frames at 10 Hz, 128 px images, on the first held-out day of an 11-sweep "
          f"rendering), Lite0 off the shelf at 64 px (its default descriptor); the route matcher over every "
          f"reference, every frame at {TRACK_ROTATIONS} yaw turns; frame order the only signal (no odometry "
          f"columns). Tuning drives (a day of their own): {names['tune']}. Test drives (another day): "
          f"{names['test']}. 'Fixed': within 1 m and not lost, over every frame of the split's drives. Each "
          f"setting varied from the shipped defaults and the values chosen above it. Rendering {render_s:.0f} s, "
          f"embedding {embed_s:.0f} s; total {res['elapsed_s'] / 60:.1f} min.")


if __name__ == "__main__":
    main()
