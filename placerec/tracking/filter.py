"""Monte Carlo localisation over x, y, heading (``--method filter``): :class:`ParticleFilter` moved by
wheel or LiDAR odometry (or a speed prior without it), weighted by a frame's ranked candidates, with
sensor resetting for the first fix and kidnaps (Lenser and Veloso 2000); :class:`FilterConfig` holds
its settings."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from placerec.core.errors import OptionError
from placerec.data.sequences import Motion
from placerec.tracking.places import Fix, Places


@dataclass(frozen=True)
class FilterConfig:
    """Parameters of :class:`ParticleFilter`. Every setting but ``particles`` was chosen on a tuning day's drives
    of the built-in warehouse, apart from the drives they are reported on (benchmarks/tuning_days.py; its ``--part
    filter`` for ``reset``, the noises, ``lost_below``, ``radius``, ``heading_sigma`` and the ``alpha``s, one at a
    time in that order; docs/RESULTS.md §13), except ``radius``: 1 m led its tuning rows by two frames of 600 and
    claims a fix before any evidence agrees on an aliased aisle, so it stays 0.5 m.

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
            over about 5 frames ignores a few look-alike frames and reacts to a kidnap.
        seed: seed of the particles' draws.
    """

    particles: int = 1000
    sigma: float = 0.3
    floor: float = 0.1  # tuning day, with / without odometry: 99.3 / 99.3% within 0.5 m at 0.1, 98.8 / 98.7% at 0.3
    reset: float = 0.01
    odom_noise: float = 0.1
    turn_noise: float = 2.0
    speed: float = 1.5
    # tuning day: the lost flag right on 99.7% of frames at 1 m, 99.3% at 0.5 and 0.25 m; 1 m claims a fix on the
    # first frame of an aliased aisle before any image agrees with the motion (tests/test_track.py): kept at 0.5
    radius: float = 0.5
    lost_below: float = 0.2  # tuning day: the lost flag right on 99.3% of frames at 0.2, 98.9 at 0.4, 98.8 at 0.6
    heading_sigma: float = 30.0
    # tuning day: 99.7% of frames within 0.5 m at (0.2, 0.02), 99.3% at (0.1, 0.01), with odometry and without (the
    # shipped rows of the last two runs of benchmarks/tuning_days.py --part filter, docs/RESULTS.md §13)
    alpha_fast: float = 0.2
    alpha_slow: float = 0.02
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
            start = np.radians(p[:, 2])  # the motion is in the previous frame's axes (data.sequences.compose)
            fwd = mo.forward * (1 + r.normal(0, c.odom_noise, m)) + r.normal(0, 0.01, m)
            left = mo.left * (1 + r.normal(0, c.odom_noise, m)) + r.normal(0, 0.01 + 0.1 * c.odom_noise * dist, m)
            p[:, 0] += -np.sin(start) * fwd - np.cos(start) * left
            p[:, 1] += np.cos(start) * fwd - np.sin(start) * left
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
        s, c = (np.sin(hr) * ws).sum(), (np.cos(hr) * ws).sum()
        heading = float(np.degrees(np.arctan2(s, c)) % 360)
        spread = float(np.hypot(s, c) / max(mass, 1e-12))  # mean resultant length: 1 = the cluster agrees
        lab = str(self.places.labels[self.places.nearest(x, y)])
        return Fix(lab, float(x), float(y), mass, mass < self.cfg.lost_below, heading, spread)

    def step(self, cand_xy: np.ndarray, cand_w: np.ndarray, motion: Motion,
             cand_heading: np.ndarray | None = None) -> Fix:
        self.predict(motion)
        self.update(cand_xy, cand_w, cand_heading)
        return self.estimate()
