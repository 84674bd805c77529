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
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from placerec.core.errors import OptionError, PlacerecError
from placerec.data.manifest import Manifest, check_time_order, is_number, kidnap_flags
from placerec.inference.localizer import Candidates, Localizer, merge_candidates, usable_rotations
from placerec.inference.vote import vote_weights

log = logging.getLogger(__name__)

METHODS = ("filter", "seqslam")
# yaw rotations each frame is matched at: 8 (45 degree steps) keep the candidates useful while the
# robot turns; 4 let a turn at an aisle's end lock the filter onto a look-alike place for a dozen
# frames in one of two demo runs (p95 error 4.8 m against 0.22 m with 8; docs/RESULTS.md §4)
TRACK_ROTATIONS = 8
MAX_STEP = 10.0  # metres of odometry between two frames beyond which a step is refused as implausible


# --------------------------------------------------------------------------- motion


@dataclass(frozen=True)
class Motion:
    """Motion since the previous frame.

    ``frame``: ``robot`` (``forward``/``left`` metres in the robot frame at the previous frame,
    ``turn`` degrees counter-clockwise), ``world`` (``forward``/``left`` are world dx/dy: odometry
    without heading, taken as aligned with the map) or ``none`` (no odometry: only ``dt``).
    """

    frame: str
    forward: float = 0.0
    left: float = 0.0
    turn: float = 0.0
    dt: float = 0.1


def _wrap(deg: np.ndarray | float) -> np.ndarray | float:
    return (np.asarray(deg) + 180.0) % 360.0 - 180.0


def odometry_source(columns: list[str]) -> str:
    """Which odometry :func:`motions` reads from these columns: ``robot`` (``dx,dy``, or
    ``x_odom,y_odom,heading_odom``), ``world`` (``x_odom,y_odom`` without heading) or ``none``."""
    cols = set(columns)
    if {"dx", "dy"} <= cols:
        return "robot"
    if {"x_odom", "y_odom"} <= cols:
        return "robot" if "heading_odom" in cols else "world"
    return "none"


def odometry_step(x0: float, y0: float, h0: float, x1: float, y1: float, h1: float) -> tuple[float, float, float]:
    """``(forward, left, turn)`` between two odometry poses (metres, degrees): the displacement
    turned into the robot's frame at the mid heading, and the wrapped heading change."""
    turn = float(_wrap(h1 - h0))
    mid = math.radians(h0 + turn / 2)
    dx, dy = x1 - x0, y1 - y0
    return -math.sin(mid) * dx + math.cos(mid) * dy, -math.cos(mid) * dx - math.sin(mid) * dy, turn


def motions(manifest: Manifest, rate: float = 10.0) -> list[Motion]:
    """One :class:`Motion` per row (the first row's is zero) from the manifest's odometry columns.

    ``dx,dy[,dheading]``: robot-frame motion since the previous row (x forward, y left, as a ROS
    ``base_link``). ``x_odom,y_odom[,heading_odom]``: the odometry pose of each row, differenced.
    Neither: ``none``. ``dt`` from ``timestamp`` (seconds) where present, else ``1 / rate``.
    """
    cols = set(manifest.columns)
    n = len(manifest)

    def num(name: str) -> np.ndarray:
        vals = manifest.column(name)
        try:
            out = np.array([float(v) for v in vals])
        except ValueError:
            bad = next(i for i, v in enumerate(vals) if not is_number(v))
            raise PlacerecError(f"{manifest.where(bad)}: {name}={vals[bad]!r} is not a number; fix the odometry "
                                "column or drop it") from None
        if not np.isfinite(out).all():
            bad = int(np.flatnonzero(~np.isfinite(out))[0])
            raise PlacerecError(f"{manifest.where(bad)}: {name} is {vals[bad]!r}; it must be a finite number "
                                "(fill the gap or drop the column)")
        return out

    for have, need in (("dx", "dy"), ("dy", "dx"), ("dheading", "dx"), ("x_odom", "y_odom"), ("y_odom", "x_odom"),
                       ("heading_odom", "x_odom")):
        if have in cols and need not in cols:
            raise PlacerecError(f"{manifest.source}: has a {have!r} column but no {need!r}; odometry is "
                                "dx,dy[,dheading] or x_odom,y_odom[,heading_odom]: add the missing column or drop "
                                "the partial one")
    if "timestamp" in cols:
        t = num("timestamp")
        dts = np.diff(t, prepend=t[0])
        if (dts[1:] < 0).any():
            bad = int(np.flatnonzero(dts < 0)[0])
            raise PlacerecError(f"{manifest.where(bad)}: timestamp goes backwards; sort the frames by time")
        dts[0] = 0.0
    else:
        dts = np.full(n, 1.0 / rate)
        dts[0] = 0.0

    def plausible(steps: np.ndarray, name: str) -> None:
        big = np.flatnonzero(np.abs(steps) > MAX_STEP)
        if big.size:
            i = int(big[0])
            raise PlacerecError(f"{manifest.where(i)}: {name} moves {abs(steps[i]):g} m since the previous frame "
                                f"(more than {MAX_STEP:g}); check the odometry units (metres) and order")

    source = odometry_source(manifest.columns)
    if {"dx", "dy"} <= cols:
        dx, dy = num("dx"), num("dy")
        plausible(dx, "dx")
        plausible(dy, "dy")
        dh = num("dheading") if "dheading" in cols else np.zeros(n)
        return [Motion("robot", float(dx[i]), float(dy[i]), float(dh[i]), float(dts[i])) if i else Motion("robot")
                for i in range(n)]
    if source != "none":
        xo, yo = num("x_odom"), num("y_odom")
        plausible(np.r_[0.0, np.diff(xo)], "x_odom")
        plausible(np.r_[0.0, np.diff(yo)], "y_odom")
        out = [Motion(source, dt=0.0)]
        if source == "robot":
            ho = num("heading_odom")
            for i in range(1, n):
                fwd, left, turn = odometry_step(xo[i - 1], yo[i - 1], ho[i - 1], xo[i], yo[i], ho[i])
                out.append(Motion("robot", fwd, left, turn, float(dts[i])))
        else:
            out += [Motion("world", float(xo[i] - xo[i - 1]), float(yo[i] - yo[i - 1]), 0.0, float(dts[i]))
                    for i in range(1, n)]
        return out
    return [Motion("none", dt=float(d)) for d in dts]


