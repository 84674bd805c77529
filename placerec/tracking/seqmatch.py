"""Sequence matching without odometry (``--method seqslam``): :class:`SequenceMatcher` sums the costs
of the last ``L`` frames along straight constant-velocity paths in the plane ending at each place
(SeqSLAM, with paths in the plane so a grid of references matches as well as a route);
:class:`SeqConfig` holds its settings."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from placerec.core.errors import OptionError
from placerec.tracking.places import Fix, Places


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
