"""Omnidirectional image geometry and preprocessing (docs/DESIGN.md §3).

Image coordinates are pixels with the origin at the top-left corner, x to the right and y
down. Angles are degrees, positive counter-clockwise on screen (OpenCV's convention).
"""

from __future__ import annotations

import functools
import json
import time
import warnings
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from placerec.errors import OptionError, PlacerecError


@dataclass(frozen=True)
class CameraGeometry:
    """Where the image circle lies in a frame.

    Attributes:
        cx, cy: centre of the mirror or lens circle, pixels.
        r_outer: radius of the circle's edge, pixels (nothing outside it is scene).
        r_inner: radius of the camera's own reflection or the robot body, pixels (0: none).
        width, height: frame size the numbers refer to, pixels.
        model: ``fisheye``, ``catadioptric`` or ``unknown``.
        fov_deg: field of view of a fisheye lens, degrees (informational).
    """

    cx: float
    cy: float
    r_outer: float
    r_inner: float = 0.0
    width: int = 0
    height: int = 0
    model: str = "unknown"
    fov_deg: float | None = None

    def __post_init__(self) -> None:
        vals = (self.cx, self.cy, self.r_outer, self.r_inner)
        if not all(np.isfinite(v) for v in vals):
            raise PlacerecError(f"camera geometry has a non-finite value: {self}")
        if self.r_outer <= 0:
            raise PlacerecError(f"camera geometry: outer radius must be > 0, got {self.r_outer}")
        if not 0 <= self.r_inner < self.r_outer:
            raise PlacerecError(
                f"camera geometry: inner radius {self.r_inner} must lie in [0, outer radius {self.r_outer})"
            )

    def scaled(self, factor: float) -> CameraGeometry:
        """The same geometry for a frame resized by ``factor`` (0.5: half size)."""
        return replace(
            self,
            cx=(self.cx + 0.5) * factor - 0.5,
            cy=(self.cy + 0.5) * factor - 0.5,
            r_outer=self.r_outer * factor,
            r_inner=self.r_inner * factor,
            width=int(round(self.width * factor)),
            height=int(round(self.height * factor)),
        )

    def to_dict(self) -> dict[str, object]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, object]) -> CameraGeometry:
        keys = {"cx", "cy", "r_outer", "r_inner", "width", "height", "model", "fov_deg"}
        return cls(**{k: v for k, v in d.items() if k in keys})  # type: ignore[arg-type]

    @classmethod
    def parse(cls, spec: str) -> CameraGeometry:
        """``"cx,cy,r_outer[,r_inner]"`` in pixels."""
        try:
            vals = [float(v) for v in spec.split(",")]
        except ValueError:
            vals = []
        if len(vals) not in (3, 4) or not all(np.isfinite(vals)):
            raise OptionError(f"bad --geometry {spec!r}: expected cx,cy,r_outer[,r_inner], finite numbers in pixels")
        try:
            return cls(cx=vals[0], cy=vals[1], r_outer=vals[2], r_inner=vals[3] if len(vals) == 4 else 0.0)
        except PlacerecError as e:
            raise OptionError(f"bad --geometry {spec!r}: {str(e).split(': ', 1)[-1]}") from None


def load_camera_json(path: str | Path) -> CameraGeometry:
    """Read a ``camera.json`` (as written by ``placerec synth``)."""
    path = Path(path)
    try:
        return CameraGeometry.from_dict(json.loads(path.read_text()))
    except (OSError, ValueError, TypeError) as e:
        raise PlacerecError(f"{path}: not a valid camera.json ({e}); rewrite it or pass --geometry") from None


# ----------------------------------------------------------------------------- loading


def read_image(path: str | Path, reduce: int = 1) -> np.ndarray:
    """Decode an image file to BGR uint8 ``[H, W, 3]``.

    Args:
        reduce: 1, 2, 4 or 8: decode at 1/reduce resolution (fast for JPEG, see
            ``cv2.IMREAD_REDUCED_COLOR_*``).

    Raises:
        PlacerecError: the file is missing, truncated or not an image.
    """
    flags = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
             8: cv2.IMREAD_REDUCED_COLOR_8}[reduce]
    path = Path(path)
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as e:
        raise PlacerecError(f"{path}: cannot read image ({e.strerror}); check the file exists") from None
    img = cv2.imdecode(data, flags) if data.size else None
    if img is None:
        raise PlacerecError(f"{path}: not a readable image (corrupt or truncated?); replace or remove it")
    if _truncated_jpeg(data):
        raise PlacerecError(f"{path}: JPEG is truncated (no end marker); re-copy or remove the file")
    return img