# --------------------------------------------------------------------------- places


@dataclass
class Places:
    """The places a tracker names: one label and position each (the mean of its references)."""

    labels: np.ndarray  # [P] str
    xy: np.ndarray  # [P, 2]
    ref_place: np.ndarray  # [N] place index of each reference / candidate id
    ref_heading: np.ndarray | None = None  # [N] degrees, where the references have a heading column

    @classmethod
    def of(cls, loc: Localizer) -> Places:
        labels = np.asarray(loc.place_labels(loc.label_kind)).astype(str)
        xy = np.asarray(loc.place_xy, dtype=np.float64)
        if not np.isfinite(xy).all():
            raise PlacerecError("tracking needs x,y positions for every reference (or class); the index or "
                                "checkpoint has places without them: rebuild it from a manifest with x,y columns")
        names, inv = np.unique(labels, return_inverse=True)
        cxy = np.zeros((len(names), 2))
        np.add.at(cxy, inv, xy)
        cxy /= np.bincount(inv, minlength=len(names))[:, None]
        heading = None
        index = getattr(loc, "index", None)
        if index is not None and "heading" in index.columns:
            try:
                heading = np.array([float(v) for v in index.column("heading")])
            except ValueError:
                heading = None
            if heading is not None and not np.isfinite(heading).all():
                heading = None
        return cls(names, cxy, inv, heading)

    def nearest(self, x: float, y: float) -> int:
        return int(np.argmin((self.xy[:, 0] - x) ** 2 + (self.xy[:, 1] - y) ** 2))


@dataclass(frozen=True)
class Fix:
    """A tracker's answer for one frame."""

    label: str | None
    x: float
    y: float
    confidence: float
    lost: bool
    heading: float | None = None

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for k in ("x", "y", "heading", "confidence"):
            if d[k] is not None and not np.isfinite(d[k]):
                d[k] = None
        return d


# --------------------------------------------------------------------------- particle filter


@dataclass(frozen=True)
class FilterConfig:
    """Parameters of :class:`ParticleFilter` (defaults tuned on the synthetic warehouse's drives).

    Attributes:
        particles: particles (cost per frame grows linearly).
        sigma: metres, spread of the evidence about each candidate's position.
        floor: likelihood floor (relative to a perfect match), the chance a frame's candidates are wrong.
        reset: least share of particles redrawn about the frame's candidates each frame; more are
            redrawn when the frames stop matching the particles (first fix, kidnaps); 0: none
            ever (plain Monte Carlo localisation, which cannot recover from a kidnap).
        odom_noise: relative error of odometry distances (sigma).
        turn_noise: degrees of heading noise per frame (sigma).
        speed: m/s, the motion prior when there is no odometry (a random walk of speed * dt).
        radius: metres; confidence is the posterior's mass within this of the estimate.
        lost_below: a fix with lower confidence is reported lost.
        heading_sigma: degrees; spread of the heading evidence (reference heading minus the
            rotation at which the frame matched it), where the references have headings.
        alpha_fast, alpha_slow: smoothing of the short- and long-term mean likelihood whose
            ratio decides how many particles are redrawn (augmented MCL); a short-term average
            over about 10 frames ignores a few look-alike frames and reacts to a kidnap.
        seed: seed of the particles' draws.
    """

    particles: int = 1000
    sigma: float = 0.3
    floor: float = 0.3
    reset: float = 0.01
    odom_noise: float = 0.1
    turn_noise: float = 2.0
    speed: float = 1.5
    radius: float = 0.5
    lost_below: float = 0.4
    heading_sigma: float = 30.0
    alpha_fast: float = 0.1
    alpha_slow: float = 0.01
    seed: int = 0

    def check(self) -> None:
        if self.particles < 10:
            raise OptionError(f"--particles must be >= 10, got {self.particles}")
        for name in ("sigma", "radius", "speed"):
            if not getattr(self, name) > 0:
                raise OptionError(f"--{name} must be > 0, got {getattr(self, name)}")
        for name in ("floor", "reset", "lost_below"):
            if not 0 <= getattr(self, name) <= 1:
                raise OptionError(f"--{name.replace('_', '-')} must lie in [0, 1], got {getattr(self, name)}")


