"""Stage: localise a robot over a sequence of frames (``placerec track``, ``evaluate --track``).

A moving robot asks "where am I?" many times a second, and consecutive answers must agree with
how it moved. Single-image retrieval confuses look-alike stretches of an aisle far apart; the
motion between frames rules them out. Two trackers, both fed by any
:class:`~placerec.inference.localizer.Localizer` (an index or a classify checkpoint):

- :class:`ParticleFilter` (``--method filter``): Monte Carlo localisation over x, y, heading.
  Motion model: wheel odometry from the manifest (``dx,dy,dheading`` in the robot frame, or the
  odometry pose ``x_odom,y_odom[,heading_odom]`` of each frame), else a speed prior (a random walk
  of ``speed * dt``). Observation likelihood: the ranked candidates of the frame (their positions,
  weighted as the vote weights them), a Gaussian of ``sigma`` metres about each, over a floor
  that keeps a wrong frame from killing the right hypothesis. A share ``reset`` of the
  particles is redrawn about the current candidates every frame (sensor resetting
  localisation, Lenser and Veloso 2000), which gives the first fix and recovers from a kidnap.
- :class:`SequenceMatcher` (``--method seqslam``): no odometry. SeqSLAM-style matching of the
  last ``L`` frames: per frame a contrast-normalised cost of every place, summed along straight
  constant-velocity paths in the plane ending at each place; the cheapest path's end wins.
  (SeqSLAM matches against one reference route; paths in the plane let it match a grid of
  references as well as a route.)

Per frame both give a :class:`Fix`: place label, x, y, confidence (the posterior's mass near the
estimate, or the sequence score's margin) and ``lost`` (confidence below ``lost_below``).

Heading convention (as the synthetic warehouse and ``heading`` columns): degrees
counter-clockwise, 0 = +y, so forward is ``(-sin h, cos h)`` and left is ``(-cos h, -sin h)``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from placerec.core.errors import OptionError, PlacerecError
from placerec.data.manifest import Manifest, sample_folders
from placerec.data.sequences import Motion, motions, odometry_source, row_times, sequences_of
from placerec.evaluation.viewer import Viewer, ViewerTarget, open_viewer
from placerec.inference.localizer import (
    Candidates,
    ImageLocalizer,
    Localizer,
    best_of_place,
    merge_candidates,
    usable_rotations,
)
from placerec.inference.vote import vote_weights
from placerec.tracking.filter import FilterConfig, ParticleFilter
from placerec.tracking.places import Fix, FrameResult, Places
from placerec.tracking.report import claim_tum, track_report, write_track_report, write_tum
from placerec.tracking.seqmatch import RouteMatcher, SeqConfig, SequenceMatcher
from placerec.tracking.viewing import record_track

log = logging.getLogger(__name__)

METHODS = ("auto", "filter", "seqslam")
# yaw rotations each frame is matched at: 8 (45 degree steps) keep the candidates useful while the
# robot turns; 4 let a turn at an aisle's end lock the filter onto a look-alike place for a dozen
# frames in one of two demo runs (p95 error 4.8 m against 0.22 m with 8; docs/RESULTS.md §4)
TRACK_ROTATIONS = 8
# frames whose yaw views are held at once: 8 views of a 2,736-d descriptor are 88 kB a frame, so a whole
# 10,000-frame drive at once would hold 0.9 GB where the per-batch path before it held candidates only
VIEW_CHUNK = 1024


# --------------------------------------------------------------------------- driving a tracker over frames


def candidate_weights(loc: ImageLocalizer, cands: Candidates, i: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The first ``k`` candidates' positions and vote weights (summing to 1) of query ``i``."""
    xy = cands.xy[i, :k]
    if loc.mode == "retrieval":
        w = vote_weights(cands.scores[i, :k], getattr(loc, "weighting", "inverse"))
    else:
        w = np.asarray(cands.scores[i, :k], dtype=np.float64)
    w = np.where((cands.ids[i, :k] >= 0) & np.isfinite(w), w, 0.0) if loc.mode != "regress" else np.ones(len(xy))
    s = w.sum()
    return xy, (w / s if s > 0 else w)