def _truncated_jpeg(data: np.ndarray) -> bool:
    if data.size < 4 or not (data[0] == 0xFF and data[1] == 0xD8):
        return False
    tail = data[-64:].tobytes()
    return b"\xff\xd9" not in tail


def reduce_factor(geometry: CameraGeometry, out_size: int) -> int:
    """Largest JPEG decode reduction (1, 2, 4, 8) keeping the image circle at least 1.5x the output."""
    f = 1
    while f < 8 and 2 * geometry.r_outer / (2 * f) >= 1.5 * out_size:
        f *= 2
    return f


# ----------------------------------------------------------------------------- geometry detection


def detect_geometry(image: np.ndarray, model: str = "unknown") -> CameraGeometry:
    """Find the image circle (centre, outer radius) and the camera reflection (inner radius).

    The outer circle is the strongest circle of the Hough transform on a 480 px copy, then
    refined by a least-squares fit to edge points near it; the inner radius is the strongest
    concentric edge inside 0.6 x the outer radius, kept only when the centre is dark (a
    catadioptric camera's own reflection); otherwise 0.

    Args:
        image: BGR or grey ``[H, W(, 3)]`` uint8.
    """
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    h, w = grey.shape
    s = 480.0 / max(h, w)
    small = cv2.resize(grey, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (5, 5), 1.5)
    hh, ww = small.shape
    circles = cv2.HoughCircles(
        small, cv2.HOUGH_GRADIENT, dp=1, minDist=5, param1=100, param2=30,
        minRadius=int(0.2 * min(hh, ww)), maxRadius=int(0.75 * max(hh, ww)),
    )
    candidates = [] if circles is None else [
        _refine_circle(small, float(c[0]), float(c[1]), float(c[2])) for c in circles[0][:12]]
    candidates += _silhouette_circles(small)
    if not candidates:
        raise PlacerecError("could not find the image circle; pass the geometry explicitly (--geometry cx,cy,r)")
    cx, cy, r = max(candidates, key=lambda c: _rim_contrast(small, *c))
    r_in = _inner_radius(small, cx, cy, r)
    return CameraGeometry(
        cx=(cx + 0.5) / s - 0.5, cy=(cy + 0.5) / s - 0.5, r_outer=r / s, r_inner=r_in / s,
        width=w, height=h, model=model,
    )


def _silhouette_circles(small: np.ndarray) -> list[tuple[float, float, float]]:
    """Circles enclosing the not-black part of the frame (cameras that record black outside the circle)."""
    out = []
    for thr in (8, 20):
        mask = (small > thr).astype(np.uint8)
        n, lab, stats, _ = cv2.connectedComponentsWithStats(mask)
        if n < 2:
            continue
        big = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        if stats[big, cv2.CC_STAT_AREA] < 0.05 * mask.size:
            continue
        pts = cv2.findNonZero((lab == big).astype(np.uint8))
        (cx, cy), r = cv2.minEnclosingCircle(pts)
        out.append((float(cx), float(cy), float(r)))
    return out