class ParticleFilter:
    """Monte Carlo localisation over x, y, heading, observed through ranked candidates.

    Use :meth:`step` once per frame, in order; :meth:`reset` at the start of a new sequence.
    """

    def __init__(self, places: Places, cfg: FilterConfig = FilterConfig()) -> None:
        cfg.check()
        self.places = places
        self.cfg = cfg
        lo, hi = places.xy.min(0), places.xy.max(0)
        self.lo, self.hi = lo - 1.0, hi + 1.0  # the robot stays near the mapped area
        self.bin = cfg.radius
        self.nbins = np.maximum(1, np.ceil((self.hi - self.lo) / self.bin).astype(int))
        self.reset()

    def reset(self) -> None:
        """Forget everything: particles uniform over the places, headings uniform."""
        self.rng = np.random.default_rng(self.cfg.seed)
        m = self.cfg.particles
        pick = self.rng.integers(len(self.places.xy), size=m)
        self.p = np.empty((m, 3))
        self.p[:, :2] = self.places.xy[pick] + self.rng.normal(0, self.cfg.radius, (m, 2))
        self.p[:, 2] = self.rng.uniform(0, 360, m)
        self.w = np.full(m, 1.0 / m)
        self.w_slow: float | None = None
        self.w_fast: float | None = None

    # -- the three parts of a step
    def predict(self, mo: Motion) -> None:
        c, p, r = self.cfg, self.p, self.rng
        m = len(p)
        if mo.frame == "none":  # a random walk: speed * dt metres, up to half a turn per second
            if mo.dt > 0:
                p[:, :2] += r.normal(0, c.speed * mo.dt, (m, 2))
                p[:, 2] = (p[:, 2] + r.normal(0, 180.0 * mo.dt, m)) % 360
        elif mo.frame == "world":
            dist = math.hypot(mo.forward, mo.left)
            p[:, 0] += mo.forward + r.normal(0, c.odom_noise * dist + 0.01, m)
            p[:, 1] += mo.left + r.normal(0, c.odom_noise * dist + 0.01, m)
        else:
            dist = math.hypot(mo.forward, mo.left)
            turn = mo.turn + r.normal(0, c.turn_noise, m)
            mid = np.radians(p[:, 2] + turn / 2)
            fwd = mo.forward * (1 + r.normal(0, c.odom_noise, m)) + r.normal(0, 0.01, m)
            left = mo.left * (1 + r.normal(0, c.odom_noise, m)) + r.normal(0, 0.01 + 0.1 * c.odom_noise * dist, m)
            p[:, 0] += -np.sin(mid) * fwd - np.cos(mid) * left
            p[:, 1] += np.cos(mid) * fwd - np.sin(mid) * left
            p[:, 2] = (p[:, 2] + turn) % 360
        if not np.isfinite(p).all():  # never carry a broken state forward: start again
            self.reset()
            return
        np.clip(p[:, 0], self.lo[0], self.hi[0], out=p[:, 0])
        np.clip(p[:, 1], self.lo[1], self.hi[1], out=p[:, 1])

    def update(self, cand_xy: np.ndarray, cand_w: np.ndarray, cand_heading: np.ndarray | None = None) -> None:
        """Weigh the particles by the candidates (``[K, 2]`` positions, ``[K]`` weights summing to
        1, and optionally ``[K]`` headings in degrees, NaN where unknown)."""
        c, r = self.cfg, self.rng
        ok = np.isfinite(cand_xy).all(1) & (cand_w > 0)
        if not ok.any():
            return
        xy, w = cand_xy[ok], cand_w[ok] / cand_w[ok].sum()
        hd = None if cand_heading is None else np.asarray(cand_heading, dtype=np.float64)[ok]
        like = c.floor + self._match(self.p, xy, w, hd)
        # augmented MCL (Thrun et al., Probabilistic Robotics 8.3.5): when frames stop matching
        # the particles (short-term mean likelihood below the long-term one), redraw more of them
        # where the image says; ``reset`` of them always
        mean_like = float(self.w @ like)
        self.w_slow = mean_like if self.w_slow is None else self.w_slow + c.alpha_slow * (mean_like - self.w_slow)
        self.w_fast = mean_like if self.w_fast is None else self.w_fast + c.alpha_fast * (mean_like - self.w_fast)
        share = min(0.5, c.reset + max(0.0, 1.0 - self.w_fast / max(self.w_slow, 1e-12))) if c.reset > 0 else 0.0
        n_new = int(round(share * len(self.p)))
        self.w *= like / max(mean_like, 1e-300)  # the weights summed to 1: this normalises them
        if n_new:
            slot = r.choice(len(self.p), n_new, replace=False)
            src = r.choice(len(xy), n_new, p=w)
            new = np.empty((n_new, 3))
            new[:, :2] = xy[src] + r.normal(0, c.sigma / 2, (n_new, 2))
            h_new = r.uniform(0, 360, n_new)
            if hd is not None:
                known = np.isfinite(hd[src])
                h_new[known] = hd[src][known] + r.normal(0, c.heading_sigma, int(known.sum()))
            new[:, 2] = h_new % 360
            self.p[slot] = new
            self.w[slot] = (c.floor + self._match(new, xy, w, hd)) / (len(self.p) * max(mean_like, 1e-12))
        s = self.w.sum()
        self.w = self.w / s if s > 0 and np.isfinite(s) else np.full(len(self.w), 1.0 / len(self.w))
        if 1.0 / np.square(self.w).sum() < len(self.w) / 2:
            self._resample()

    def _match(self, p: np.ndarray, xy: np.ndarray, w: np.ndarray, hd: np.ndarray | None) -> np.ndarray:
        """``[M]`` how well particles ``p`` agree with the candidates (0..1, before the floor)."""
        c = self.cfg
        g = np.exp(-((p[:, None, :2] - xy[None]) ** 2).sum(-1) / (2 * c.sigma**2))
        if hd is not None and np.isfinite(hd).any():
            kappa = 1.0 / math.radians(c.heading_sigma) ** 2
            dh = np.radians(p[:, None, 2] - np.where(np.isfinite(hd), hd, 0.0)[None])
            gh = 0.1 + 0.9 * np.exp(kappa * (np.cos(dh) - 1))
            g = g * np.where(np.isfinite(hd)[None], gh, 1.0)
        return g @ w

    def _resample(self) -> None:
        m = len(self.w)
        pos = (self.rng.random() + np.arange(m)) / m
        idx = np.minimum(np.searchsorted(np.cumsum(self.w), pos), m - 1)
        self.p = self.p[idx]
        self.w = np.full(m, 1.0 / m)

    def estimate(self) -> Fix:
        """The densest cluster: weighted mean of the particles in the heaviest 3 x 3 block of
        ``radius`` bins; confidence = its mass."""
        b = np.clip(((self.p[:, :2] - self.lo) / self.bin).astype(int), 0, self.nbins - 1)
        nx, ny = int(self.nbins[0]), int(self.nbins[1])
        hist = np.bincount(b[:, 0] * ny + b[:, 1], weights=self.w, minlength=nx * ny).reshape(nx, ny)
        pad = np.pad(hist, 1)
        win = np.zeros((nx, ny))
        for i in range(3):
            for j in range(3):
                win += pad[i:i + nx, j:j + ny]
        bx, by = np.unravel_index(int(np.argmax(win)), win.shape)
        sel = (np.abs(b[:, 0] - bx) <= 1) & (np.abs(b[:, 1] - by) <= 1)
        ws = self.w[sel]
        mass = float(ws.sum())
        x, y = (self.p[sel, :2] * ws[:, None]).sum(0) / max(mass, 1e-12)
        hr = np.radians(self.p[sel, 2])
        heading = float(np.degrees(np.arctan2((np.sin(hr) * ws).sum(), (np.cos(hr) * ws).sum())) % 360)
        lab = str(self.places.labels[self.places.nearest(x, y)])
        return Fix(lab, float(x), float(y), mass, mass < self.cfg.lost_below, heading)

    def step(self, cand_xy: np.ndarray, cand_w: np.ndarray, motion: Motion,
             cand_heading: np.ndarray | None = None) -> Fix:
        self.predict(motion)
        self.update(cand_xy, cand_w, cand_heading)
        return self.estimate()


