"""Radial-patch pretext task for omnidirectional images (docs/DESIGN.md §4).

From the warehouse thesis's self-supervised initialisation: the image circle is cut into a
centre disc and N annular sectors ("radial patches"); the sectors are shuffled by rotating
each into another slot; everything else turns white; the network predicts, for each slot,
which patch sits there. Patch edges are jittered (start angle, arc length, inner and outer
radius) so the task cannot be solved from borders. No enumeration of the N! permutations is
needed: the label is N per-slot classes (or the seed's N^2 multi-hot vector).

What the image determines, and what it does not
------------------------------------------------
A sample is made from (permutation P, rotation R, jitters): the image is first rotated by R,
then output slot j shows the content of the rotated image's slot P[j]. Slot j therefore
shows the scene's angles around ``P[j] * slot - R``. The pair (P + k mod N, R + k * slot)
puts the *same* content in every slot (the jitter belongs to the output slot, so it is the
same too): the radial patches are identical for every k. Hence:

- ``labels="absolute"`` (the seed's, and the default: slot j is labelled P[j]) is **not identifiable** under a
  rotation that spans a slot or more: all N labels of a slot are equally likely given the
  ring, the best loss is ln N and the best accuracy 1/N at any budget. It is identifiable
  only when the rotation is bounded well inside half a slot (``max_rotation_deg <= slot/4``
  is enforced) *and* the data has a consistent heading. Drives along an aisle in both
  directions add the same ambiguity through the data: heading H and H + 180 look alike, so
  for even N the pairs (P, H) and (P + N/2, H + 180) give near-identical images and the
  absolute label is only known modulo N/2.
- ``labels="relative"``: slot j is labelled ``(P[j] - P[0]) mod N``, the offset of
  its patch relative to the patch in slot 0. It is unchanged by P -> P + k, so it is a
  function of the image under any rotation, uniform included. Slot 0 always carries label 0
  and no information: the loss and the accuracy use only slots 1..N-1 ("informative
  slots"). For a uniform permutation the offset of each informative slot is uniform over
  1..N-1, so chance is 1/(N-1) (loss ln(N-1)). What remains unidentifiable is what the scene
  itself does not tell apart: in a scene symmetric under a 180° turn (an aisle seen from
  below is nearly so) a patch and the one opposite it look alike, so for even N the offsets
  o and o + N/2 are only separated by the scene's asymmetries (boxes, signs, door).
- The **centre disc** is rotated by R but not shuffled, so strictly it breaks the
  (P, R) ~ (P + k, R + k * slot) identity: the two images differ inside the disc. In principle
  the disc's orientation relative to the ring reveals k, and on images whose centre has a
  clear orientation that matches the ring it does: on a colour-wheel test image (hue turning
  with the angle, centre included) absolute labels under a uniform rotation reached 0.998
  held-out accuracy through the centre; with the centre painted flat they stay at chance
  (tests/test_pretext.py). In a ceiling-up warehouse view the disc is small, separated from
  the ring by a white gap, and shows the ceiling straight above (pipes, duct, lights along the
  aisle), close to 180°-symmetric: a weak cue at best, none for k = N/2 (the issue measured
  0.256 for N = 4, chance 0.25). Absolute labels under a rotation above a quarter slot are
  therefore refused; relative labels do not depend on the centre at all.

Angles are degrees counter-clockwise on screen from the +x image axis; radii are fractions
of the image-circle radius.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch import nn
from torch.utils.data import Dataset

from placerec.core.errors import OptionError, PlacerecError
from placerec.data.omni import MAX_SIZE, CameraGeometry, crop_circle, load_cropped, normalise

LABELS = ("relative", "absolute")


def largest_rotation(n_patches: int, labels: str) -> float:
    """The largest rotation, degrees, that keeps ``labels`` identifiable (module docstring): a
    quarter slot, 90/N, for absolute labels; the full circle, 180, for relative ones."""
    return 90.0 / n_patches if labels == "absolute" and n_patches > 0 else 180.0


@dataclass(frozen=True)
class PretextParams:
    """The random draws of one sample (explicit, so a sample can be re-rendered or transformed).

    Attributes:
        perm: ``[N]`` int: slot j shows original patch (rotated image's slot) ``perm[j]``.
        rotation: degrees CCW applied to the whole image first.
        start, arc: ``[N]`` degrees: the patch shown in slot j starts ``start[j]`` into the slot
            and spans ``arc[j]``.
        r_in, r_out: ``[N]`` inner and outer radius of the patch shown in slot j (fractions).
        center_radius: radius of the centre disc (fraction).
        center_offset: (dx, dy) offset of the centre disc's centre, fractions of the radius,
            +x right, +y up on screen.
    """

    perm: np.ndarray
    rotation: float
    start: np.ndarray
    arc: np.ndarray
    r_in: np.ndarray
    r_out: np.ndarray
    center_radius: float
    center_offset: tuple[float, float]


@dataclass(frozen=True)
class PretextSample:
    """One pretext example.

    Attributes:
        image: BGR uint8 ``[S, S, 3]``: white background, centre patch, shuffled patches.
        perm: ``[N]`` int: slot j holds original patch ``perm[j]``.
        labels: ``[N]`` int: the task's label of each slot (``perm`` for absolute labels,
            ``(perm - perm[0]) mod N`` for relative ones).
        assignment: ``[N, N]`` 0/1: ``assignment[j, c] = 1`` when slot j has label c.
        multi_hot: ``[N * N]`` the seed's label vector (``assignment`` flattened row by row).
        params: the draws the sample was rendered from.
    """

    image: np.ndarray
    perm: np.ndarray
    labels: np.ndarray
    assignment: np.ndarray
    multi_hot: np.ndarray
    params: PretextParams | None = None


@dataclass(frozen=True)
class RadialPatchTask:
    """Parameters of the radial-patch task, each bounded.

    Args:
        n_patches: N, number of radial patches and slots (2..10; the seed found 4 best; default 3, which
            leaves chance on every seed at a CPU budget, docs/RESULTS.md §2e: the CLI's and the demo's).
        center_radius: (lo, hi) radius of the centre disc, fraction of the circle radius.
        center_jitter: max offset of the centre disc's centre, fraction of the circle radius.
        angle_jitter: max offset of a patch's start angle into its slot, fraction of the slot.
        arc_length: (lo, hi) angular length of a patch, fraction of the slot; with the jitter
            it must stay inside its slot (``angle_jitter + arc_length[1] <= 1``).
        ring: nominal (inner, outer) radius of the radial patches, fraction of the circle radius.
        radius_jitter: max change of each patch's inner and outer radius, fraction of the radius.
        out_size: side of the output image, pixels (224 in the seed).
        max_rotation_deg: the whole image is first rotated by a uniform angle in
            ``[-max, max]`` degrees (step 1 of the seed); 180 is a uniform rotation, 0 none. Default
            (None): the most the labels allow (:func:`largest_rotation`: a quarter slot, 30 degrees
            for 3 patches, with absolute labels; 180 with relative ones), as the command line.
        labels: ``absolute`` (default, the seed's; needs ``max_rotation_deg <= slot / 4``) or
            ``relative`` (identifiable under any rotation). See the module docstring.
    """

    n_patches: int = 3
    center_radius: tuple[float, float] = (0.12, 0.2)
    center_jitter: float = 0.03
    angle_jitter: float = 0.1
    arc_length: tuple[float, float] = (0.7, 0.85)
    ring: tuple[float, float] = (0.3, 0.92)
    radius_jitter: float = 0.05
    out_size: int = 224
    max_rotation_deg: float = None  # type: ignore[assignment]  # set in __post_init__: largest_rotation
    labels: str = "absolute"

    def __post_init__(self) -> None:
        def bad(msg: str) -> None:
            raise OptionError(f"radial patch task: {msg}")

        if self.max_rotation_deg is None:
            object.__setattr__(self, "max_rotation_deg", largest_rotation(self.n_patches, self.labels))

        if not 2 <= self.n_patches <= 10:
            bad(f"--patches (n_patches) must be 2..10, got {self.n_patches}")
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
        if not 16 <= self.out_size <= MAX_SIZE:
            bad(f"out_size (--size) must lie in [16, {MAX_SIZE}], got {self.out_size}")
        if not 0 <= self.max_rotation_deg <= 180:
            bad(f"max_rotation_deg (--max-rotation) must lie in [0, 180] (180 = uniform), got {self.max_rotation_deg}")
        if self.labels not in LABELS:
            bad(f"labels must be one of {', '.join(LABELS)}, got {self.labels!r}")
        if self.labels == "relative" and self.n_patches == 2:
            bad("relative labels with 2 patches carry no information (slot 1's offset to slot 0 is always 1); "
                "use --patches 3 or more, or --labels absolute")
        if self.labels == "absolute" and self.max_rotation_deg > largest_rotation(self.n_patches, "absolute") + 1e-9:
            bad(f"absolute labels are not identifiable when the rotation (--max-rotation "
                f"{self.max_rotation_deg:g}) exceeds a quarter slot ({self.slot_deg / 4:g} deg for "
                f"{self.n_patches} patches): turned by more, a shuffle and its shift by one slot can give "
                f"the same image; use "
                f"--labels relative, or --max-rotation {self.slot_deg / 4:g} or less")

    @property
    def slot_deg(self) -> float:
        return 360.0 / self.n_patches

    @property
    def first_informative_slot(self) -> int:
        """Slots before this one carry no information (slot 0 under relative labels)."""
        return 1 if self.labels == "relative" else 0

    @property
    def chance(self) -> float:
        """Informative-slot accuracy of the best image-blind guess (uniform permutation)."""
        return 1.0 / (self.n_patches - 1) if self.labels == "relative" else 1.0 / self.n_patches

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RadialPatchTask:
        """Inverse of ``asdict`` (lists back to tuples). Tasks stored before the ``labels`` field
        (with ``rotate``) used absolute labels that cannot be rebuilt under the new rules."""
        if "rotate" in d:
            raise PlacerecError("this radial-patch task was stored by an older placerec (rotate="
                                f"{d['rotate']}, absolute labels under a free rotation, which cannot be "
                                "learned); it cannot be rebuilt: start a new run")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})  # type: ignore[arg-type]

    def labels_of(self, perm: np.ndarray) -> np.ndarray:
        """``[N]`` labels of a permutation: ``perm`` (absolute) or ``(perm - perm[0]) mod N`` (relative)."""
        perm = np.asarray(perm, np.int64)
        if self.labels == "absolute":
            return perm.copy()
        return (perm - perm[0]) % self.n_patches

    def draw_params(self, rng: np.random.Generator) -> PretextParams:
        """Draw the permutation, the rotation and every jitter of one sample."""
        n, slot = self.n_patches, self.slot_deg
        m = self.max_rotation_deg
        rot = float(rng.uniform(0, 360)) if m >= 180 else (float(rng.uniform(-m, m)) if m > 0 else 0.0)
        rc = float(rng.uniform(*self.center_radius))
        cj = float(rng.uniform(0, self.center_jitter))
        cphi = float(rng.uniform(0, 2 * np.pi))
        start = rng.uniform(0, self.angle_jitter, n) * slot
        arc = rng.uniform(*self.arc_length, n) * slot
        r_in = np.clip(self.ring[0] + rng.uniform(-self.radius_jitter, self.radius_jitter, n), 0, 1)
        r_out = np.clip(self.ring[1] + rng.uniform(-self.radius_jitter, self.radius_jitter, n), 0, 1)
        perm = rng.permutation(n).astype(np.int64)
        return PretextParams(perm, rot, start, arc, r_in, r_out, rc, (cj * np.cos(cphi), cj * np.sin(cphi)))

    def sample(self, image: np.ndarray, geometry: CameraGeometry, rng: np.random.Generator) -> PretextSample:
        """Make one pretext example from a camera frame (BGR uint8) and its geometry."""
        crop = crop_circle(image, geometry, self.out_size)
        return self.sample_cropped(crop, rng)

    def sample_cropped(self, crop: np.ndarray, rng: np.random.Generator) -> PretextSample:
        """As :meth:`sample`, for an image already cropped to the circle (``[S, S, 3]``, circle = frame)."""
        return self.render(crop, self.draw_params(rng))

    def render(self, crop: np.ndarray, params: PretextParams) -> PretextSample:
        """The sample of ``crop`` (``[S, S, 3]``, circle = frame) for explicit draws ``params``."""
        n, s = self.n_patches, self.out_size
        if crop.shape[:2] != (s, s):
            crop = cv2.resize(crop, (s, s), interpolation=cv2.INTER_AREA)
        rad, ang = _polar_grid(s)
        slot = self.slot_deg
        perm = np.asarray(params.perm, np.int64)
        if sorted(perm.tolist()) != list(range(n)):
            raise PlacerecError(f"radial patch task: perm must be a permutation of 0..{n - 1}, got {perm.tolist()}")
        start, arc = np.asarray(params.start), np.asarray(params.arc)
        r_in, r_out = np.asarray(params.r_in), np.asarray(params.r_out)

        # Output slot j shows patch perm[j] (jittered by slot j's draws), rotated from slot perm[j] into slot j.
        j = np.minimum((ang // slot).astype(np.int64), n - 1)
        p = perm[j]
        within = ang - j * slot
        in_patch = (within >= start[j]) & (within < start[j] + arc[j]) & (rad >= r_in[j]) & (rad < r_out[j])
        c = (s - 1) / 2.0
        half = s / 2.0
        ox, oy = c + params.center_offset[0] * half, c - params.center_offset[1] * half
        yy, xx = _pixel_grid(s)
        in_centre = np.hypot(xx - ox, yy - oy) < params.center_radius * half
        # source angle (CCW on screen) = output angle - shuffle shift - global rotation; reduced
        # mod 360 first so that equal angles give bit-identical maps
        shift = np.mod(np.where(in_patch, (j - p) * slot, 0.0) + params.rotation, 360.0)
        t = np.deg2rad(shift)
        dx, dy = xx - c, yy - c
        # rotating a point by -t counter-clockwise on screen (y axis points down)
        map_x = (c + dx * np.cos(t) - dy * np.sin(t)).astype(np.float32)
        map_y = (c + dx * np.sin(t) + dy * np.cos(t)).astype(np.float32)
        src = cv2.remap(crop, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        out = np.full_like(crop, 255)
        keep = (in_patch | in_centre)[..., None]
        out = np.where(keep, src, out)
        labels = self.labels_of(perm)
        assignment = np.zeros((n, n), np.float32)
        assignment[np.arange(n), labels] = 1.0
        return PretextSample(out, perm, labels, assignment, assignment.reshape(-1).copy(), params)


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
    """Fresh pretext samples from unlabelled images: items ``(image [3, S, S], labels [N])``.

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
        return x, torch.from_numpy(smp.labels)


def pretext_loss(logits: torch.Tensor, labels: torch.Tensor, kind: str = "ce", first_slot: int = 0) -> torch.Tensor:
    """Per-slot cross-entropy (``ce``) or the seed's BCE on the N^2 multi-hot vector (``bce``).

    Args:
        logits: ``[B, N, N]`` (slot, class).
        labels: ``[B, N]`` int, the task's labels.
        first_slot: slots before it are left out (1 under relative labels: slot 0 is always 0;
            use ``task.first_informative_slot``).
    """
    check_loss(kind)
    n = logits.shape[1]
    logits, labels = logits[:, first_slot:], labels[:, first_slot:]
    if kind == "ce":
        return nn.functional.cross_entropy(logits.reshape(-1, n), labels.reshape(-1))
    target = nn.functional.one_hot(labels, n).float()
    return nn.functional.binary_cross_entropy_with_logits(logits, target)


LOSSES = ("ce", "bce")


def check_loss(kind: str) -> None:
    """Refuse an unknown pretext loss name (``--loss``) before any work is done."""
    if kind not in LOSSES:
        raise OptionError(f"unknown pretext loss {kind!r}; use {' or '.join(LOSSES)}")


def slot_accuracy(logits: torch.Tensor, labels: torch.Tensor, first_slot: int = 0) -> float:
    """Share of slots from ``first_slot`` on whose label is predicted right; with
    ``task.first_informative_slot`` this is the informative-slot accuracy (chance ``task.chance``)."""
    return float((logits[:, first_slot:].argmax(-1) == labels[:, first_slot:]).float().mean())


def stayed_at_chance(history: list[dict[str, float]], task: RadialPatchTask, samples: int,
                     init: str = "random") -> str | None:
    """A sentence when the last epoch's slot accuracy on the held-out images (``val_slot_acc``; the
    training accuracy on fresh samples in runs without them) is within 3 binomial standard deviations
    of chance (``samples``: the images it was measured on): the pretext taught the network nothing (the
    demo's setting does so for about one seed in three; docs/RESULTS.md §2e), yet moved its weights
    away from the random init (a frozen probe of such a run retrieved worse than the untrained network,
    docs/RESULTS.md §0)."""
    if not history:
        return None
    key = "val_slot_acc" if "val_slot_acc" in history[-1] else "train_slot_acc"
    if key not in history[-1]:
        return None
    acc = float(history[-1][key])
    slots = samples * (task.n_patches - task.first_informative_slot)
    margin = 3.0 * float(np.sqrt(task.chance * (1.0 - task.chance) / max(slots, 1)))
    if acc > task.chance + margin:
        return None
    hint = (" (absolute labels need images with a consistent heading: --labels relative for images at any heading)"
            if task.labels == "absolute" else "")
    fewest = 3 if task.labels == "relative" else 2  # relative labels with 2 patches carry nothing
    fewer = ", with fewer --patches" if task.n_patches > fewest else ""
    if init == "random":
        what, other = ("it learned nothing, yet its weights have left their random init (frozen, such a run "
                       "retrieved worse than an untrained network: docs/RESULTS.md §0)"), ", or from --init imagenet"
    else:
        what, other = f"it learned nothing beyond its init ({init})", ""
    where = "held-out" if key == "val_slot_acc" else "training"
    few = (f", or pretrain on more images (the accuracy counts {slots} slot(s): within {margin:.3f} of chance is "
           "noise)") if margin > 0.1 else ""
    return (f"the pretext is not above chance beyond noise (last epoch's {where} slot accuracy {acc:.3f}, chance "
            f"{task.chance:.3f}, 3 standard deviations {margin:.3f}): {what}; "
            f"train longer (--epochs){fewer}{other}{hint}{few}")


def checkpoint_at_chance(meta: dict[str, Any]) -> str | None:
    """:func:`stayed_at_chance` for a pretext checkpoint's ``meta`` (None where it learned, or where
    the meta predates the fields it needs)."""
    try:
        task = RadialPatchTask(**meta["task"])
        held = int(meta.get("held_out_images") or 0)
        samples = held or int(meta["images"]) * int(meta.get("samples_per_image", 1))
    except (KeyError, TypeError, ValueError):
        return None
    return stayed_at_chance(list(meta.get("history") or []), task, samples, str(meta.get("init", "random")))
