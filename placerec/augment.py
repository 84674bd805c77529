"""Augmentation of omnidirectional images, each switchable (shared/DESIGN.md §3, §5).

Works on the cropped, masked image (``[S, S, 3]`` uint8, circle = frame): rotation about the
centre (yaw: the robot turning in place), lighting (brightness, gamma, ceiling lights
switched off), blur, and small centre jitter (a camera mounted slightly off).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from placerec.omni import circle_mask, rotate_about_centre


@dataclass(frozen=True)
class AugmentConfig:
    """Which augmentations run, and how strong.

    Attributes:
        rotate: uniform yaw rotation in [0, 360) degrees.
        brightness: max relative brightness change (0.25: x0.75..x1.25).
        gamma: max deviation of the gamma exponent from 1.
        lights_off: chance of darkening the brightest blobs near the centre (burnt-out lights).
        blur: chance of a Gaussian blur (sigma 0.5..1.5 px).
        center_jitter: max shift of the image centre, fraction of the radius.
    """

    rotate: bool = True
    brightness: float = 0.25
    gamma: float = 0.25
    lights_off: float = 0.3
    blur: float = 0.3
    center_jitter: float = 0.02

    @classmethod
    def none(cls) -> AugmentConfig:
        return cls(rotate=False, brightness=0.0, gamma=0.0, lights_off=0.0, blur=0.0, center_jitter=0.0)


def augment(img: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator, inner_ratio: float = 0.0
            ) -> np.ndarray:
    """One random augmentation of a cropped omnidirectional image (same shape, uint8)."""
    s = img.shape[0]
    out = img
    if cfg.center_jitter > 0:
        r = cfg.center_jitter * s / 2
        dx, dy = rng.uniform(-r, r, 2)
        m = np.array([[1, 0, dx], [0, 1, dy]], dtype=np.float32)
        out = cv2.warpAffine(out, m, (s, s), flags=cv2.INTER_LINEAR, borderValue=(0, 0, 0))
    if cfg.rotate:
        out = rotate_about_centre(out, float(rng.uniform(0, 360)))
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
    out[~circle_mask(s, round(inner_ratio, 4))] = 0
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
    mask = off[lab]
    if not mask.any():
        return img
    mask = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    out = img.copy()
    out[mask] = (out[mask] * 0.35).astype(np.uint8)
    return out