# --------------------------------------------------------------------------- sequence matching


@dataclass(frozen=True)
class SeqConfig:
    """Parameters of :class:`SequenceMatcher`.

    Attributes:
        length: frames matched (L).
        speeds: m/s of the straight paths tried (0 = standing still), in 8 directions each.
        rate: frames per second where the manifest has no timestamps.
        lost_below: confidence (1 - best / second-best score outside ``radius``) under which the fix is lost.
        radius: metres; the second-best path must end at least this far from the best.
    """

    length: int = 10
    speeds: tuple[float, ...] = (0.0, 0.5, 1.0, 1.5)
    rate: float = 10.0
    lost_below: float = 0.1
    radius: float = 1.0

    def check(self) -> None:
        if self.length < 1:
            raise OptionError(f"--length must be >= 1, got {self.length}")
        if not self.speeds or min(self.speeds) < 0:
            raise OptionError("--speeds must be non-negative m/s")


class SequenceMatcher:
    """SeqSLAM-style matching of the last L frames' place costs along straight paths."""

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

    def step(self, place_cost: np.ndarray, dt: float) -> Fix:
        """Add one frame's cost of every place (``[P]``, lower = more alike) and match."""
        c = np.asarray(place_cost, dtype=np.float64)
        ok = np.isfinite(c)
        z = np.zeros_like(c)
        if ok.sum() > 1:  # contrast normalisation per frame (SeqSLAM's local enhancement, globally)
            sd = c[ok].std()
            z[ok] = (c[ok] - c[ok].mean()) / (sd if sd > 0 else 1.0)
        z[~ok] = z[ok].max() if ok.any() else 0.0
        self.t += dt if self.costs else 0.0
        self.costs.append(z)
        self.times.append(self.t)
        self.costs, self.times = self.costs[-self.cfg.length:], self.times[-self.cfg.length:]
        xy = self.places.xy
        score = np.zeros((len(xy), len(self.vel)))
        for zt, tt in zip(self.costs, self.times):
            back = self.t - tt  # seconds before now
            pos = xy[:, None, :] - back * self.vel[None]  # [P, V, 2] where each path was then
            score += zt[self._nearest(pos)]
        score /= len(self.costs)
        best_v = score.argmin(1)
        per_place = score[np.arange(len(xy)), best_v]
        b = int(per_place.argmin())
        far = ((xy - xy[b]) ** 2).sum(1) >= self.cfg.radius**2
        second = per_place[far].min() if far.any() else per_place[b]
        # scores are z-scores (negative = better than average): margin relative to the spread
        conf = float(np.clip((second - per_place[b]) / (abs(second) + 1e-9), 0, 1)) if far.any() else 0.0
        warm = len(self.costs) >= min(self.cfg.length, 2)
        return Fix(str(self.places.labels[b]), float(xy[b, 0]), float(xy[b, 1]), conf,
                   (not warm) or conf < self.cfg.lost_below)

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