def _rim_contrast(small: np.ndarray, cx: float, cy: float, r: float, delta: float = 0.05) -> float:
    """How much brighter the image is just inside the circle than just outside it, along the rim
    (points outside the frame are skipped): the image circle is bright inside, dark outside."""
    theta = np.linspace(0, 2 * np.pi, 240, endpoint=False)
    h, w = small.shape
    vals = []
    for rr in (r * (1 - delta), r * (1 + delta)):
        x, y = cx + rr * np.cos(theta), cy + rr * np.sin(theta)
        ok = (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
        v = np.full(theta.shape, np.nan)
        v[ok] = small[np.round(y[ok]).astype(int), np.round(x[ok]).astype(int)]
        vals.append(v)
    diff = vals[0] - vals[1]
    ok = np.isfinite(diff)
    if ok.sum() < 0.3 * len(theta):
        return -np.inf
    return float(np.clip(diff[ok], 0, 60).mean() * np.sqrt(ok.mean()))


def _refine_circle(small: np.ndarray, cx: float, cy: float, r: float) -> tuple[float, float, float]:
    edges = cv2.Canny(small, 50, 120)
    ys, xs = np.nonzero(edges)
    for tol in (0.06, 0.03):
        d = np.hypot(xs - cx, ys - cy)
        m = np.abs(d - r) < tol * r
        if m.sum() < 30:
            break
        px, py = xs[m].astype(np.float64), ys[m].astype(np.float64)
        a = np.c_[2 * px, 2 * py, np.ones_like(px)]
        sol, *_ = np.linalg.lstsq(a, px**2 + py**2, rcond=None)
        ncx, ncy = sol[0], sol[1]
        nr = float(np.sqrt(sol[2] + ncx**2 + ncy**2))
        if np.hypot(ncx - cx, ncy - cy) > 0.1 * r or abs(nr - r) > 0.1 * r:
            break
        cx, cy, r = float(ncx), float(ncy), nr
    return cx, cy, r


def _radial_profile(small: np.ndarray, cx: float, cy: float, r: float, n: int = 64) -> np.ndarray:
    radii = np.linspace(0, r, n)
    theta = np.linspace(0, 2 * np.pi, 180, endpoint=False)
    xs = (cx + radii[:, None] * np.cos(theta)[None]).astype(np.float32)
    ys = (cy + radii[:, None] * np.sin(theta)[None]).astype(np.float32)
    vals = cv2.remap(small.astype(np.float32), xs, ys, cv2.INTER_LINEAR, borderValue=np.nan)
    with warnings.catch_warnings():  # radii wholly outside a thin frame are NaN, and say so
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmedian(vals, axis=1)


def _inner_radius(small: np.ndarray, cx: float, cy: float, r: float) -> float:
    prof = _radial_profile(small, cx, cy, r)
    n = len(prof)
    centre = np.nanmean(prof[: n // 10])
    ring = np.nanmedian(prof[int(0.6 * n): int(0.9 * n)])
    if not (centre < 0.6 * ring):
        return 0.0
    grad = np.abs(np.diff(prof))
    lo, hi = int(0.1 * n), int(0.6 * n)
    k = lo + int(np.nanargmax(grad[lo:hi]))
    return float((k + 1) / (n - 1) * r)


# ----------------------------------------------------------------------------- preprocessing


@functools.lru_cache(maxsize=32)
def circle_mask(size: int, inner_ratio: float, outer_ratio: float = 1.0) -> np.ndarray:
    """Boolean ``[size, size]`` mask of the annulus between inner and outer radius.

    Radii are fractions of ``size / 2``; computed once per geometry (cached).
    """
    c = (size - 1) / 2.0
    yy, xx = np.mgrid[0:size, 0:size]
    rr = np.hypot(xx - c, yy - c) / (size / 2.0)
    m = (rr <= outer_ratio) & (rr >= inner_ratio)
    m.setflags(write=False)
    return m


def crop_circle(image: np.ndarray, geometry: CameraGeometry, out_size: int) -> np.ndarray:
    """Crop the square around the image circle, resize to ``out_size`` and mask outside the annulus.

    ``[H, W, 3]`` uint8 BGR -> ``[out_size, out_size, 3]`` uint8 BGR, black outside the
    outer radius and inside the inner radius.
    """
    r = geometry.r_outer
    x0, y0 = int(round(geometry.cx - r)), int(round(geometry.cy - r))
    side = max(1, int(round(2 * r)))
    h, w = image.shape[:2]
    pad = (max(0, -y0), max(0, y0 + side - h), max(0, -x0), max(0, x0 + side - w))
    if any(pad):
        image = cv2.copyMakeBorder(image, pad[0], pad[1], pad[2], pad[3], cv2.BORDER_CONSTANT, value=0)
        x0, y0 = x0 + pad[2], y0 + pad[0]
    crop = image[y0: y0 + side, x0: x0 + side]
    interp = cv2.INTER_AREA if side > out_size else cv2.INTER_LINEAR
    out = cv2.resize(crop, (out_size, out_size), interpolation=interp)
    mask = circle_mask(out_size, round(geometry.r_inner / r, 4))
    out[~mask] = 0
    return out


def normalise(image: np.ndarray, mean: tuple[float, ...], std: tuple[float, ...]) -> np.ndarray:
    """BGR uint8 ``[H, W, 3]`` -> RGB float32 ``[3, H, W]`` normalised with ``mean``/``std`` (0..1 scale)."""
    rgb = image[:, :, ::-1].astype(np.float32) * (1.0 / 255.0)
    rgb -= np.asarray(mean, dtype=np.float32)
    rgb /= np.asarray(std, dtype=np.float32)
    return np.ascontiguousarray(rgb.transpose(2, 0, 1))


def read_frame(path: str | Path, geometry: CameraGeometry, out_size: int) -> tuple[np.ndarray, CameraGeometry]:
    """Decode an image file at the smallest resolution the output allows and check its frame size.

    Returns ``(image [H', W', 3] uint8 BGR, geometry scaled to that decode)``.

    Raises:
        PlacerecError: unreadable, or the frame is not the size the geometry was measured on
            (checked at full and at reduced decode resolution alike).
    """
    f = reduce_factor(geometry, out_size)
    img = read_image(path, reduce=f)
    if geometry.width and geometry.height:
        h, w = img.shape[:2]
        ok_h = (geometry.height + f - 1) // f, geometry.height // f
        ok_w = (geometry.width + f - 1) // f, geometry.width // f
        if h not in ok_h or w not in ok_w:
            size = f"{w * f}x{h * f}" if f > 1 else f"{w}x{h}"
            raise PlacerecError(
                f"{path}: image is {'about ' if f > 1 else ''}{size} but the camera geometry is for "
                f"{geometry.width}x{geometry.height}; use images from the same camera, or give this camera's "
                "geometry (camera.json beside the manifest, or --geometry where the command has it)"
            )
    geo = geometry.scaled(1.0 / f) if f > 1 else geometry
    h, w = img.shape[:2]
    why = ("its centre lies outside the image" if not (0 <= geo.cx < w and 0 <= geo.cy < h) else
           "its radius is more than twice the image's larger side" if geo.r_outer > 2 * max(w, h) else None)
    if why:
        raise PlacerecError(
            f"{path}: the camera geometry (centre {geometry.cx:g},{geometry.cy:g}, radius {geometry.r_outer:g} px) "
            f"does not fit this {w * f}x{h * f} image: {why}; check --geometry or camera.json, or drop them to "
            "detect the circle")
    return img, geo


def load_cropped_timed(path: str | Path, geometry: CameraGeometry, out_size: int) -> tuple[np.ndarray, float, float]:
    """:func:`load_cropped` with the seconds it spent decoding (:func:`read_frame`) and cropping
    (:func:`crop_circle`): ``(crop, load_s, crop_s)``. The one implementation of decode + crop."""
    t0 = time.perf_counter()
    img, geo = read_frame(path, geometry, out_size)
    t1 = time.perf_counter()
    crop = crop_circle(img, geo, out_size)
    return crop, t1 - t0, time.perf_counter() - t1


def load_cropped(path: str | Path, geometry: CameraGeometry, out_size: int) -> np.ndarray:
    """Read an image file (:func:`read_frame`) and return the masked circle crop
    ``[out_size, out_size, 3]`` uint8 BGR."""
    return load_cropped_timed(path, geometry, out_size)[0]


def load_and_preprocess(
    path: str | Path, geometry: CameraGeometry, out_size: int,
    mean: tuple[float, ...], std: tuple[float, ...],
) -> np.ndarray:
    """Read an image file and return the network input ``[3, out_size, out_size]`` float32
    (``mean``/``std``: the model's, e.g. ``EmbedderConfig.mean``)."""
    return normalise(load_cropped(path, geometry, out_size), mean, std)


def rotate_about_centre(image: np.ndarray, angle_deg: float, center: tuple[float, float] | None = None,
                        border_value: int | tuple[int, ...] = 0,
                        interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
    """Rotate an image about ``center`` (default: the frame centre) by ``angle_deg``.

    For an upward-looking omnidirectional camera this is the robot turning in place
    (yaw); positive angles turn the picture counter-clockwise on screen.
    """
    h, w = image.shape[:2]
    if center is None:
        center = ((w - 1) / 2.0, (h - 1) / 2.0)
    m = cv2.getRotationMatrix2D(center, angle_deg, 1.0)
    if isinstance(border_value, int):
        border_value = (border_value,) * (image.shape[2] if image.ndim == 3 else 1)
    return cv2.warpAffine(image, m, (w, h), flags=interpolation, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=border_value)
