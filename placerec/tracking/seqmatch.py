"""Sequence matching without odometry (``--method seqslam``), SeqSLAM's idea (Milford and Wyeth,
ICRA 2012): the frames of a short window, each poorly matched alone, agree only along the path the
robot really drove. Two matchers, with one :class:`SeqConfig`:

- :class:`RouteMatcher`, where the references are a recorded route (frames in order: a
  ``timestamp`` or ``frame`` column, in each ``sequence``): sums the contrast-normalised costs of
  the window's frames along straight lines through the reference frames, over a range of
  velocities (``ratios``: reference frames per query frame, e.g. 0.5-2x, so a query driven at
  another speed or frame rate still matches). Positions are not needed: the answer is a reference
  frame (with its x,y where it has them).
- :class:`SequenceMatcher`, where the references are a grid of places with x,y: the same sums along
  straight constant-velocity paths in the plane (``speeds`` in m/s, 8 directions each).

Each runs causal (``step``: the window ends at the current frame; ``track``, ``serve --track``) or
offline (``smooth``: the window is centred on the frame, so later frames help; ``evaluate --track``).
A frame whose best score does not beat the best elsewhere by ``lost_below`` is lost, and a frame
before the window holds two frames is lost with confidence 0: no matcher claims a fix it does not
hold."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from placerec.core.errors import OptionError
from placerec.tracking.places import Fix, Places


@dataclass(frozen=True)
class SeqConfig:
    """Parameters of :class:`RouteMatcher` and :class:`SequenceMatcher`.

    Attributes:
        length: plane matcher: frames in its window (L). The route matcher keeps no window: its belief
            carries everything before (causal) or everything (offline).
        speeds: plane matcher: m/s of the straight paths tried (0 = standing still), in 8 directions each.
        ratios: route matcher: the slowest and fastest velocity, in reference frames per query frame
            (in steps of 0.1; 0 = standing still; a query driven at half the references' speed is 0.5).
        rate: frames per second where the manifest has no timestamps.
        lost_below: plane matcher: confidence (the margin of the best score over the best elsewhere,
            relative to it) under which the fix is lost (the route matcher's is its posterior mass:
            :attr:`RouteMatcher.LOST_BELOW`).
        radius: plane matcher: metres; the best elsewhere ends at least this far away.
        offline: use the frames after each frame too (the plane matcher's window centred on it, the route
            matcher's backward pass) instead of only those before it (causal).
    """

    # chosen on a tuning day's drives (benchmarks/tuning_days.py, docs/RESULTS.md §13): frames within 0.5 m
    # 89.2 / 91.0 / 86.8 / 76.5% at 10 / 20 / 40 / 80 there (the test days: 89.0 / 88.7 / 84.5 / 77.5%)
    length: int = 20
    speeds: tuple[float, ...] = (0.0, 0.5, 1.0, 1.5)
    # tuning drives of the route case (0.5x, 1.8x, a wandering speed): 0.5-2 ties 0.3-3 and 0-2, 0.7-1.5 loses 1.2
    # points (benchmarks/tuning_days.py --part route, docs/RESULTS.md §13)
    ratios: tuple[float, float] = (0.5, 2.0)
    rate: float = 10.0
    lost_below: float = 0.1
    radius: float = 1.0
    offline: bool = False

    def check(self) -> None:
        if self.length < 1:
            raise OptionError(f"--length must be >= 1, got {self.length}")
        if not self.speeds or min(self.speeds) < 0:
            raise OptionError("--speeds must be non-negative m/s")
        lo, hi = self.ratios
        if not 0 <= lo <= hi or hi > 100:
            raise OptionError(f"--velocity must be MIN:MAX reference frames per query frame with 0 <= MIN <= MAX "
                              f"<= 100, got {lo:g}:{hi:g}")

    def route_velocities(self) -> np.ndarray:
        """The velocities tried: steps of 0.1 up to 16 of them (the default 0.5:2 is those 16), wider steps for
        a wider range (thinned frames: 4:16 in steps of 0.8), so the search costs the same."""
        lo, hi = self.ratios
        step = max(0.1, (hi - lo) / 15)
        return np.linspace(lo, hi, max(1, int(round((hi - lo) / step)) + 1))


def contrast_normalise(cost: np.ndarray) -> np.ndarray:
    """One frame's costs as z-scores over the places it was compared with (SeqSLAM's local contrast
    enhancement, over the whole map); places it could not be compared with get the worst score."""
    c = np.asarray(cost, dtype=np.float64)
    ok = np.isfinite(c)
    z = np.zeros_like(c)
    if ok.sum() > 1:
        sd = c[ok].std()
        z[ok] = (c[ok] - c[ok].mean()) / (sd if sd > 0 else 1.0)
    z[~ok] = z[ok].max() if ok.any() else 0.0
    return z


def margin(score: np.ndarray, b: int, far: np.ndarray) -> float:
    """Confidence of the best end ``b``: how far its score (z-scores: negative = better than average) lies
    below the best end ``far`` from it, relative to that score; 0 where there is no other."""
    if not far.any():
        return 0.0
    second = float(score[far].min())
    return float(np.clip((second - score[b]) / (abs(second) + 1e-9), 0, 1))


class ColumnNormaliser:
    """Each reference's costs standardised over the frames seen so far, after each frame's own
    normalisation (:func:`contrast_normalise`): a stretch of the route that looks unlike every query
    (recorded in the dark, its boxes moved) no longer loses to look-alike places elsewhere, and a
    reference that looks like every query (a hub) no longer wins. Causal: a frame's column statistics
    are of the frames up to it (the first ``warm`` frames are left as they are)."""

    def __init__(self, n: int, warm: int = 5) -> None:
        self.s, self.s2, self.n, self.warm = np.zeros(n), np.zeros(n), 0, warm

    def __call__(self, z: np.ndarray) -> np.ndarray:
        self.s += z
        self.s2 += z * z
        self.n += 1
        if self.n <= self.warm:
            return z
        mu = self.s / self.n
        sd = np.sqrt(np.maximum(self.s2 / self.n - mu * mu, 0.0))
        return (z - mu) / (sd + 1e-3)


class RouteMatcher:
    """Sequence matching along a recorded route, as a hidden Markov model over (reference frame,
    velocity) (Hansen and Browning, "Visual place recognition using HMM sequence matching", IROS 2014,
    with SeqSLAM's velocities as states): each frame the belief moves along the route at each velocity of
    :meth:`SeqConfig.route_velocities` (reference frames per query frame), leaks a share ``VELOCITY_MIX``
    to the neighbouring velocities (the robot speeds up and slows down) and ``RELOCALISE`` to every state
    (it may have been carried elsewhere), and is weighted by ``exp(-BETA * z)`` of the frame's normalised
    costs (:func:`contrast_normalise` per frame, then :class:`ColumnNormaliser` per reference). One more
    state is *off the route* (``LEAVE``, ``RETURN``, ``OFF_ROUTE_Z``): frames that match no stretch of the
    route move the belief there instead of onto a look-alike.

    ``step`` is the forward filter (causal); ``smooth`` adds the backward pass (offline). The answer is the
    reference frame of most mass; its confidence the mass within ``SPREAD`` frames of it (the mass off the
    route counts against it); below ``LOST_BELOW`` it is lost.
    """

    BETA = 0.5  # likelihood sharpness, per z-score unit (0.5 and 1 measured alike on the route case; 2 worse)
    VELOCITY_MIX = 0.2
    # RELOCALISE, OFF_ROUTE_Z and SeqConfig.ratios chosen on tuning drives of the route case, apart from the
    # drives they are reported on (benchmarks/tuning_days.py --part route, docs/RESULTS.md §13): each a tie
    # of the shipped value (1e-5..1e-3 within 0.2 points; OFF_ROUTE_Z -1 ties, -2 loses 1, -3 loses 19)
    RELOCALISE = 1e-4
    SPREAD = 3  # reference frames either side counted into the confidence
    LOST_BELOW = 0.3
    # off the route: a frame is left for it with LEAVE, it is left for anywhere on the route with RETURN, and a
    # frame is as likely off the route as at a reference OFF_ROUTE_Z standard deviations better than average
    LEAVE = 0.01
    RETURN = 0.1
    OFF_ROUTE_Z = -1.5

    def __init__(self, order: np.ndarray, segment: np.ndarray, labels: np.ndarray, xy: np.ndarray,
                 cfg: SeqConfig = SeqConfig()) -> None:
        """``order``: reference ids in route order; ``segment``: the recorded sequence of each route
        position (belief never moves from one to the next); ``labels``, ``xy``: per reference id."""
        cfg.check()
        self.order = np.asarray(order, dtype=np.int64)
        seg = np.asarray(segment)
        self.last = np.r_[seg[1:] != seg[:-1], True]  # last position of its segment
        self.segment = seg
        self.labels, self.xy = np.asarray(labels).astype(str), np.asarray(xy, dtype=np.float64)
        self.cfg = cfg
        self.vel = cfg.route_velocities()
        self.reset()

    def reset(self) -> None:
        n, v = len(self.order), len(self.vel)
        self.belief = np.full((v, n), 1.0 / (v * n + 1))
        self.null = 1.0 / (v * n + 1)  # off the route
        self.norm = ColumnNormaliser(n)
        self.frames = 0

    def _targets(self) -> list[tuple[int, np.ndarray, float]]:
        """Per velocity and for its two nearest whole steps: (velocity row, destination of every route
        position, weight); a destination never passes its segment's end."""
        if not hasattr(self, "_dest"):
            n = len(self.order)
            ends = np.flatnonzero(self.last)
            seg_end = ends[np.searchsorted(ends, np.arange(n))]
            self._dest = []
            for k, v in enumerate(self.vel):
                lo = int(np.floor(v))
                for step, w in ((lo, 1.0 - (v - lo)), (lo + 1, v - lo)):
                    if w > 0:
                        self._dest.append((k, np.minimum(np.arange(n) + step, seg_end), float(w)))
        return self._dest

    def _move(self, b: np.ndarray) -> np.ndarray:
        """Each velocity's row moved ``v`` positions along the route (split between the two nearest whole
        steps; mass that would leave a segment stays at its end)."""
        out = np.zeros_like(b)
        for k, dest, w in self._targets():
            np.add.at(out[k], dest, w * b[k])
        return out

    def _move_back(self, m: np.ndarray) -> np.ndarray:
        """The transpose of :meth:`_move` (the backward pass): each position gathers from where it moves to."""
        out = np.zeros_like(m)
        for k, dest, w in self._targets():
            out[k] += w * m[k, dest]
        return out

    def _mix(self, b: np.ndarray) -> np.ndarray:
        m = b * (1.0 - 2 * self.VELOCITY_MIX)
        m[1:] += self.VELOCITY_MIX * b[:-1]
        m[:-1] += self.VELOCITY_MIX * b[1:]
        m[0] += self.VELOCITY_MIX * b[0]  # the slowest and fastest keep what would leave the range
        m[-1] += self.VELOCITY_MIX * b[-1]
        return (1.0 - self.RELOCALISE) * m + self.RELOCALISE * m.sum() / m.size

    def _transition(self, b: np.ndarray, null: float) -> tuple[np.ndarray, float]:
        """One frame of motion: along the route (:meth:`_move`, :meth:`_mix`), off it with ``LEAVE``, back
        from off it to anywhere with ``RETURN``."""
        route = (1.0 - self.LEAVE) * self._mix(self._move(b)) + self.RETURN * null / b.size
        return route, (1.0 - self.RETURN) * null + self.LEAVE * float(b.sum())

    def _transition_back(self, m: np.ndarray, m_null: float) -> tuple[np.ndarray, float]:
        """The transpose of :meth:`_transition` (the backward pass; :meth:`_mix` is symmetric)."""
        route = (1.0 - self.LEAVE) * self._move_back(self._mix(m)) + self.LEAVE * m_null
        return route, (1.0 - self.RETURN) * m_null + self.RETURN * float(m.sum()) / m.size

    def likelihood(self, ref_cost: np.ndarray) -> tuple[np.ndarray, float]:
        """``[N]`` (route order) observation likelihood of one frame's costs by reference id, and that of
        being off the route (as likely as a reference ``OFF_ROUTE_Z`` below the frame's average)."""
        z = self.norm(contrast_normalise(ref_cost)[self.order])
        lo = min(float(z.min()), self.OFF_ROUTE_Z)
        return np.exp(-self.BETA * (z - lo)), float(np.exp(-self.BETA * (self.OFF_ROUTE_Z - lo)))

    def fix(self, post: np.ndarray, warm: bool) -> Fix:
        """The answer of a posterior ``[V, N]`` over the route (its mass off the route is the rest of 1);
        not ``warm`` (one frame seen): lost, confidence 0."""
        mass = post.sum(0)
        b = int(mass.argmax())
        ref = int(self.order[b])
        same = self.segment == self.segment[b]
        near = same & (np.abs(np.arange(len(mass)) - b) <= self.SPREAD)
        conf = float(mass[near].sum()) if warm else 0.0
        return Fix(self.labels[ref], float(self.xy[ref, 0]), float(self.xy[ref, 1]), conf,
                   conf < self.LOST_BELOW, ref=ref)

    def _forward(self, lik: tuple[np.ndarray, float]) -> tuple[np.ndarray, float]:
        if self.frames:
            self.belief, self.null = self._transition(self.belief, self.null)
        b, n = self.belief * lik[0][None], self.null * lik[1]
        total = float(b.sum()) + n
        self.belief, self.null = b / total, n / total
        self.frames += 1
        return self.belief, self.null

    def step(self, ref_cost: np.ndarray, dt: float = 0.0) -> Fix:
        """Causal: add one frame's cost of every reference (``[N]`` by id, lower = more alike)."""
        b, _ = self._forward(self.likelihood(ref_cost))
        return self.fix(b, self.frames >= 2)

    def smooth(self, ref_costs: Sequence[np.ndarray], times: np.ndarray | None = None) -> list[Fix]:
        """Offline: every frame of a sequence (``T`` costs ``[N]`` by reference id) with the forward and
        the backward pass (``times`` unused: a route's velocity is in frames)."""
        self.reset()
        liks = [self.likelihood(c) for c in ref_costs]
        fw = [(b.astype(np.float32), n) for b, n in (self._forward(lk) for lk in liks)]
        back, back_null = np.ones_like(self.belief), 1.0
        out: list[Fix] = []
        for t in range(len(fw) - 1, -1, -1):
            post, post_null = fw[t][0] * back, fw[t][1] * back_null
            out.append(self.fix(post / (float(post.sum()) + post_null), len(fw) >= 2))
            if t:
                back, back_null = self._transition_back(back * liks[t][0][None], back_null * liks[t][1])
                top = max(float(back.max()), back_null)
                back, back_null = back / top, back_null / top
        return out[::-1]


class SequenceMatcher:
    """SeqSLAM-style matching of the last L frames' place costs along straight paths in the plane (costs
    normalised per frame and per place, as the route matcher's)."""

    def __init__(self, places: Places, cfg: SeqConfig = SeqConfig()) -> None:
        cfg.check()
        self.places = places
        self.cfg = cfg
        dirs = [(math.cos(a), math.sin(a)) for a in np.arange(8) * math.pi / 4]
        self.vel = np.array([(0.0, 0.0)] + [(s * dx, s * dy) for s in cfg.speeds if s > 0 for dx, dy in dirs])
        self.reset()

    def reset(self) -> None:
        self.costs: list[np.ndarray] = []
        self.times: list[float] = []
        self.t = 0.0
        self.norm = ColumnNormaliser(len(self.places.xy))

    def step(self, place_cost: np.ndarray, dt: float) -> Fix:
        """Causal: add one frame's cost of every place (``[P]``, lower = more alike) and match the window
        ending at it."""
        self.t += dt if self.costs else 0.0
        self.costs.append(self.norm(contrast_normalise(place_cost)))
        self.times.append(self.t)
        self.costs, self.times = self.costs[-self.cfg.length:], self.times[-self.cfg.length:]
        return self.fix(self.scores(self.costs, self.t - np.asarray(self.times)), len(self.costs))

    def smooth(self, place_costs: Sequence[np.ndarray], times: np.ndarray | None = None) -> list[Fix]:
        """Offline: every frame of a sequence (``[T, P]`` costs, ``times`` [T] seconds) matched with the
        window centred on it (cut at the sequence's ends)."""
        self.reset()
        z = [self.norm(contrast_normalise(c)) for c in place_costs]
        times = np.arange(len(z)) / self.cfg.rate if times is None else np.asarray(times, dtype=np.float64)
        half = self.cfg.length // 2
        out = []
        for t in range(len(z)):
            lo, hi = max(0, t - half), min(len(z), t - half + self.cfg.length)
            out.append(self.fix(self.scores(z[lo:hi], times[t] - times[lo:hi]), hi - lo))
        return out

    def scores(self, costs: list[np.ndarray], back: np.ndarray) -> np.ndarray:
        """``[P]`` mean normalised cost of the best path ending at (causal) or passing (offline) each place:
        ``back`` [L] seconds from each frame of the window to the frame scored (negative: after it)."""
        xy = self.places.xy
        score = np.zeros((len(xy), len(self.vel)))
        for zt, b in zip(costs, back):
            pos = xy[:, None, :] - b * self.vel[None]  # [P, V, 2] where each path was then
            score += zt[self._nearest(pos)]
        return (score / len(costs)).min(1)

    def fix(self, per_place: np.ndarray, frames: int) -> Fix:
        xy = self.places.xy
        b = int(per_place.argmin())
        far = ((xy - xy[b]) ** 2).sum(1) >= self.cfg.radius**2
        conf = margin(per_place, b, far) if frames >= min(self.cfg.length, 2) else 0.0
        return Fix(str(self.places.labels[b]), float(xy[b, 0]), float(xy[b, 1]), conf, conf < self.cfg.lost_below)

    def _nearest(self, pos: np.ndarray) -> np.ndarray:
        if not hasattr(self, "_lut"):
            self._build_lut()
        ij = np.clip(((pos - self._lo) / self._cell).astype(int), 0, np.array(self._lut.shape) - 1)
        return self._lut[ij[..., 0], ij[..., 1]]

    def _build_lut(self) -> None:
        """A raster of the nearest place, so that a path's places are a look-up."""
        xy = self.places.xy
        d = np.sqrt(((xy[:, None] - xy[None]) ** 2).sum(-1) + np.eye(len(xy)) * 1e18).min(1) if len(xy) > 1 else [1.0]
        self._cell = max(float(np.median(d)) / 2, 0.02)
        self._lo = xy.min(0) - 2.0
        shape = np.ceil((xy.max(0) + 2.0 - self._lo) / self._cell).astype(int) + 1
        gx, gy = np.meshgrid(self._lo[0] + (np.arange(shape[0]) + 0.5) * self._cell,
                             self._lo[1] + (np.arange(shape[1]) + 0.5) * self._cell, indexing="ij")
        g = np.stack([gx.ravel(), gy.ravel()], 1)
        lut = np.empty(len(g), dtype=np.int64)
        for s in range(0, len(g), 4096):
            lut[s:s + 4096] = ((g[s:s + 4096, None] - xy[None]) ** 2).sum(-1).argmin(1)
        self._lut = lut.reshape(shape[0], shape[1])