# --------------------------------------------------------------------------- driving a tracker over frames


def sequences_of(manifest: Manifest) -> list[np.ndarray]:
    """Row indices of each sequence (``sequence`` column, in order of first appearance; one
    sequence without it), each in file order, which must be time order where there is a
    ``timestamp`` (a frame whose time goes backwards is an error naming its line)."""
    if "sequence" in manifest.columns:
        names = manifest.column("sequence")
        order = list(dict.fromkeys(names.tolist()))
        groups = [np.flatnonzero(names == s) for s in order]
    else:
        groups = [np.arange(len(manifest))]
    if "timestamp" in manifest.columns:
        sub = []
        for g in groups:
            bad = [i for i in g if not is_number(manifest.rows[i]["timestamp"])
                   or not math.isfinite(float(manifest.rows[i]["timestamp"]))]
            if bad:
                raise PlacerecError(f"{manifest.where(int(bad[0]))}: timestamp {manifest.rows[bad[0]]['timestamp']!r} "
                                    "is not a finite number; timestamps are seconds")
            t = np.array([float(manifest.rows[i]["timestamp"]) for i in g])
            if len(np.unique(t)) < len(t) and "sequence" not in manifest.columns:
                log.warning("%s: timestamps repeat and there is no 'sequence' column: if these are several drives, "
                            "add one (they are tracked as one drive now)", manifest.source)
            sub.append(g)
        seq = np.zeros(len(manifest), dtype=np.int64)
        for n, g in enumerate(groups):
            seq[g] = n
        check_time_order(manifest, seq, np.array([float(r["timestamp"]) for r in manifest.rows]))
        groups = sub
    return groups


@dataclass
class FrameResult:
    """One tracked frame: the tracker's fix, the single-image answer beside it, timings, and
    which manifest row it is."""

    query: str
    sequence: str
    fix: Fix
    single: dict[str, Any]
    track_ms: float
    embed_ms: float
    row: int = -1  # the manifest row

    def to_dict(self) -> dict[str, Any]:
        return {"query": self.query, "sequence": self.sequence, "answer": self.fix.to_dict(),
                "single": self.single, "track_ms": round(self.track_ms, 4), "embed_ms": round(self.embed_ms, 3)}


def candidate_weights(loc: Localizer, cands: Candidates, i: int, k: int) -> tuple[np.ndarray, np.ndarray]:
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


def place_costs(loc: Localizer, cands: Candidates, i: int, places: Places) -> np.ndarray:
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


def rotated_candidates(loc: Localizer, batch: Any, n: int, rotations: int) -> tuple[Candidates, np.ndarray]:
    """The ``n`` best candidates of each image of a preprocessed batch over ``rotations`` yaw
    rotations of it, and ``[B, n]`` the view each came from: all views go through the network in
    chunks of ``max(batch size, rotations)`` images (one pass for a single frame) and one search."""
    import torch

    from placerec.inference.localizer import rotated_views

    if rotations == 1:
        c = loc.search(loc.outputs(batch), n)
        return c, np.where(c.ids >= 0, 0, -1)
    b = len(batch)
    views = torch.cat(rotated_views(batch, rotations, loc.geometry))  # view-major: row r * b + i
    step = max(loc.options.batch_size, rotations)
    with loc.single_view():  # these views are the yaw search; which one matched gives the heading
        out = np.concatenate([loc.outputs(views[s:s + step]) for s in range(0, len(views), step)])
        c = loc.search(out, n)
    per_view = [Candidates(c.ids[r * b:(r + 1) * b], c.scores[r * b:(r + 1) * b], c.labels[r * b:(r + 1) * b],
                           c.xy[r * b:(r + 1) * b]) for r in range(rotations)]
    return merge_candidates(per_view, n, loc.mode == "retrieval")