def candidate_headings(places: Places, cands: Candidates, view: np.ndarray, rotations: int) -> np.ndarray | None:
    """``[Q, n]`` robot heading each candidate implies: its reference's heading minus the
    rotation the frame matched it at (turning the robot by +a turns its picture so that it
    matches after a rotation of -a); None where the references have no headings."""
    if places.ref_heading is None:
        return None
    ok = (cands.ids >= 0) & (view >= 0)
    h = places.ref_heading[np.maximum(cands.ids, 0)] - 360.0 * np.maximum(view, 0) / rotations
    return np.where(ok, h % 360, np.nan)


def place_costs(loc: ImageLocalizer, cands: Candidates, i: int, places: Places) -> np.ndarray:
    """Cost of every place for query ``i`` from candidates covering all places: the smallest L2
    distance among its references (index), or -log probability (classifier)."""
    cost = np.full(len(places.labels), np.inf)
    ids = cands.ids[i]
    ok = ids >= 0
    if loc.mode == "retrieval":
        vals = np.sqrt(np.maximum(cands.scores[i][ok], 0))
    else:
        vals = -np.log(np.maximum(cands.scores[i][ok], 1e-12))
    np.minimum.at(cost, places.ref_place[ids[ok]], vals)
    return cost


def rotated_candidates(loc: ImageLocalizer, batch: Any, n: int, rotations: int) -> tuple[Candidates, np.ndarray]:
    """The ``n`` best candidates of each image of a preprocessed batch over ``rotations`` yaw
    rotations of it, and ``[B, n]`` the view each came from: the views go through the network as
    :func:`~placerec.inference.views.embed_views` sends them (one pass for a single frame), then one search."""
    from placerec.inference.views import embed_views

    if rotations == 1:
        c = loc.search(loc.outputs(batch), n)
        return c, np.where(c.ids >= 0, 0, -1)
    b = len(batch)
    with loc.single_view():  # these views are the yaw search; which one matched gives the heading
        side = embed_views(loc.outputs, batch, rotations, loc.geometry, loc.options.batch_size)  # [b, R * D]
    out = side.reshape(b, rotations, -1).transpose(1, 0, 2).reshape(rotations * b, -1)  # view-major: r * b + i
    return search_views(loc, out, b, n, rotations)


def search_views(loc: ImageLocalizer, out: np.ndarray, b: int, n: int, rotations: int
                 ) -> tuple[Candidates, np.ndarray]:
    """The ``n`` best candidates of ``b`` images from the outputs of their views, view-major (row ``r * b + i``),
    each matched as it is, and ``[b, n]`` the view each came from."""
    with loc.single_view():
        c = loc.search(out, n)
    per_view = [Candidates(c.ids[r * b:(r + 1) * b], c.scores[r * b:(r + 1) * b], c.labels[r * b:(r + 1) * b],
                           c.xy[r * b:(r + 1) * b]) for r in range(rotations)]
    return merge_candidates(per_view, n, loc.mode == "retrieval")


