"""Augmentation of omnidirectional images, each switchable (docs/DESIGN.md §3, §5).

Works on the cropped, masked image (``[S, S, 3]`` uint8, circle = frame): rotation about the
centre (yaw: the robot turning in place), lighting (brightness, gamma, ceiling lights
switched off), blur, and small centre jitter (a camera mounted slightly off).

How much yaw to add is a property of the data, so by default it is measured
(:func:`yaw_from_headings`): the spread of headings among the images of one place. A robot that
always passes a place with the same heading gains nothing from invariance to a turn it never
makes, and pays for it: on the built-in aisle (headings within 2 degrees) a full-circle yaw
augmentation held a 72-cell classifier at 5% accuracy after 6 epochs, against 79% without
(docs/RESULTS.md §2d). Images of a place taken facing many ways get the full circle.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from placerec.core.errors import OptionError
from placerec.data.omni import CameraGeometry, circle_mask, input_mask, turn_input


@dataclass(frozen=True)
class AugmentConfig:
    """Which augmentations run, and how strong.

    Attributes:
        max_yaw_deg: yaw rotation uniform in ``[-max, max]`` degrees (180: the full circle, 0: none);
            None (default): measured from the training data by :func:`yaw_from_headings` when
            training starts (180 where the manifest has no headings).
        brightness: max relative brightness change (0.25: x0.75..x1.25).
        gamma: max deviation of the gamma exponent from 1.
        lights_off: chance of darkening the brightest blobs near the centre (burnt-out lights).
        blur: chance of a Gaussian blur (sigma 0.5..1.5 px).
        center_jitter: max shift of the image centre, fraction of the radius.
    """

    max_yaw_deg: float | None = None
    brightness: float = 0.25
    gamma: float = 0.25
    lights_off: float = 0.3
    blur: float = 0.3
    center_jitter: float = 0.02

    def __post_init__(self) -> None:
        if self.max_yaw_deg is not None and not 0 <= self.max_yaw_deg <= 180:
            raise OptionError(f"--max-yaw must lie in [0, 180] degrees, got {self.max_yaw_deg}")

    @classmethod
    def none(cls) -> AugmentConfig:
        return cls(max_yaw_deg=0.0, brightness=0.0, gamma=0.0, lights_off=0.0, blur=0.0, center_jitter=0.0)


def augment(img: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator, inner_ratio: float = 0.0,
            geometry: CameraGeometry | None = None) -> np.ndarray:
    """One random augmentation of a network input (same shape, uint8). ``geometry``: the camera's,
    for its yaw (:func:`placerec.data.omni.turn_input`: none for a perspective camera) and mask (default:
    a circle with ``inner_ratio``)."""
    s = img.shape[0]
    if geometry is None:  # the circle the input was cut to
        geometry = CameraGeometry(cx=(s - 1) / 2, cy=(s - 1) / 2, r_outer=s / 2, r_inner=inner_ratio * s / 2)
    out = img
    if cfg.center_jitter > 0:
        r = cfg.center_jitter * s / 2
        dx, dy = rng.uniform(-r, r, 2)
        m = np.array([[1, 0, dx], [0, 1, dy]], dtype=np.float32)
        out = cv2.warpAffine(out, m, (s, s), flags=cv2.INTER_LINEAR, borderValue=(0, 0, 0))
    yaw = 180.0 if cfg.max_yaw_deg is None else cfg.max_yaw_deg
    if yaw > 0:
        out = turn_input(out, geometry, float(rng.uniform(-yaw, yaw)))
    if cfg.lights_off > 0 and rng.random() < cfg.lights_off:
        out = _lights_off(out, rng)
    if cfg.brightness > 0 or cfg.gamma > 0:
        b = 1 + rng.uniform(-cfg.brightness, cfg.brightness)
        g = 1 + rng.uniform(-cfg.gamma, cfg.gamma)
        lut = np.clip(255 * ((np.arange(256) / 255.0) ** g) * b, 0, 255).astype(np.uint8)
        out = cv2.LUT(out, lut)
    if cfg.blur > 0 and rng.random() < cfg.blur:
        out = cv2.GaussianBlur(out, (0, 0), float(rng.uniform(0.5, 1.5)))
    if out is img:
        out = img.copy()
    mask = input_mask(geometry, s)
    if mask is not None:
        out[~mask] = 0
    return out


def _lights_off(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Darken some of the bright blobs (lights) in the central half of the image."""
    s = img.shape[0]
    grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    bright = (grey > 220).astype(np.uint8)
    bright[~circle_mask(s, 0.0, 0.6)] = 0
    n, lab = cv2.connectedComponents(bright)
    if n <= 1:
        return img
    off = rng.random(n) < 0.5
    off[0] = False
    mask = off[np.asarray(lab)]
    if not mask.any():
        return img
    mask = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    out = img.copy()
    out[mask] = (out[mask] * 0.35).astype(np.uint8)
    return out


YAW_MARGIN_DEG = 5.0  # added to the measured spread: headings are noisy, and a little yaw costs little


def yaw_from_headings(headings: np.ndarray, places: np.ndarray, max_per_place: int = 200) -> float | None:
    """The yaw augmentation a data set needs, from the ``heading`` of its training images (degrees).

    A query is matched to references of its own place, so the rotation to cover is the heading
    difference between two images of one place: the 95th percentile of the circular pairwise
    differences within each place (up to ``max_per_place`` images each), plus
    :data:`YAW_MARGIN_DEG`, clipped to [YAW_MARGIN_DEG, 180]. A place seen facing both ways (or any
    way) gets the full circle. None when no image has a heading (nothing to measure).
    """
    ok = np.isfinite(headings)
    if not ok.any():
        return None
    rng = np.random.default_rng(0)
    diffs = []
    for lab in np.unique(places[ok]):
        h = headings[ok][places[ok] == lab]
        if len(h) > max_per_place:
            h = rng.choice(h, max_per_place, replace=False)
        d = np.abs((h[:, None] - h[None, :] + 180.0) % 360.0 - 180.0)
        diffs.append(d[np.triu_indices(len(h), 1)])
    pairs = np.concatenate(diffs)
    if pairs.size == 0:  # one image per place: nothing to compare
        return None
    spread = float(np.percentile(pairs, 95))
    return float(np.clip(spread + YAW_MARGIN_DEG, YAW_MARGIN_DEG, 180.0))