def observe(loc: Localizer, files: list[Path], n: int, rotations: int = 1, use_cache: bool = False,
            skip_bad: bool = False) -> tuple[Candidates, np.ndarray, float]:
    """The ``n`` best candidates of every frame, over ``rotations`` yaw rotations of it (a robot
    drives both ways along an aisle whose references all face one way), and the milliseconds of
    embedding per frame; and ``[Q, n]`` the rotation (index into ``range(rotations)``) each
    candidate matched best at. One rotation: the localizer's own batched, cached path."""
    t0 = time.perf_counter()
    if rotations < 1:
        raise OptionError(f"--rotations must be >= 1, got {rotations}")
    rotations = usable_rotations(rotations, loc.geometry)
    if rotations == 1:
        with loc.single_view():  # as it is: the tracker takes the match's heading from the reference's
            out, ok = loc.outputs_for_files(files, desc="embedding frames", skip_bad=skip_bad, use_cache=use_cache)
            cands = loc.search(out, n)
        view = np.where(cands.ids >= 0, 0, -1)
    else:
        from torch.utils.data import DataLoader

        from placerec.core import progress
        from placerec.inference.embed import ImageDataset, collate_images

        cfg = loc.model.config
        dl = DataLoader(ImageDataset(files, loc.geometry, cfg.input_size, cfg.mean, cfg.std),
                        batch_size=loc.options.batch_size, collate_fn=collate_images, num_workers=0)
        parts = []
        for _idx, batch, errors in progress.track(dl, desc=f"embedding frames x {rotations} rotations"):
            if errors:
                raise PlacerecError(errors[0][1])
            parts.append(rotated_candidates(loc, batch, n, rotations))
        cands = Candidates(*(np.concatenate([getattr(c, f) for c, _ in parts]) for f in ("ids", "scores", "labels",
                                                                                            "xy")))
        view = np.concatenate([v for _, v in parts])
    return cands, view, 1000 * (time.perf_counter() - t0) / max(1, len(files))


def track(loc: Localizer, manifest: Manifest, method: str = "filter", filter_cfg: FilterConfig = FilterConfig(),
          seq_cfg: SeqConfig = SeqConfig(), rate: float = 10.0, use_odometry: bool = True,
          rotations: int = TRACK_ROTATIONS, use_cache: bool = False,
          observed: tuple[Candidates, np.ndarray, float] | None = None) -> list[FrameResult]:
    """Track every sequence of ``manifest`` with ``loc``'s candidates; one result per row, in the
    manifest's order of sequences and time (:func:`row_order`). ``single`` is the one-image
    answer of the same (rotation-merged) candidates. ``observed``: :func:`observe`'s result for
    these frames, to compare trackers without embedding again (it needs enough candidates:
    every reference for ``seqslam``)."""
    if method not in METHODS:
        raise OptionError(f"--method must be one of {', '.join(METHODS)}, got {method!r}")
    if loc.mode == "regress":
        raise OptionError("tracking needs ranked places: pass an index or a classify checkpoint, not a regressor")
    places = Places.of(loc)
    n_all = len(places.ref_place)
    cands, view, embed_ms = observed or observe(loc, manifest.files, n_all if method == "seqslam" else loc.k,
                                                rotations, use_cache)
    singles = [loc.answer(cands, i)[0].to_dict() for i in range(len(manifest))]
    heads = candidate_headings(places, cands, view, rotations)
    if heads is not None:
        heads = heads[:, : loc.k]
    results: list[FrameResult] = []
    names = manifest.column("sequence") if "sequence" in manifest.columns else None
    for g in sequences_of(manifest):
        mos = motions(manifest.subset(g), rate)
        if not use_odometry:
            mos = [Motion("none", dt=m.dt) for m in mos]
        tracker: ParticleFilter | SequenceMatcher
        tracker = ParticleFilter(places, filter_cfg) if method == "filter" else SequenceMatcher(places, seq_cfg)
        for j, i in enumerate(g):
            mo = mos[j]
            ts = time.perf_counter()
            if isinstance(tracker, ParticleFilter):
                xy, w = candidate_weights(loc, cands, int(i), loc.k)
                fix = tracker.step(xy, w, mo, heads[i] if heads is not None else None)
            else:
                fix = tracker.step(place_costs(loc, cands, int(i), places), mo.dt)
            results.append(FrameResult(str(manifest.rows[i].get("path", manifest.files[i])),
                                       str(names[i]) if names is not None else "",
                                       fix, singles[i], 1000 * (time.perf_counter() - ts), embed_ms, int(i)))
    return results


def row_order(manifest: Manifest) -> np.ndarray:
    """The manifest rows in the order :func:`track` returns them."""
    return np.concatenate(sequences_of(manifest)) if len(manifest) else np.zeros(0, dtype=np.int64)


# --------------------------------------------------------------------------- evaluation of sequences



def kidnap_frames(manifest: Manifest, order: np.ndarray) -> np.ndarray:
    """Positions (in ``order``) where the robot was carried: rows with ``kidnap`` = 1 where the
    manifest has that column, else ground-truth jumps between consecutive frames of a sequence
    longer than 1 m and than 10 times the sequence's median step."""
    if "kidnap" in manifest.columns:
        return np.flatnonzero(kidnap_flags(manifest)[order])
    if not manifest.has_xy:
        return np.zeros(0, dtype=np.int64)
    xy = manifest.xy()[order]
    seq = manifest.column("sequence")[order] if "sequence" in manifest.columns else np.zeros(len(order))
    d = np.r_[0.0, np.hypot(*np.diff(xy, axis=0).T)]
    same = np.r_[False, seq[1:] == seq[:-1]]
    out = []
    for s in dict.fromkeys(seq.tolist()):
        idx = np.flatnonzero(seq == s)
        steps = d[idx][same[idx]]
        lim = max(1.0, 10 * float(np.median(steps))) if steps.size else 1.0
        out += [int(i) for i in idx if same[i] and d[i] > lim]
    return np.array(sorted(out), dtype=np.int64)