def observe(loc: ImageLocalizer, files: list[Path], n: int, rotations: int = 1, use_cache: bool = False,
            skip_bad: bool = False) -> tuple[Candidates, np.ndarray, float]:
    """The ``n`` best candidates of every frame, over ``rotations`` yaw rotations of it (a robot
    drives both ways along an aisle whose references all face one way), and the milliseconds of
    embedding per frame; and ``[Q, n]`` the rotation (index into ``range(rotations)``) each
    candidate matched best at. Frames are decoded in the localizer's worker processes; with ``use_cache``
    an index's embeddings (of every view) come from and go to the embedding cache."""
    t0 = time.perf_counter()
    if rotations < 1:
        raise OptionError(f"--rotations must be >= 1, got {rotations}")
    rotations = usable_rotations(rotations, loc.geometry)
    if rotations == 1:
        with loc.single_view():  # as it is: the tracker takes the match's heading from the reference's
            out, ok = loc.outputs_for_files(files, desc="embedding frames", skip_bad=skip_bad, use_cache=use_cache)
            cands = loc.search(out, n)
        view = np.where(cands.ids >= 0, 0, -1)
    else:  # each frame's views side by side, decoded in workers (an index's also cached), searched per chunk
        parts = []
        for s in range(0, len(files), VIEW_CHUNK):
            chunk = files[s:s + VIEW_CHUNK]
            desc = "embedding frames" + (f" {s + 1}-{s + len(chunk)} of {len(files)}" if len(files) > VIEW_CHUNK
                                         else "")
            out, _ok = loc.view_outputs_for_files(chunk, rotations, desc, skip_bad, use_cache)
            b = len(chunk)
            per_view = out.reshape(b, rotations, -1).transpose(1, 0, 2).reshape(rotations * b, -1)
            parts.append(search_views(loc, np.ascontiguousarray(per_view), b, n, rotations))
        cands = Candidates(*(np.concatenate([getattr(c, f) for c, _ in parts])
                             for f in ("ids", "scores", "labels", "xy")))
        view = np.concatenate([v for _, v in parts])
    return cands, view, 1000 * (time.perf_counter() - t0) / max(1, len(files))


def route_of(loc: ImageLocalizer) -> tuple[np.ndarray, np.ndarray] | None:
    """Reference ids in route order and the recorded sequence of each, where an index's references were
    recorded as a route (a ``sequence``, ``timestamp`` or ``frame`` column: in each sequence, in file
    order, as :func:`~placerec.data.sequences.sequences_of` reads a drive); None for a grid of places."""
    index = getattr(loc, "index", None)
    if index is None or not {"sequence", "timestamp", "frame"} & set(index.columns):
        return None
    names = index.column("sequence") if "sequence" in index.columns else np.full(len(index.references), "")
    groups = list(dict.fromkeys(names.tolist()))
    order = np.concatenate([np.flatnonzero(names == g) for g in groups])
    return order, names[order].astype(str)


def choose_method(method: str, manifest: Manifest, use_odometry: bool, route: bool = False) -> str:
    """``auto``: the particle filter where the frames carry odometry (and it is used); without odometry,
    sequence matching along the references where they are a recorded ``route`` (the route case: 100% of frames
    within 1 m against 51-57% for the filter's speed prior, docs/RESULTS.md §8), else the filter with its speed
    prior (over a grid of places: 99.3% of a tuning day's frames within 0.5 m against 91.0% for the plane
    sequence matcher, docs/RESULTS.md §13)."""
    if method not in METHODS:
        raise OptionError(f"--method must be one of {', '.join(METHODS)}, got {method!r}")
    if method != "auto":
        return method
    odo = use_odometry and odometry_source(manifest.columns) != "none"
    none = "the frames have no odometry" + ("" if use_odometry else " in use")
    chosen = "filter" if odo or not route else "seqslam"
    log.info("tracking with %s", "the particle filter (the frames have odometry)" if odo else
             f"sequence matching (seqslam) along the references' route: {none}" if route else
             f"the particle filter and its speed prior: {none}, and the references are places, not a route")
    return chosen


def compass_heading(loc: ImageLocalizer, fix: Fix, frame: Path, cands: Candidates, i: int) -> Fix:
    """``fix`` with the heading of ``frame`` against the reference it names (a route match's own, else
    the best-ranked candidate of its place), measured by the compass (:mod:`placerec.inference.heading`)."""
    from dataclasses import replace

    ref = fix.ref if fix.ref is not None else best_of_place(cands.ids[i], cands.labels[i], fix.label)
    h = loc.measure_heading(frame, ref) if ref is not None else None
    return fix if h is None else replace(fix, heading=h.heading, heading_confidence=h.confidence)


