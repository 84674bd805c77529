"""Omnidirectional camera models for rendering: pixel -> viewing ray in the robot frame.

Robot frame: x to the robot's right, y forward, z up, metres. The camera sits on the robot
looking up; the top of the image is the robot's forward direction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from placerec.data.omni import CameraGeometry


@dataclass(frozen=True)
class Fisheye:
    """Upward-looking circular fisheye, equidistant model (angle from zenith = k * radius).

    235 degrees of field of view like the Kodak PixPro SP360: the image edge looks 27.5
    degrees below the horizon.
    """

    fov_deg: float = 235.0
    margin: float = 0.02  # black border around the image circle, fraction of the size

    def geometry(self, size: int) -> CameraGeometry:
        c = (size - 1) / 2.0
        return CameraGeometry(cx=c, cy=c, r_outer=size / 2.0 * (1 - self.margin), r_inner=0.0, width=size,
                              height=size, model="circle", fov_deg=self.fov_deg)

    def rays(self, size: int) -> tuple[np.ndarray, np.ndarray]:
        """``(directions [H*W, 3] float32, valid [H*W] bool)`` of every pixel."""
        g = self.geometry(size)
        du, dv, rho = _pixel_polar(size, g)
        theta = rho / g.r_outer * np.deg2rad(self.fov_deg / 2)  # from zenith
        s = np.sin(theta) / np.maximum(rho, 1e-9)
        # Looking up, image right is the robot's left and image down is backwards.
        d = np.stack([-du * s, -dv * s, np.cos(theta)], axis=1)
        return d.astype(np.float32), rho <= g.r_outer


@dataclass(frozen=True)
class Catadioptric:
    """Camera under a central hyperbolic mirror (unified projection model, mirror parameter xi).

    A viewing ray at angle alpha from the nadir images at radius proportional to
    ``sin(alpha) / (cos(alpha) + xi)``. The ring spans ``alpha_min`` (inner radius, where the
    camera's own reflection ends) to ``alpha_max`` (outer edge, above the horizon).
    """

    xi: float = 0.9
    alpha_min_deg: float = 50.0
    alpha_max_deg: float = 125.0
    margin: float = 0.02

    def _r(self, alpha: np.ndarray) -> np.ndarray:
        return np.sin(alpha) / (np.cos(alpha) + self.xi)

    def geometry(self, size: int) -> CameraGeometry:
        c = (size - 1) / 2.0
        r_out = size / 2.0 * (1 - self.margin)
        ratio = float(self._r(np.deg2rad(self.alpha_min_deg)) / self._r(np.deg2rad(self.alpha_max_deg)))
        return CameraGeometry(cx=c, cy=c, r_outer=r_out, r_inner=r_out * ratio, width=size, height=size,
                              model="catadioptric")

    def rays(self, size: int) -> tuple[np.ndarray, np.ndarray]:
        g = self.geometry(size)
        du, dv, rho = _pixel_polar(size, g)
        alphas = np.linspace(np.deg2rad(self.alpha_min_deg), np.deg2rad(self.alpha_max_deg), 2048)
        rs = self._r(alphas)
        rs = rs / rs[-1] * g.r_outer
        alpha = np.interp(rho, rs, alphas)
        s = np.sin(alpha) / np.maximum(rho, 1e-9)
        # The mirror flips the picture once more compared with the fisheye.
        d = np.stack([du * s, -dv * s, -np.cos(alpha)], axis=1)
        return d.astype(np.float32), (rho <= g.r_outer) & (rho >= g.r_inner)


def _pixel_polar(size: int, g: CameraGeometry) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    v, u = np.mgrid[0:size, 0:size].astype(np.float64)
    du = (u - g.cx).ravel()
    dv = (v - g.cy).ravel()
    return du, dv, np.hypot(du, dv)


CAMERAS = {"fisheye": Fisheye, "catadioptric": Catadioptric}