def track_report(results: list[FrameResult], manifest: Manifest, label_kind: str, fix_radius: float = 0.5,
                 config: dict[str, Any] | None = None) -> dict[str, Any]:
    """Per-frame accuracy (tracker and single image), error percentiles, time to first fix,
    recovery after each kidnap, latency per frame.

    A frame is *fixed* when the tracker is not lost and within ``fix_radius`` metres of the
    truth (its place label equals the truth's where there are no x,y). Accuracy after the first
    fix counts each sequence's frames from its first fixed frame on, kidnap frames included.
    """
    order = np.array([r.row for r in results], dtype=np.int64)  # the manifest row of each result
    truth_lab = manifest.labels(label_kind)[order].astype(str)
    truth_xy = manifest.xy()[order]
    est = np.array([[r.fix.x, r.fix.y] for r in results]).reshape(-1, 2)
    single = np.array([[np.nan if r.single.get("x") is None else r.single["x"],
                        np.nan if r.single.get("y") is None else r.single["y"]] for r in results]).reshape(-1, 2)
    lab = np.array([r.fix.label or "" for r in results], dtype=str)
    s_lab = np.array([str(r.single.get("label") or "") for r in results], dtype=str)
    lost = np.array([r.fix.lost for r in results], dtype=bool)
    err = np.hypot(*(est - truth_xy).T)
    s_err = np.hypot(*(single - truth_xy).T)
    correct = lab == truth_lab
    near = (err <= fix_radius) if manifest.has_xy else correct
    fixed = near & ~lost
    seqs = [r.sequence for r in results]
    after = np.zeros(len(results), dtype=bool)
    first_fix: dict[str, int | None] = {}
    seq_pos = np.zeros(len(results), dtype=np.int64)  # frame number within its sequence
    seq_end = np.zeros(len(results), dtype=np.int64)  # one past its sequence's last result
    cuts = [0] + [j for j in range(1, len(results)) if seqs[j] != seqs[j - 1]] + [len(results)]
    for a, b in zip(cuts[:-1], cuts[1:]):  # the results come one sequence after another
        seq_pos[a:b], seq_end[a:b] = np.arange(b - a), b
        hit = np.flatnonzero(fixed[a:b])
        first_fix[seqs[a]] = int(hit[0]) if hit.size else None
        if hit.size:
            after[a + hit[0]:b] = True
    recover = []
    for k in kidnap_frames(manifest, order):
        hit = np.flatnonzero(fixed[k:seq_end[k]])
        recover.append({"frame": int(seq_pos[k]), "sequence": seqs[k],
                        "frames_to_recover": int(hit[0]) if hit.size else None})
    tms = np.array([r.track_ms for r in results])

    def pct(e: np.ndarray) -> dict[str, float | None]:
        e = e[np.isfinite(e)]
        if not e.size:
            return {"mean": None, "p50": None, "p95": None, "max": None}
        return {"mean": float(e.mean()), "p50": float(np.percentile(e, 50)), "p95": float(np.percentile(e, 95)),
                "max": float(e.max())}

    report = {
        "config": config or {},
        "frames": len(results),
        "sequences": len(first_fix),
        "label": label_kind,
        "fix_radius_m": fix_radius,
        "tracker": {
            "accuracy": float(correct.mean()) if len(results) else 0.0,
            "accuracy_after_first_fix": float(correct[after].mean()) if after.any() else None,
            "within_fix_radius": float(near.mean()) if len(results) else 0.0,
            "lost": float(lost.mean()) if len(results) else 0.0,
            "error_m": pct(err),
            "error_after_first_fix_m": pct(err[after]),
        },
        "single_image": {
            "accuracy": float((s_lab == truth_lab).mean()) if len(results) else 0.0,
            "accuracy_after_first_fix": float((s_lab == truth_lab)[after].mean()) if after.any() else None,
            "error_m": pct(s_err),
        },
        "first_fix_frame": first_fix,
        "kidnaps": recover,
        "latency_ms": {"track_p50": float(np.percentile(tms, 50)) if tms.size else None,
                       "track_p95": float(np.percentile(tms, 95)) if tms.size else None,
                       "embed_per_frame": results[0].embed_ms if results else None},
        "_arrays": {"order": order, "seq_pos": seq_pos, "truth_xy": truth_xy, "truth_lab": truth_lab, "est": est,
                    "single": single, "err": err, "s_err": s_err, "lost": lost, "correct": correct},
    }
    return report