def sequence_matcher(loc: ImageLocalizer, places: Places, route: tuple[np.ndarray, np.ndarray] | None,
                     cfg: SeqConfig) -> RouteMatcher | SequenceMatcher:
    """The sequence matcher of ``loc``'s references: along their recorded route where ``route``
    (:func:`route_of`), else over ``places``."""
    if route is not None:
        return RouteMatcher(route[0], route[1], places.labels[places.ref_place], loc.place_xy, cfg)
    return SequenceMatcher(places, cfg)


def frame_costs(matcher: RouteMatcher | SequenceMatcher, loc: ImageLocalizer, cands: Candidates, i: int,
                places: Places) -> np.ndarray:
    """What ``matcher`` takes of query ``i``: every reference's cost (a route) or every place's."""
    if isinstance(matcher, RouteMatcher):
        return ref_costs(loc, cands, i, len(places.ref_place))
    return place_costs(loc, cands, i, places)


def ref_costs(loc: ImageLocalizer, cands: Candidates, i: int, n: int) -> np.ndarray:
    """``[n]`` cost of every reference id for query ``i`` (L2 distance; inf where not a candidate)."""
    cost = np.full(n, np.inf)
    ids = cands.ids[i]
    ok = ids >= 0
    cost[ids[ok]] = np.sqrt(np.maximum(cands.scores[i][ok], 0))
    return cost


def track(loc: Localizer, manifest: Manifest, method: str = "auto", filter_cfg: FilterConfig = FilterConfig(),
          seq_cfg: SeqConfig = SeqConfig(), rate: float = 10.0, use_odometry: bool = True,
          rotations: int = TRACK_ROTATIONS, use_cache: bool = False,
          observed: tuple[Candidates, np.ndarray, float] | None = None,
          viewer: Viewer | None = None) -> list[FrameResult]:
    """Track every sequence of ``manifest`` with ``loc``'s candidates; one result per row, in the
    manifest's order of sequences and time (:func:`row_order`). ``single`` is the one-image
    answer of the same (rotation-merged) candidates. ``method``: ``filter``, ``seqslam`` (a
    :class:`RouteMatcher` where the index's references are a recorded route, else a
    :class:`SequenceMatcher` over places) or ``auto`` (:func:`choose_method`). ``observed``:
    :func:`observe`'s result for these frames, to compare trackers without embedding again (it needs
    enough candidates: every reference for ``seqslam``). ``viewer``: record the run for Rerun
    (:func:`placerec.tracking.viewing.record_track`)."""
    loc = image_localizer(loc)
    if loc.mode == "regress":
        raise OptionError("tracking needs ranked places: pass an index or a classify checkpoint, not a regressor")
    recorded = route_of(loc) if loc.mode == "retrieval" else None
    method = choose_method(method, manifest, use_odometry, recorded is not None)
    route = recorded if method == "seqslam" else None
    places = Places.of(loc, need_xy=route is None)
    n_all = len(places.ref_place)
    cands, view, embed_ms = observed or observe(loc, manifest.files, n_all if method == "seqslam" else loc.k,
                                                rotations, use_cache)
    singles = [loc.answer(cands, i)[0].to_dict() for i in range(len(manifest))]
    heads = candidate_headings(places, cands, view, rotations) if method == "filter" else None
    results: list[FrameResult] = []
    names = manifest.column("sequence") if "sequence" in manifest.columns else None
    times = row_times(manifest, rate)
    for g in sequences_of(manifest):
        mos = motions(manifest.subset(g), rate)
        live = None if viewer is None else (viewer, len(results), times)
        fixes, ms = _track_one(loc, places, route, method, cands, heads, g, mos if use_odometry else
                               [Motion("none", dt=m.dt) for m in mos], filter_cfg, seq_cfg, live)
        if method == "seqslam":  # the matched reference's heading, turned by the compass
            fixes = [compass_heading(loc, f, manifest.files[i], cands, int(i)) for f, i in zip(fixes, g)]
        for i, fix, t in zip(g, fixes, ms):
            results.append(FrameResult(str(manifest.rows[i].get("path", manifest.files[i])),
                                       str(names[i]) if names is not None else "", fix, singles[i], t, embed_ms,
                                       int(i)))
    if viewer is not None:
        record_track(viewer, loc, manifest, results, cands, times)
    return results


