"""A heading in every answer: the yaw between a query and the reference it matched (a visual compass).

An omnidirectional camera that turns in place sees the same scene rotated about its centre (a
circle image) or shifted sideways (an equirectangular one). So the polar image of the query is the
reference's circularly shifted by the turn between them: :func:`relative_yaw` finds the shift that
best aligns them (circular cross-correlation over azimuth of the rows of both polar images,
normalised per row, by FFT; to a tenth of a degree by a parabola through the peak), and its
normalised correlation (0..1) as the confidence.

Conventions (as the manifests' ``heading`` column and :func:`placerec.data.omni.turn_input`):
degrees counter-clockwise, 0 = +y. The yaw returned is the turn ``r`` that, applied to the query
image (``turn_input(query, geometry, r)``), makes it look like the reference; the robot's heading
is then the reference's heading minus ``r`` (:func:`heading_of`). A perspective camera has no yaw
symmetry: no heading (None).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from placerec.data.omni import CameraGeometry, read_frame

AZIMUTHS = 360  # polar bins: one per degree before sub-bin refinement
RINGS = 24  # radial bins of the polar image
SIDE = 256  # images are decoded at about this size for the compass (a compass needs no more)


@dataclass(frozen=True)
class Heading:
    """The robot's heading from one match.

    Attributes:
        heading: degrees counter-clockwise from +y in the map (the reference's heading minus the
            turn), or the turn alone where the reference has no heading (``relative``).
        confidence: normalised cross-correlation of the aligned polar images, 0..1.
        relative: True where the reference has no heading: ``heading`` is relative to it.
    """

    heading: float
    confidence: float
    relative: bool


def polar(image: np.ndarray, geometry: CameraGeometry) -> np.ndarray | None:
    """``[AZIMUTHS, RINGS]`` float32 polar image of a decoded frame (rows: azimuth, counter-clockwise on
    screen from +x; columns: radius from the inner to the outer radius), each ring normalised to zero
    mean and unit variance over the azimuths where it lies inside the frame; None for a perspective camera."""
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float32) if image.ndim == 3 else image.astype(np.float32)
    if geometry.yaw == "none":
        return None
    if geometry.yaw == "shift":  # equirectangular: columns are azimuth, rows elevation
        p = cv2.resize(grey, (AZIMUTHS, RINGS), interpolation=cv2.INTER_AREA).T  # as turn_input shifts it
        valid = np.ones_like(p, dtype=bool)
    else:
        r_in, r_out = geometry.r_inner, geometry.r_outer
        rho = np.linspace(r_in + (r_out - r_in) * 0.05, r_out * 0.98, RINGS)
        # azimuth counter-clockwise on screen: image y points down, so the angle runs against it
        theta = -np.arange(AZIMUTHS) * (2 * np.pi / AZIMUTHS)
        mx = (geometry.cx + np.cos(theta)[:, None] * rho[None]).astype(np.float32)
        my = (geometry.cy + np.sin(theta)[:, None] * rho[None]).astype(np.float32)
        h, w = grey.shape
        valid = (mx >= 0) & (mx <= w - 1) & (my >= 0) & (my <= h - 1)
        p = cv2.remap(grey, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    p = np.where(valid, p, 0.0)
    n = np.maximum(valid.sum(0), 1)
    mean = p.sum(0) / n
    sd = np.sqrt(np.maximum((np.where(valid, p - mean, 0) ** 2).sum(0) / n, 1e-6))
    return np.where(valid, (p - mean) / sd, 0.0).astype(np.float32)


def read_polar(path: str, geometry: CameraGeometry) -> np.ndarray | None:
    """:func:`polar` of an image file, decoded at about :data:`SIDE` pixels (the geometry scaled with it)."""
    img, geo = read_frame(path, geometry, SIDE)
    return polar(img, geo)


def relative_yaw(query: np.ndarray, reference: np.ndarray) -> tuple[float, float]:
    """(turn in degrees, in [0, 360), that aligns ``query`` with ``reference``; its normalised correlation 0..1)
    for two :func:`polar` images."""
    fq = np.fft.rfft(query, axis=0)
    fr = np.fft.rfft(reference, axis=0)
    corr = np.fft.irfft((fr * np.conj(fq)).sum(1), n=AZIMUTHS)  # corr[s] = sum reference[a + s] * query[a]
    norm = float(np.sqrt((query**2).sum() * (reference**2).sum())) or 1.0
    s = int(np.argmax(corr))
    y0, y1, y2 = corr[(s - 1) % AZIMUTHS], corr[s], corr[(s + 1) % AZIMUTHS]
    den = y0 - 2 * y1 + y2
    frac = 0.5 * (y0 - y2) / den if den < 0 else 0.0
    # the query's azimuth a shows what the reference shows at a + s: turning the query picture by
    # +s degrees (counter-clockwise) moves its content to a + s, as the reference has it
    turn = ((s + frac) * 360.0 / AZIMUTHS) % 360.0
    return turn, float(np.clip(y1 / norm, 0.0, 1.0))


def heading_of(ref_heading: float | None, turn: float, confidence: float) -> Heading:
    """The robot's heading: the reference's minus the turn (relative to the reference where it has none)."""
    if ref_heading is None or not np.isfinite(ref_heading):
        return Heading(float((-turn) % 360.0), confidence, True)
    return Heading(float((ref_heading - turn) % 360.0), confidence, False)


def angle_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Absolute difference of headings in degrees, wrapped to [0, 180]."""
    d = (np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)) % 360.0
    return np.minimum(d, 360.0 - d)