def write_track_report(out_dir: str | Path, report: dict[str, Any], results: list[FrameResult],
                       manifest: Manifest, inputs: Sequence[str | Path | None] = (), overwrite: bool = False) -> Path:
    """``report.json``, ``frames.csv`` and ``trajectory.png`` in ``out_dir`` (atomically)."""
    from placerec.core.io import write_json
    from placerec.data.manifest import write_manifest
    from placerec.evaluation.evaluate import _fmt as _f
    from placerec.evaluation.evaluate import publish_report

    a = report.pop("_arrays")

    def write(tmp: Path) -> None:
        rows = []
        for j, r in enumerate(results):
            f = r.fix
            rows.append({"sequence": r.sequence, "frame": int(a["seq_pos"][j]), "query": r.query,
                         "true_label": a["truth_lab"][j],
                         "x": _f(a["truth_xy"][j, 0]), "y": _f(a["truth_xy"][j, 1]), "label": f.label or "",
                         "est_x": _f(f.x), "est_y": _f(f.y), "confidence": _f(f.confidence), "lost": int(f.lost),
                         "error_m": _f(a["err"][j]), "single_label": r.single.get("label") or "",
                         "single_error_m": _f(a["s_err"][j]), "track_ms": f"{r.track_ms:.4f}"})
        write_manifest(tmp / "frames.csv", rows, list(rows[0].keys()) if rows else ["frame"])
        if len(results) and np.isfinite(a["truth_xy"]).all():
            from placerec.evaluation.plots import trajectory

            trajectory(tmp / "trajectory.png", [r.sequence for r in results], a)
        write_json(tmp / "report.json", report)

    return publish_report(out_dir, write, inputs, overwrite)


def format_track_summary(report: dict[str, Any]) -> str:
    t, s = report["tracker"], report["single_image"]

    def pc(v: float | None) -> str:
        return "n/a" if v is None else f"{100 * v:.1f}%"

    def m(v: float | None) -> str:
        return "n/a" if v is None else f"{v:.2f}"

    fixes = [v for v in report["first_fix_frame"].values()]
    rec = [k["frames_to_recover"] for k in report["kidnaps"]]
    lines = [
        f"{report['frames']} frames in {report['sequences']} sequence(s), places = {report['label']}",
        f"{'':26s}{'tracker':>10s}{'single image':>14s}",
        f"{'accuracy':26s}{pc(t['accuracy']):>10s}{pc(s['accuracy']):>14s}",
        f"{'accuracy after first fix':26s}{pc(t['accuracy_after_first_fix']):>10s}"
        f"{pc(s['accuracy_after_first_fix']):>14s}",
        f"{'error p50 / p95 (m)':26s}{m(t['error_m']['p50']) + ' / ' + m(t['error_m']['p95']):>10s}"
        f"{m(s['error_m']['p50']) + ' / ' + m(s['error_m']['p95']):>14s}",
        f"within {report['fix_radius_m']:g} m: {pc(t['within_fix_radius'])}; lost: {pc(t['lost'])}",
        "first fix (frames): " + (", ".join("never" if v is None else str(v) for v in fixes) or "n/a"),
        "kidnap recovery (frames): " + (", ".join("never" if v is None else str(v) for v in rec) or "no kidnaps"),
        f"tracker {m(report['latency_ms']['track_p50'])} ms per frame (p50), "
        f"embedding {m(report['latency_ms']['embed_per_frame'])} ms per frame (batched, start-up included)",
    ]
    return "\n".join(lines)


def open_frames(loc: Localizer, frames: str | Path, geometry_given: bool, skip_bad: bool = False) -> Manifest:
    """The frames' manifest (a CSV, or an image folder in name order); the frames' own
    ``camera.json`` replaces the localizer's geometry unless ``--geometry`` was given."""
    from placerec.data.camera import camera_json, resolve_geometry
    from placerec.data.manifest import read_image_folder, read_manifest

    p = Path(frames)
    if not p.exists():
        raise PlacerecError(f"{p}: no such manifest or image folder; pass the frames to track")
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


def _loc_path(loc: Localizer) -> Path | None:
    """The index directory or checkpoint a localizer answers from (an input a report must not replace)."""
    return getattr(loc, "index_dir", None) or getattr(loc, "path", None)


def evaluate_track(loc: Localizer, frames: str | Path, method: str = "filter", out_dir: str | Path | None = None,
                   geometry_given: bool = False, fix_radius: float = 0.5, overwrite: bool = False,
                   **kw: Any) -> dict[str, Any]:
    """Track the labelled sequences of ``frames`` and score them (:func:`track_report`); with
    ``out_dir`` write ``report.json``, ``frames.csv`` and ``trajectory.png`` there (a new folder, or
    an earlier report with ``overwrite``)."""
    from placerec.evaluation.evaluate import claim_report

    claim_report(out_dir, [frames, _loc_path(loc)], overwrite)
    manifest = open_frames(loc, frames, geometry_given, loc.options.skip_bad)
    if not manifest.has_xy and loc.label_kind not in manifest.columns:
        raise PlacerecError(f"{manifest.source}: evaluating a track needs the truth: x,y columns or a "
                            f"{loc.label_kind!r} column")
    results = track(loc, manifest, method, use_cache=True, **kw)
    used = odometry_source(manifest.columns) if kw.get("use_odometry", True) else "none"
    config = {"frames": str(Path(frames).resolve()), "method": method, "k": loc.k,
              "rotations": kw.get("rotations", TRACK_ROTATIONS),
              "odometry": {"robot": "robot frame", "world": "world frame (no heading)", "none": "none"}[used]
              if method == "filter" else "not used",
              "filter": asdict(kw.get("filter_cfg", FilterConfig())),
              "seqslam": asdict(kw.get("seq_cfg", SeqConfig()))}
    report = track_report(results, manifest, loc.label_kind, fix_radius, config)
    if out_dir is not None:
        write_track_report(out_dir, report, results, manifest, [frames, _loc_path(loc)], overwrite)
    else:
        report.pop("_arrays")
    return report
