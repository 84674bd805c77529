"""Radial-patch pretext task for omnidirectional images (shared/DESIGN.md §4).

From the warehouse thesis's self-supervised initialisation: the image circle is cut into a
centre disc and N annular sectors ("radial patches"); the sectors are shuffled by rotating
each into another slot; everything else turns white; the network predicts, for each slot,
which patch sits there. Patch edges are jittered (start angle, arc length, inner and outer
radius) so the task cannot be solved from borders. No enumeration of the N! permutations is
needed: the label is N per-slot classes (or the seed's N^2 multi-hot vector).

Angles are degrees counter-clockwise on screen from the +x image axis; radii are fractions
of the image-circle radius.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn
from torch.utils.data import Dataset

from placerec.errors import PlacerecError
from placerec.omni import CameraGeometry, crop_circle, load_cropped, normalise


@dataclass(frozen=True)
class PretextSample:
    """One pretext example.

    Attributes:
        image: BGR uint8 ``[S, S, 3]``: white background, centre patch, shuffled patches.
        perm: ``[N]`` int: slot j holds original patch ``perm[j]``.
        assignment: ``[N, N]`` 0/1: ``assignment[j, p] = 1`` when slot j holds patch p.
        multi_hot: ``[N * N]`` the seed's label vector (``assignment`` flattened row by row).
    """

    image: np.ndarray
    perm: np.ndarray
    assignment: np.ndarray
    multi_hot: np.ndarray


@dataclass(frozen=True)
class RadialPatchTask:
    """Parameters of the radial-patch task, each bounded.

    Args:
        n_patches: N, number of radial patches and slots (2..10; the seed found 4 best).
        center_radius: (lo, hi) radius of the centre disc, fraction of the circle radius.
        center_jitter: max offset of the centre disc's centre, fraction of the circle radius.
        angle_jitter: max offset of a patch's start angle into its slot, fraction of the slot.
        arc_length: (lo, hi) angular length of a patch, fraction of the slot; with the jitter
            it must stay inside its slot (``angle_jitter + arc_length[1] <= 1``).
        ring: nominal (inner, outer) radius of the radial patches, fraction of the circle radius.
        radius_jitter: max change of each patch's inner and outer radius, fraction of the radius.
        out_size: side of the output image, pixels (224 in the seed).
        rotate: apply a random rotation about the centre first (step 1 of the seed).
    """

    n_patches: int = 4
    center_radius: tuple[float, float] = (0.12, 0.2)
    center_jitter: float = 0.03
    angle_jitter: float = 0.1
    arc_length: tuple[float, float] = (0.7, 0.85)
    ring: tuple[float, float] = (0.3, 0.92)
    radius_jitter: float = 0.05
    out_size: int = 224
    rotate: bool = True

    def __post_init__(self) -> None:
        def bad(msg: str) -> None:
            raise PlacerecError(f"radial patch task: {msg}")

        if not 2 <= self.n_patches <= 10:
            bad(f"n_patches must be 2..10, got {self.n_patches}")
        lo, hi = self.center_radius
        if not 0 < lo <= hi < 1:
            bad(f"center_radius must satisfy 0 < lo <= hi < 1, got {self.center_radius}")
        a0, a1 = self.arc_length
        if not 0 < a0 <= a1 <= 1:
            bad(f"arc_length must satisfy 0 < lo <= hi <= 1 (a fraction of the slot), got {self.arc_length}")
        if not 0 <= self.angle_jitter < 1:
            bad(f"angle_jitter must lie in [0, 1), got {self.angle_jitter}")
        if self.angle_jitter + a1 > 1 + 1e-9:
            bad(f"angle_jitter + arc_length hi = {self.angle_jitter + a1:.2f} > 1: a patch would leave its slot")
        r0, r1 = self.ring
        if not 0 <= r0 < r1 <= 1:
            bad(f"ring must satisfy 0 <= inner < outer <= 1, got {self.ring}")
        if not 0 <= self.radius_jitter < (r1 - r0) / 2:
            bad(f"radius_jitter must lie in [0, (outer - inner) / 2), got {self.radius_jitter}")
        if not 0 <= self.center_jitter < 0.5:
            bad(f"center_jitter must lie in [0, 0.5), got {self.center_jitter}")
        if hi + self.center_jitter > r0 - self.radius_jitter:
            bad("the centre disc (center_radius hi + center_jitter) reaches into the radial patches "
                "(ring inner - radius_jitter); shrink it or move the ring out")
        if self.out_size < 16:
            bad(f"out_size must be >= 16, got {self.out_size}")

    @property
    def slot_deg(self) -> float:
        return 360.0 / self.n_patches

    def sample(self, image: np.ndarray, geometry: CameraGeometry, rng: np.random.Generator) -> PretextSample:
        """Make one pretext example from a camera frame (BGR uint8) and its geometry."""
        crop = crop_circle(image, geometry, self.out_size)
        return self.sample_cropped(crop, rng)

    def sample_cropped(self, crop: np.ndarray, rng: np.random.Generator) -> PretextSample:
        """As :meth:`sample`, for an image already cropped to the circle (``[S, S, 3]``, circle = frame)."""
        n, s = self.n_patches, self.out_size
        if crop.shape[:2] != (s, s):
            crop = cv2.resize(crop, (s, s), interpolation=cv2.INTER_AREA)
        rad, ang = _polar_grid(s)
        slot = self.slot_deg
        rot = float(rng.uniform(0, 360)) if self.rotate else 0.0
        rc = float(rng.uniform(*self.center_radius))
        cj = float(rng.uniform(0, self.center_jitter))
        cphi = float(rng.uniform(0, 2 * np.pi))
        start = rng.uniform(0, self.angle_jitter, n) * slot
        arc = rng.uniform(*self.arc_length, n) * slot
        r_in = np.clip(self.ring[0] + rng.uniform(-self.radius_jitter, self.radius_jitter, n), 0, 1)
        r_out = np.clip(self.ring[1] + rng.uniform(-self.radius_jitter, self.radius_jitter, n), 0, 1)
        perm = rng.permutation(n)

        # Output slot j shows patch perm[j], rotated from slot perm[j] into slot j.
        j = np.minimum((ang // slot).astype(np.int64), n - 1)
        p = perm[j]
        within = ang - j * slot
        in_patch = (within >= start[p]) & (within < start[p] + arc[p]) & (rad >= r_in[p]) & (rad < r_out[p])
        c = (s - 1) / 2.0
        half = s / 2.0
        ox, oy = c + cj * half * np.cos(cphi), c - cj * half * np.sin(cphi)
        yy, xx = _pixel_grid(s)
        in_centre = np.hypot(xx - ox, yy - oy) < rc * half
        # source angle (CCW on screen) = output angle - shuffle shift - global rotation
        shift = np.where(in_patch, (j - p) * slot, 0.0) + rot
        t = np.deg2rad(shift)
        dx, dy = xx - c, yy - c
        # rotating a point by -t counter-clockwise on screen (y axis points down)
        map_x = (c + dx * np.cos(t) - dy * np.sin(t)).astype(np.float32)
        map_y = (c + dx * np.sin(t) + dy * np.cos(t)).astype(np.float32)
        src = cv2.remap(crop, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        out = np.full_like(crop, 255)
        keep = (in_patch | in_centre)[..., None]
        out = np.where(keep, src, out)
        assignment = np.zeros((n, n), np.float32)
        assignment[np.arange(n), perm] = 1.0
        return PretextSample(out, perm.astype(np.int64), assignment, assignment.reshape(-1).copy())


@functools.lru_cache(maxsize=8)
def _pixel_grid(s: int) -> tuple[np.ndarray, np.ndarray]:
    yy, xx = np.mgrid[0:s, 0:s].astype(np.float64)
    yy.setflags(write=False)
    xx.setflags(write=False)
    return yy, xx


@functools.lru_cache(maxsize=8)
def _polar_grid(s: int) -> tuple[np.ndarray, np.ndarray]:
    """Radius (fraction of s/2) and angle (degrees CCW on screen, [0, 360)) of each pixel; cached."""
    yy, xx = _pixel_grid(s)
    c = (s - 1) / 2.0
    rad = np.hypot(xx - c, yy - c) / (s / 2.0)
    ang = np.degrees(np.arctan2(-(yy - c), xx - c)) % 360.0
    rad.setflags(write=False)
    ang.setflags(write=False)
    return rad, ang


class PretextDataset(Dataset):
    """Fresh pretext samples from unlabelled images.

    Item i of epoch e is drawn with ``np.random.default_rng([seed, e, i])``, so samples are
    new every epoch yet identical for any number of DataLoader workers and on resume.

    Args:
        samples_per_image: samples per image per epoch (the seed used 2).
        fixed: draw the same samples every epoch (a fixed pretext set, as the seed's
            2 samples per image), instead of fresh ones.
    """

    def __init__(self, files: list[Path], geometry: CameraGeometry, task: RadialPatchTask,
                 mean: tuple[float, ...], std: tuple[float, ...], samples_per_image: int = 1, seed: int = 0,
                 fixed: bool = False) -> None:
        self.files = list(files)
        self.geometry = geometry
        self.task = task
        self.mean, self.std = mean, std
        self.k = samples_per_image
        self.seed = seed
        self.fixed = fixed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.files) * self.k

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        crop = load_cropped(self.files[i // self.k], self.geometry, self.task.out_size)
        rng = np.random.default_rng([self.seed, 0 if self.fixed else self.epoch, i])
        smp = self.task.sample_cropped(crop, rng)
        x = torch.from_numpy(normalise(smp.image, self.mean, self.std))
        return x, torch.from_numpy(smp.perm)


class PretextHead(nn.Module):
    """Backbone feature map ``[B, C, h, w]`` -> slot logits ``[B, N, N]`` (slot j: which patch is here).

    The map is pooled to a ``grid x grid`` layout and flattened, not globally averaged: the
    answer depends on where each patch sits, which a global average would erase.
    """

    def __init__(self, in_features: int, n_patches: int, hidden: int = 512, grid: int = 3) -> None:
        super().__init__()
        self.n = n_patches
        self.pool = nn.AdaptiveAvgPool2d(grid)
        self.net = nn.Sequential(nn.Flatten(), nn.Linear(in_features * grid * grid, hidden), nn.ReLU(inplace=True),
                                 nn.Dropout(0.1), nn.Linear(hidden, n_patches * n_patches))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(self.pool(x)).view(-1, self.n, self.n)


def pretext_loss(logits: torch.Tensor, perm: torch.Tensor, kind: str = "ce") -> torch.Tensor:
    """Per-slot cross-entropy (``ce``) or the seed's BCE on the N^2 multi-hot vector (``bce``)."""
    n = logits.shape[1]
    if kind == "ce":
        return nn.functional.cross_entropy(logits.reshape(-1, n), perm.reshape(-1))
    if kind == "bce":
        target = nn.functional.one_hot(perm, n).float()
        return nn.functional.binary_cross_entropy_with_logits(logits, target)
    raise PlacerecError(f"unknown pretext loss {kind!r}; use ce or bce")


def slot_accuracy(logits: torch.Tensor, perm: torch.Tensor) -> float:
    """Share of slots whose patch is predicted right (chance: 1/N)."""
    return float((logits.argmax(-1) == perm).float().mean())