def _track_one(loc: ImageLocalizer, places: Places, route: tuple[np.ndarray, np.ndarray] | None, method: str,
               cands: Candidates, heads: np.ndarray | None, g: np.ndarray, mos: list[Motion],
               filter_cfg: FilterConfig, seq_cfg: SeqConfig, live: tuple[Viewer, int, np.ndarray] | None = None
               ) -> tuple[list[Fix], list[float]]:
    """One sequence's fixes (rows ``g``) and the milliseconds each took (offline: the mean); ``live``
    (viewer, the first frame's position in the run, every row's seconds) records the particles or
    the sequence-match costs of each frame."""
    if method == "filter":
        pf = ParticleFilter(places, filter_cfg)
        fixes, ms = [], []
        for j, i in enumerate(g):
            ts = time.perf_counter()
            xy, w = candidate_weights(loc, cands, int(i), loc.k)
            fixes.append(pf.step(xy, w, mos[j], heads[i, : loc.k] if heads is not None else None))
            ms.append(1000 * (time.perf_counter() - ts))
            if live is not None:
                live[0].at(live[1] + j, live[2][i])
                live[0].particles(pf.p, pf.w)
        return fixes, ms
    matcher = sequence_matcher(loc, places, route, seq_cfg)
    costs = [frame_costs(matcher, loc, cands, int(i), places) for i in g]
    if live is not None:
        for j, (i, c) in enumerate(zip(g, costs)):
            live[0].at(live[1] + j, live[2][i])
            live[0].costs(c)
    if seq_cfg.offline:
        ts = time.perf_counter()
        fixes = matcher.smooth(costs, np.cumsum([0.0] + [m.dt for m in mos[1:]]))
        return fixes, [1000 * (time.perf_counter() - ts) / max(1, len(g))] * len(g)
    fixes, ms = [], []
    for j, c in enumerate(costs):
        ts = time.perf_counter()
        fixes.append(matcher.step(c, mos[j].dt))
        ms.append(1000 * (time.perf_counter() - ts))
    return fixes, ms


def track_frames(loc: Localizer, frames: str | Path, method: str = "auto", geometry_given: bool = False,
                 skip_bad: bool = False, tum: str | Path | None = None, rerun: ViewerTarget | None = None,
                 overwrite: bool = False, foxglove: Any = None, title: str | None = None, **kw: Any
                 ) -> tuple[list[FrameResult], list[Path]]:
    """``placerec track`` (and the API's ``track``): open ``frames`` (:func:`open_frames`), check the
    ``tum`` files and the ``rerun`` and ``foxglove`` recordings under the write rule before anything is
    tracked, track (:func:`track`, ``kw`` its options), write them; returns the results and the files written.
    ``title``: the recordings' name (default ``placerec track FRAMES``)."""
    loc = image_localizer(loc)
    manifest = open_frames(loc, frames, geometry_given, skip_bad)
    inputs = [frames, loc.source]
    files = claim_tum(tum, manifest, inputs, overwrite) if tum is not None else {}
    for view in (rerun, foxglove):
        if view is not None:
            view.claim([*inputs, *manifest.files], overwrite)
    with open_viewer(rerun, title or f"placerec track {frames}", foxglove) as viewer:
        results = track(loc, manifest, method, viewer=viewer, **kw)
    written = write_tum(files, results, manifest, kw.get("rate", 10.0)) if files else []
    return results, [*written, *[v.file for v in (rerun, foxglove) if v is not None and v.file is not None]]


# --------------------------------------------------------------------------- evaluation of sequences


