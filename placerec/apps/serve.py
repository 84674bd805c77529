"""Stage: a persistent query loop for robots (``placerec serve``).

Loads the index (or classify checkpoint) and its embedder once, then answers one request per
line of standard input with one JSON line on standard output, flushed at once, until end of
input. A request is an image path, or a JSON object::

    {"path": "frames/000123.jpg"}
    {"path": "...", "dx": 0.1, "dy": 0.0, "dheading": 1.5, "dt": 0.1}   # with --track: odometry
    {"reset": true}                                                      # with --track: forget

Without ``--track`` each answer is ``query --json``'s object plus ``ms`` (milliseconds from
request to answer). With ``--track`` a tracker keeps its state between requests: the answer is the
tracked fix (``placerec track``'s ``answer``) and the single image's. The tracker (``--method``):
``filter``, a :class:`~placerec.tracking.filter.ParticleFilter` moved by the request's
``dx,dy[,dheading]`` (robot frame, metres, degrees) or, without them, the speed prior over ``dt``
seconds (default ``1 / --rate``); ``seqslam``, causal sequence matching (along the references' route
where they are one, :class:`~placerec.tracking.seqmatch.RouteMatcher`, else over the places), which
needs no odometry; ``auto`` (the default), ``seqslam`` for an index of a recorded route (the requests'
odometry unused: the tracker is chosen before the first request), else ``filter`` (with the requests' odometry
where they carry it, else its speed prior), logged.
A bad request (missing or corrupt image, bad JSON, bad odometry) is answered with
``{"error": "..."}`` and the loop goes on.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from placerec.core.errors import OptionError, PlacerecError
from placerec.core.io import dumps
from placerec.data.sequences import MAX_STEP, Motion
from placerec.evaluation.viewer import Viewer, record_frame, reference_files
from placerec.inference.embed import timed_input
from placerec.inference.localizer import ImageLocalizer, Localizer, best_of_place, usable_rotations
from placerec.tracking.filter import FilterConfig, ParticleFilter
from placerec.tracking.places import Places
from placerec.tracking.seqmatch import RouteMatcher, SeqConfig, SequenceMatcher
from placerec.tracking.track import (
    METHODS,
    TRACK_ROTATIONS,
    candidate_headings,
    candidate_weights,
    compass_heading,
    frame_costs,
    image_localizer,
    rotated_candidates,
    route_of,
    sequence_matcher,
)

log = logging.getLogger(__name__)


class Server:
    """Answers requests (see the module docstring) with a loaded localizer."""

    def __init__(self, loc: Localizer, track: bool = False, rotations: int | None = None, rate: float = 10.0,
                 filter_cfg: FilterConfig = FilterConfig(), method: str = "auto",
                 seq_cfg: SeqConfig = SeqConfig(), viewer: Viewer | None = None) -> None:
        self.loc: ImageLocalizer = image_localizer(loc, "serving")
        self.viewer = viewer  # --track --rerun: every tracked frame is recorded
        self.frames, self.clock = 0, 0.0
        if rotations is not None and not track:  # single images at these turns, as query would answer them
            self.loc.rotations = usable_rotations(rotations, self.loc.geometry)
        self.rotations = rotations or (TRACK_ROTATIONS if track else self.loc.rotations)
        self.rate = rate
        self.places: Places | None = None
        self.filter: ParticleFilter | RouteMatcher | SequenceMatcher | None = None
        self.tracking = track
        if not track:
            return
        if method not in METHODS:
            raise OptionError(f"--method must be one of {', '.join(METHODS)}, got {method!r}")
        self.route = route_of(self.loc) if method != "filter" and self.loc.mode == "retrieval" else None
        self.cfgs = (filter_cfg, seq_cfg)
        self.method = method
        if method == "auto":  # as track's auto: a route is matched along, places are filtered
            self.method = "seqslam" if self.route is not None else "filter"
        self._start(self.method)

    def _start(self, method: str) -> None:
        """Make the tracker ``method`` names (logged: a robot's operator should know which runs)."""
        route = self.route if method == "seqslam" else None
        self.method = method
        self.places = Places.of(self.loc, need_xy=route is None)
        self.filter = ParticleFilter(self.places, self.cfgs[0]) if method == "filter" else \
            sequence_matcher(self.loc, self.places, route, self.cfgs[1])
        log.info("serve --track: %s", {"filter": "the particle filter (odometry from the requests' dx,dy,dheading "
                                                 "where they carry them, else its speed prior)",
                                       "seqslam": "sequence matching (no odometry used)"}[method]
                 + (" along the references' route" if route is not None else ""))

    def frame(self, path: Path, n: int | None = None) -> tuple[Any, np.ndarray, dict[str, Any]]:
        """One image's ``n`` (default k) best candidates over the rotations, their views, and its
        single-image answer."""
        geo = self.loc.input_geometry([Path(path)])
        self.rotations = usable_rotations(self.rotations, geo)  # as track: a perspective frame as it is
        x, _, _ = timed_input(path, geo, self.loc.model.config)
        cands, view = rotated_candidates(self.loc, x, n or self.loc.k, self.rotations)
        ans = self.loc.answer(cands, 0)[0]
        ans = self.loc.headed(ans, path, best_of_place(cands.ids[0, : self.loc.k], cands.labels[0, : self.loc.k],
                                                       ans.label))
        return cands, view, ans.to_dict()

    def tracked(self, path: Path, req: dict[str, Any]) -> dict[str, Any]:
        """One frame through the tracker."""
        assert self.places is not None and self.filter is not None
        motion = _motion(req, self.rate)
        if isinstance(self.filter, ParticleFilter):
            cands, view, single = self.frame(path)
            xy, w = candidate_weights(self.loc, cands, 0, self.loc.k)
            heads = candidate_headings(self.places, cands, view, self.rotations)
            fix = self.filter.step(xy, w, motion, heads[0] if heads is not None else None)
        else:  # sequence matching: the cost of every reference
            n_all = len(self.places.ref_place)
            cands, view, single = self.frame(path, n_all)
            cost = frame_costs(self.filter, self.loc, cands, 0, self.places)
            fix = compass_heading(self.loc, self.filter.step(cost, motion.dt), path, cands, 0)
        if self.viewer is not None:
            self._record(path, cands, fix, motion.dt, None if isinstance(self.filter, ParticleFilter) else cost)
        return {"query": str(path), "answer": fix.to_dict(), "single": single}

    def _record(self, path: Path, cands: Any, fix: Any, dt: float, costs: np.ndarray | None = None) -> None:
        """One tracked frame to the viewer: its image and top-k, the particles or costs, the fix."""
        v = self.viewer
        assert v is not None
        if self.frames == 0:
            v.references(self.loc.place_xy, self.loc.place_labels(self.loc.label_kind))
        self.clock += dt if self.frames else 0.0
        v.at(self.frames, self.clock)
        k = self.loc.k
        record_frame(v, path, reference_files(self.loc), cands.ids[0, :k], cands.scores[0, :k], cands.xy[0, :k])
        if isinstance(self.filter, ParticleFilter):
            v.particles(self.filter.p, self.filter.w)
        elif costs is not None:
            v.costs(costs)
        v.fix(fix.x, fix.y, fix.confidence, fix.lost, heading=fix.heading)
        self.frames += 1

    def handle(self, line: str) -> dict[str, Any] | None:
        line = line.strip()
        if not line:
            return None
        t0 = time.perf_counter()
        if len(line) > MAX_REQUEST:
            return {"error": f"bad request: {len(line)} characters (at most {MAX_REQUEST}); send an image path or "
                             "a small JSON object"}
        try:
            req = json.loads(line) if line.startswith(("{", "[", '"')) else {"path": line}
        except ValueError as e:
            return {"error": f"bad request {line[:80]!r}: not JSON ({e}); send an image path or a JSON object"}
        if isinstance(req, str):  # a path sent as a JSON string: the same request as the bare path
            req = {"path": req}
        if not isinstance(req, dict):
            return {"error": "bad request: send an image path or a JSON object"}
        if "reset" in req:
            if req["reset"] is not True or "path" in req:
                return {"error": 'bad request: a reset is {"reset": true} alone'}
            if self.filter is not None:
                self.filter.reset()
            return {"reset": True}
        if not isinstance(req.get("path"), str) or not req["path"]:
            return {"error": "bad request: 'path' must be a non-empty string (an image file)"}
        try:
            path = Path(str(req["path"]))
            if not self.tracking:
                res = self.loc.query_timed(path).to_dict()  # batch 1, no loader, the localizer's own rotations
            else:
                res = self.tracked(path, req)
        except PlacerecError as e:
            return {"error": str(e)}
        res["ms"] = round(1000 * (time.perf_counter() - t0), 3)
        return res

    def run(self, lines: Iterable[str], out: TextIO) -> int:
        """Answer every line; returns the number of requests answered (errors included)."""
        n = 0
        for line in lines:
            r = self.handle(line)
            if r is None:
                continue
            out.write(dumps(r) + "\n")
            out.flush()
            n += 1
        return n


MAX_REQUEST = 65536  # characters of one request line


def _motion(req: dict[str, Any], rate: float) -> Motion:
    def num(name: str, default: float | None = None) -> float:
        v = req.get(name, default)
        if isinstance(v, bool):
            raise PlacerecError(f"request {name}={v!r} is not a number")
        try:
            f = float(v)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            raise PlacerecError(f"request {name}={v!r} is not a number") from None
        if not math.isfinite(f):
            raise PlacerecError(f"request {name}={v!r}: odometry must be finite")
        return f

    dt = num("dt", 1.0 / rate)
    if not 0 <= dt <= 60:
        raise PlacerecError(f"request dt={dt}: seconds since the last frame, in [0, 60]")
    for name, lim in (("dx", MAX_STEP), ("dy", MAX_STEP), ("dheading", 360.0)):
        if name in req and abs(num(name)) > lim:
            unit = "metres" if lim == MAX_STEP else "degrees"
            raise PlacerecError(f"request {name}={req[name]!r}: more than {lim:g} {unit} since the last frame; send "
                                "the motion since the previous request (metres, degrees)")
    if "dx" in req or "dy" in req or "dheading" in req:  # a pure turn is a motion too
        return Motion("robot", num("dx", 0.0), num("dy", 0.0), num("dheading", 0.0), dt)
    return Motion("none", dt=dt)