def open_frames(loc: Localizer, frames: str | Path, geometry_given: bool, skip_bad: bool = False) -> Manifest:
    """The frames' manifest (a CSV, or an image folder in name order); the frames' own
    ``camera.json`` replaces the localizer's geometry unless ``--geometry`` was given."""
    from placerec.data.camera import camera_json, resolve_geometry
    from placerec.data.manifest import read_image_folder, read_manifest

    loc = image_localizer(loc)
    p = Path(frames)
    if not p.exists():
        raise PlacerecError(f"{p}: no such manifest or image folder; pass the frames to track")
    if p.is_dir() and (p / "manifest.csv").is_file():  # a drive's folder with its manifest: its order and odometry
        log.info("%s: tracking the frames of its manifest.csv", p)
        p = p / "manifest.csv"
    manifest = read_image_folder(p) if p.is_dir() else read_manifest(p, skip_bad=skip_bad)
    if not len(manifest):
        raise PlacerecError(f"{p}: no frames to track")
    from placerec.data.omni import ModelOnly

    if (not geometry_given and camera_json(manifest).is_file()) or isinstance(loc.geometry, ModelOnly):
        loc.geometry = resolve_geometry(manifest, loc.geometry if geometry_given else None)
    if skip_bad:  # drop unreadable frames now (with a warning each), so the tracker sees only good ones
        from placerec.inference.embed import scan_images

        manifest = scan_images(manifest, loc.geometry, loc.model.config.input_size, workers=0, skip_bad=True)
    return manifest


def image_localizer(loc: Localizer, what: str = "tracking") -> ImageLocalizer:
    """``loc``, which must see images: ``what`` (tracking, serving) takes camera frames (a sensor model
    answers rows of readings with placerec query or evaluate)."""
    if not isinstance(loc, ImageLocalizer):
        raise PlacerecError(f"{loc.source}: a model or index of sensor readings, not of images: {what} takes "
                            "camera frames; pass an image index or checkpoint (a sensor model answers rows of "
                            "readings with placerec query or evaluate)")
    return loc


def evaluate_track(loc: Localizer, frames: str | Path, method: str = "auto", out_dir: str | Path | None = None,
                   geometry_given: bool = False, fix_radius: float = 0.5, overwrite: bool = False,
                   rerun: ViewerTarget | None = None, **kw: Any) -> dict[str, Any]:
    """Track the labelled sequences of ``frames`` and score them (:func:`track_report`); with
    ``out_dir`` write ``report.json``, ``frames.csv`` and ``trajectory.png`` there (a new folder, or
    an earlier report with ``overwrite``); with ``rerun`` record the run for the Rerun viewer."""
    from placerec.evaluation.report import claim_report

    loc = image_localizer(loc)
    claim_report(out_dir, [frames, loc.source, *sample_folders(frames)], overwrite)
    manifest = open_frames(loc, frames, geometry_given, loc.options.skip_bad)
    if not manifest.has_xy and loc.label_kind not in manifest.columns:
        raise PlacerecError(f"{manifest.source}: evaluating a track needs the truth: x,y columns or a "
                            f"{loc.label_kind!r} column")
    if rerun is not None:
        rerun.claim([frames, loc.source, out_dir, *manifest.files], overwrite)
    method = choose_method(method, manifest, kw.get("use_odometry", True),
                           loc.mode == "retrieval" and route_of(loc) is not None)
    with open_viewer(rerun, f"placerec evaluate --track {frames}") as viewer:
        results = track(loc, manifest, method, use_cache=True, viewer=viewer, **kw)
    used = odometry_source(manifest.columns) if kw.get("use_odometry", True) else "none"
    config = {"frames": str(Path(frames).resolve()), "method": method, "k": loc.k,
              "rotations": kw.get("rotations", TRACK_ROTATIONS),
              "odometry": {"robot": "robot frame", "world": "world frame (no heading)", "none": "none"}[used]
              if method == "filter" else "not used",
              "filter": asdict(kw.get("filter_cfg", FilterConfig())),
              "seqslam": {**asdict(kw.get("seq_cfg", SeqConfig())),
                          "along": "the references' route" if route_of(loc) is not None else "the places (x,y)"}}
    report = track_report(results, manifest, loc.label_kind, fix_radius, config, kw.get("rate", 10.0))
    if out_dir is not None:
        write_track_report(out_dir, report, results, manifest, [frames, loc.source], overwrite)
    else:
        report.pop("_arrays")
    return report
