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

from placerec.core.errors import OptionError, PlacerecError
from placerec.data.photometric import apply as photometric_apply

CAMERA_MODELS = ("circle", "catadioptric", "frame", "equirect", "perspective")
"""What a frame shows (``camera.json`` ``model``, ``--geometry``):

- ``circle``: an image circle wholly inside the frame (a circular fisheye looking up): the square
  around it is the network input, black outside the circle; yaw is a rotation about its centre.
- ``catadioptric``: the same with the camera's own reflection in the mirror masked (``r_inner``).
- ``frame``: a fisheye or wide lens whose circle is cut by the frame's edges (a 4:3 sensor): the
  whole frame is the input, black only where it lies outside the circle; yaw is a rotation about
  the circle's centre in the frame's own pixels.
- ``equirect``: a 360-degree panorama (2:1, Ricoh Theta / Insta360 style): the whole frame; yaw is
  a horizontal circular shift.
- ``perspective``: an ordinary image: the whole frame, no mask, no yaw symmetry.
"""
YAW_KINDS = ("rotate", "shift", "none")
"""How a turn of the robot changes a frame (``camera.json`` ``yaw``): a rotation about the circle's centre, a
horizontal circular shift (a 360-degree panorama), or not at all (a camera looking forward: turning changes
what it sees, so a yaw search would only add false matches)."""
MODEL_YAW = {"circle": "rotate", "catadioptric": "rotate", "frame": "none", "equirect": "shift", "perspective": "none"}
"""What each model is taken to do when ``camera.json`` does not say: an image circle wholly in the frame or a
mirror is an omnidirectional camera looking up, as robots carry them; a lens circle cut by the frame (a wide
lens on a 4:3 sensor) looks forward, as such lenses are mounted."""
CIRCLE_MODELS = ("circle", "catadioptric")  # the input is the square around the circle
WHOLE_FRAME_MODELS = ("frame", "equirect", "perspective")  # the input is the whole frame
LEGACY_MODELS = {"fisheye": "circle", "unknown": "circle"}  # written by placerec before camera models


@dataclass(frozen=True)
class CameraGeometry:
    """What the frame shows and where the image circle lies in it.

    Attributes:
        cx, cy: centre of the mirror or lens circle, pixels (whole-frame models without a circle:
            the frame's centre).
        r_outer: radius of the circle's edge, pixels (nothing outside it is scene; ``equirect`` and
            ``perspective``: half the frame's shorter side).
        r_inner: radius of the camera's own reflection or the robot body, pixels (0: none).
        width, height: frame size the numbers refer to, pixels.
        model: one of :data:`CAMERA_MODELS` (``fisheye``/``unknown`` of older files read as ``circle``).
        fov_deg: field of view of a fisheye lens, degrees (informational).
        turn: ``camera.json``'s ``yaw``, one of :data:`YAW_KINDS`, or ``""``: the model's (:data:`MODEL_YAW`).
    """

    cx: float
    cy: float
    r_outer: float
    r_inner: float = 0.0
    width: int = 0
    height: int = 0
    model: str = "circle"
    fov_deg: float | None = None
    turn: str = ""

    def __post_init__(self) -> None:
        if self.model in LEGACY_MODELS:
            object.__setattr__(self, "model", LEGACY_MODELS[self.model])
        if self.model not in CAMERA_MODELS:
            raise PlacerecError(f"camera geometry: unknown model {self.model!r}; known: {', '.join(CAMERA_MODELS)}")
        allowed = {"circle": ("rotate", "none"), "catadioptric": ("rotate", "none"), "frame": ("rotate", "none"),
                   "equirect": ("shift", "none"), "perspective": ("none",)}[self.model]
        if self.turn and self.turn not in allowed:
            raise PlacerecError(f"camera geometry: yaw {self.turn!r} does not fit the {self.model} model (its yaw is "
                                f"{' or '.join(allowed)})")
        if self.turn == MODEL_YAW[self.model]:
            object.__setattr__(self, "turn", "")  # the model's own: one way to record it
        vals = (self.cx, self.cy, self.r_outer, self.r_inner)
        if not all(np.isfinite(v) for v in vals):
            raise PlacerecError(f"camera geometry has a non-finite value: {self}")
        if self.r_outer <= 0:
            raise PlacerecError(f"camera geometry: outer radius must be > 0, got {self.r_outer}")
        if not 0 <= self.r_inner < self.r_outer:
            raise PlacerecError(
                f"camera geometry: inner radius {self.r_inner} must lie in [0, outer radius {self.r_outer})"
            )

    @classmethod
    def whole_frame(cls, model: str, width: int, height: int) -> CameraGeometry:
        """An ``equirect`` or ``perspective`` geometry of a ``width`` x ``height`` frame."""
        return cls(cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, r_outer=min(width, height) / 2.0,
                   width=width, height=height, model=model)

    @property
    def has_circle(self) -> bool:
        """Whether the frame holds an image circle (radial patches and masks apply)."""
        return self.model in ("circle", "catadioptric", "frame")

    @property
    def yaw(self) -> str:
        """How a turn of the robot changes the input: ``rotate`` (about the circle's centre),
        ``shift`` (horizontal circular shift) or ``none`` (:data:`YAW_KINDS`)."""
        return self.turn or MODEL_YAW[self.model]

    def yaw_reason(self) -> str:
        """Why :attr:`yaw` is what it is, for the log (and how to change it)."""
        if self.turn:
            return f"yaw {self.yaw} (camera.json)"
        if self.model == "perspective":
            return "yaw none (an ordinary camera: turning changes what it sees)"
        if self.model == "equirect":
            return "yaw shift (a 360-degree panorama: a turn shifts its columns)"
        other = "none" if self.yaw == "rotate" else "rotate"
        why = ("taken to look up, as robots carry omnidirectional cameras: a turn rotates the image about its centre"
               if self.yaw == "rotate" else
               "a lens circle cut by the frame is taken for a wide lens looking forward: a turn changes what it "
               "sees, so queries are not turned")
        looks = "forward" if other == "none" else "up"
        return f"yaw {self.yaw} ({why}; \"yaw\": \"{other}\" in camera.json if it looks {looks})"

    @property
    def extent(self) -> float:
        """Half the side of the region that becomes the input, pixels (decode reduction)."""
        if self.model in WHOLE_FRAME_MODELS and self.width and self.height:
            return min(self.width, self.height) / 2.0
        return self.r_outer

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
        """The ``camera.json`` fields (``yaw`` only where it is not the model's)."""
        d = asdict(self)
        turn = d.pop("turn")
        return {**d, "yaw": turn} if turn else d

    def describe(self) -> str:
        """One line for logs and ``index info``."""
        size = f"{self.width}x{self.height}" if self.width else "any size"
        if self.model in ("equirect", "perspective"):
            return f"{self.model} ({size})"
        inner = f", inner radius {self.r_inner:.0f}" if self.r_inner else ""
        return f"{self.model} (centre {self.cx:.0f},{self.cy:.0f}, radius {self.r_outer:.0f}{inner} px; {size})"

    @classmethod
    def from_dict(cls, d: dict[str, object]) -> CameraGeometry:
        keys = {"cx", "cy", "r_outer", "r_inner", "width", "height", "model", "fov_deg"}
        kw = {k: v for k, v in d.items() if k in keys}
        for k, v in kw.items():  # a recorded geometry read back: numbers where numbers belong
            if k != "model" and not (v is None and k == "fov_deg") and (isinstance(v, bool)
                                                                        or not isinstance(v, (int, float))):
                raise ValueError(f"camera geometry field {k} is {v!r}, not a number")
        turn = d.get("yaw", "")
        if turn not in ("", *YAW_KINDS):
            raise ValueError(f"camera geometry field yaw is {turn!r}, not one of {', '.join(YAW_KINDS)}")
        return cls(**kw, turn=turn)  # type: ignore[arg-type]

    @classmethod
    def parse(cls, spec: str) -> CameraGeometry:
        """``"cx,cy,r_outer[,r_inner]"`` in pixels (model ``circle``, ``catadioptric`` with an inner
        radius), optionally after a model: ``"frame:cx,cy,r"``. A model alone (``"equirect"``,
        ``"perspective"``, ``"frame"``, ...) is a :class:`ModelOnly` hint: the numbers are detected
        (or, for the whole-frame models, taken from the frame)."""
        model, _, nums = spec.partition(":") if ":" in spec else ("", "", spec)
        model = model.strip().lower()
        alone = spec.strip().lower()
        if not model and alone == "fisheye":
            alone = "circle"  # the word older placerec and `synth --camera fisheye` use
        if model == "fisheye":
            model = "circle"
        if not model and alone in CAMERA_MODELS:
            return ModelOnly(alone)
        if model and model not in CAMERA_MODELS:
            raise OptionError(f"bad --geometry {spec!r}: unknown camera model {model!r}; known: "
                              f"{', '.join(CAMERA_MODELS)}")
        if model in ("equirect", "perspective"):
            raise OptionError(f"bad --geometry {spec!r}: {model} takes no numbers (the whole frame is the input); "
                              f"pass --geometry {model}")
        try:
            vals = [float(v) for v in nums.split(",")]
        except ValueError:
            vals = []
        if len(vals) not in (3, 4) or not all(np.isfinite(vals)):
            raise OptionError(f"bad --geometry {spec!r}: expected cx,cy,r_outer[,r_inner] (finite numbers in pixels), "
                              f"a model ({', '.join(CAMERA_MODELS)}) or MODEL:cx,cy,r_outer[,r_inner]")
        inner = vals[3] if len(vals) == 4 else 0.0
        try:
            return cls(cx=vals[0], cy=vals[1], r_outer=vals[2], r_inner=inner,
                       model=model or ("catadioptric" if inner > 0 else "circle"))
        except PlacerecError as e:
            raise OptionError(f"bad --geometry {spec!r}: {str(e).split(': ', 1)[-1]}") from None


class ModelOnly(CameraGeometry):
    """``--geometry MODEL`` (or a ``camera.json`` of a model and maybe a ``yaw`` alone) without numbers: which
    camera model to use; the circle (where the model has one) is detected, the frame size read from the images."""

    def __init__(self, model: str, turn: str = "") -> None:
        super().__init__(cx=0.0, cy=0.0, r_outer=1.0, model=model, turn=turn)


def load_camera_json(path: str | Path) -> CameraGeometry:
    """Read a ``camera.json`` (as written by ``placerec synth``). One that gives only a ``model`` (and maybe a
    ``yaw``) is a :class:`ModelOnly`: the rest is measured on the images."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
        if isinstance(d, dict) and not {"cx", "cy", "r_outer"} & set(d) and isinstance(d.get("model"), str):
            model = LEGACY_MODELS.get(d["model"], d["model"])
            turn = d.get("yaw", "")
            if turn not in ("", *YAW_KINDS):
                raise ValueError(f"yaw is {turn!r}, not one of {', '.join(YAW_KINDS)}")
            return ModelOnly(str(model), turn)
        return CameraGeometry.from_dict(d)
    except (OSError, ValueError, TypeError, PlacerecError) as e:
        why = str(e).split("camera geometry: ", 1)[-1]
        raise PlacerecError(f"{path}: not a valid camera.json ({why}); rewrite it or pass --geometry") from None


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
    except IsADirectoryError:
        raise PlacerecError(f"{path}: is a folder, not an image; name one image file (a folder of images goes "
                            "to index build or evaluate)") from None
    except PermissionError:
        raise PlacerecError(f"{path}: cannot read image (permission denied); check the file's permissions") from None
    except OSError as e:
        raise PlacerecError(f"{path}: cannot read image ({e.strerror}); check the path") from None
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
    """Largest JPEG decode reduction (1, 2, 4, 8) keeping the image circle (whole-frame models: the
    frame's shorter side) at least 1.5x the output."""
    f = 1
    while f < 8 and 2 * geometry.extent / (2 * f) >= 1.5 * out_size:
        f *= 2
    return f


# ----------------------------------------------------------------------------- geometry detection


def detect_geometry(image: np.ndarray, model: str = "circle") -> CameraGeometry:
    """Find the image circle (centre, outer radius) and the camera reflection (inner radius).

    The outer circle is the strongest circle of the Hough transform on a 480 px copy, then
    refined by a least-squares fit to edge points near it; the inner radius is the strongest
    concentric edge inside 0.6 x the outer radius, kept only when the centre is dark (a
    catadioptric camera's own reflection); otherwise 0. :func:`detect_camera` decides the model.

    Args:
        image: BGR or grey ``[H, W(, 3)]`` uint8.
    """
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    h, w = grey.shape
    s, small = _small(grey)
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
    r_in = _inner_radius(small, cx, cy, r) if model != "frame" else 0.0
    return CameraGeometry(
        cx=(cx + 0.5) / s - 0.5, cy=(cy + 0.5) / s - 0.5, r_outer=r / s, r_inner=r_in / s,
        width=w, height=h, model=model,
    )


def _small(grey: np.ndarray) -> tuple[float, np.ndarray]:
    h, w = grey.shape
    s = 480.0 / max(h, w)
    small = cv2.resize(grey, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
    return s, cv2.GaussianBlur(small, (5, 5), 1.5)


DARK = 40  # grey level below which a pixel counts as the black around an image circle
EQUIRECT_ASPECT = (1.96, 2.04)  # width / height of a 360-degree equirectangular panorama


def detect_camera(image: np.ndarray, model: str | None = None) -> tuple[CameraGeometry, str]:
    """The camera model and geometry of one frame, and why (one line for the log).

    A 2:1 frame whose border is not black is an ``equirect`` panorama. Otherwise the image circle
    is searched (:func:`detect_geometry`): when the frame outside it is mostly black (a real image
    circle) it is a ``catadioptric`` camera if its centre holds the camera's dark reflection, a
    ``frame`` lens if the circle runs past the frame's edges, else a ``circle``; with no black
    outside any circle, or no circle, an ordinary ``perspective`` image. ``model`` forces the
    model; the circle is still measured for the models that have one.
    """
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    h, w = grey.shape
    if model in ("equirect", "perspective"):
        return CameraGeometry.whole_frame(model, w, h), f"{model} (given)"
    s, small = _small(grey)  # one reduced copy for every measure below
    border = np.concatenate([small[:3].ravel(), small[-3:].ravel(), small[:, :3].ravel(), small[:, -3:].ravel()])
    dark_border = float((border < DARK).mean())
    if model is None and EQUIRECT_ASPECT[0] <= w / h <= EQUIRECT_ASPECT[1] and dark_border < 0.5:
        seam = _seam_ratio(small)
        if seam <= SEAM_RATIO:
            return (CameraGeometry.whole_frame("equirect", w, h),
                    f"equirect: a {w}x{h} (2:1) frame with {100 * dark_border:.0f}% of its border black whose left and "
                    f"right edges meet (they differ {seam:.2f}x as much as columns half a frame apart)")
    try:
        geo = detect_geometry(image, model or "circle")
    except PlacerecError:
        if model is not None:
            raise
        return CameraGeometry.whole_frame("perspective", w, h), "perspective: no image circle found"
    outside, dark, ratio = _surround(s, small, geo)
    cut = _cut_edges(geo)
    if model is not None:
        return geo, f"{model} (given), circle measured: {geo.describe()}"
    arc = _corner_arc_circle(s, small, w, h) if geo.r_inner <= 0 else None
    if arc is not None:  # a lens circle cut by two or more edges: what is left black is the corners
        cx, cy, r = arc
        geo = CameraGeometry(cx=cx, cy=cy, r_outer=r, width=w, height=h, model="frame")
        return geo, (f"frame: an image circle of radius {r:.0f} px (fitted to the black corners' edges) cut by "
                     f"the frame's {', '.join(_cut_edges(geo))} edges")
    if outside < 0.02 or (dark < 0.7 and ratio > 0.5):
        why = ("the circle found covers the frame" if outside < 0.02 else
               f"only {100 * dark:.0f}% of the frame outside the best circle is black and it is "
               f"{100 * ratio:.0f}% as bright as inside")
        return CameraGeometry.whole_frame("perspective", w, h), f"perspective: {why}, so it is no image circle"
    if geo.r_inner > 0:
        return (replace(geo, model="catadioptric"),
                f"catadioptric: an image circle (outside it {100 * ratio:.0f}% as bright) with a dark centre of radius "
                f"{geo.r_inner:.0f} px (the camera's reflection)")
    if cut:
        return (replace(geo, model="frame"),
                f"frame: an image circle of radius {geo.r_outer:.0f} px cut by the frame's {' and '.join(cut)} "
                f"edge(s), {100 * dark:.0f}% black outside it")
    return geo, (f"circle: an image circle of radius {geo.r_outer:.0f} px inside the frame, {100 * dark:.0f}% black "
                 "outside")


SEAM_RATIO = 0.4  # a 360-degree panorama's edges differ at most this much, relative to columns 180 degrees apart


def _seam_ratio(small: np.ndarray) -> float:
    """How much a frame's left and right edge columns differ, relative to columns half the frame apart: about 0
    for a 360-degree panorama, whose edges are one azimuth; about 1 for a 2:1 frame of another kind (Nordland's
    64x32 train frames were taken for panoramas by the aspect alone). Measured on the blurred reduced copy."""
    g = small.astype(np.float32)
    half = g.shape[1] // 2
    far = float(np.abs(g[:, :half] - g[:, half: 2 * half]).mean())
    return float(np.abs(g[:, 0] - g[:, -1]).mean()) / max(far, 1e-6)


def _corner_arc_circle(s: float, small: np.ndarray, w: int, h: int) -> tuple[float, float, float] | None:
    """The image circle of a lens whose circle is cut by the frame's edges, fitted to the edges of the
    black regions in the frame's corners (full-resolution centre and radius), or None: unless at
    least three corners are black and one circle (algebraic least squares, refitted without
    outliers) runs along their edges within 1.5% of its radius, cut by at least two edges (a circle
    inside the frame, or cut by one edge, is measured well by :func:`detect_geometry`). ``small``: the
    ``w x h`` frame reduced by ``s`` (:func:`_small`)."""
    hh, ww = small.shape
    dark = (small < DARK).astype(np.uint8)
    n, lab = cv2.connectedComponents(dark)
    corners = {int(lab[y, x]) for y, x in ((0, 0), (0, ww - 1), (hh - 1, 0), (hh - 1, ww - 1)) if dark[y, x]}
    if len(corners) < 3 or (dark.mean() > 0.3):
        return None
    region = np.isin(lab, list(corners)).astype(np.uint8)
    edge = (cv2.dilate(region, np.ones((3, 3), np.uint8)) > 0) & (region == 0)
    edge[:2], edge[-2:], edge[:, :2], edge[:, -2:] = False, False, False, False
    yy, xx = np.nonzero(edge)
    if len(xx) < 40:
        return None
    keep = np.ones(len(xx), dtype=bool)
    for _ in range(2):
        a = np.c_[xx[keep], yy[keep], np.ones(int(keep.sum()))].astype(np.float64)
        sol, *_ = np.linalg.lstsq(a, -(xx[keep] ** 2.0 + yy[keep] ** 2.0), rcond=None)
        cx, cy = -sol[0] / 2, -sol[1] / 2
        r2 = cx * cx + cy * cy - sol[2]
        if r2 <= 0:
            return None
        r = float(np.sqrt(r2))
        res = np.abs(np.hypot(xx - cx, yy - cy) - r)
        keep = res < max(2.0, 0.02 * r)
    if keep.mean() < 0.8 or np.median(res[keep]) > 0.015 * r:
        return None
    geo = CameraGeometry(cx=(cx + 0.5) / s - 0.5, cy=(cy + 0.5) / s - 0.5, r_outer=r / s,
                         width=w, height=h, model="frame")
    if len(_cut_edges(geo)) < 2:
        return None
    return geo.cx, geo.cy, geo.r_outer


def _surround(s: float, small: np.ndarray, geo: CameraGeometry) -> tuple[float, float, float]:
    """The frame outside the circle (4% margin): its share of the frame, the share of it that is
    dark, and its median brightness over the median inside the circle (the annulus for a mirror);
    ``small``: the frame reduced by ``s`` (:func:`_small`)."""
    hh, ww = small.shape
    yy, xx = np.mgrid[0:hh, 0:ww]
    d = np.hypot(xx - ((geo.cx + 0.5) * s - 0.5), yy - ((geo.cy + 0.5) * s - 0.5)) / (geo.r_outer * s)
    out = d > 1.04
    inside = (d < 0.96) & (d > geo.r_inner / geo.r_outer)
    if not out.any() or not inside.any():
        return 0.0, 0.0, 1.0
    ratio = float(np.median(small[out])) / max(1.0, float(np.median(small[inside])))
    return float(out.mean()), float((small[out] < DARK).mean()), ratio


def _cut_edges(geo: CameraGeometry, tol: float = 0.02) -> list[str]:
    """The frame edges the circle runs past by more than ``tol`` of its radius."""
    r, t = geo.r_outer, tol * geo.r_outer
    return [name for name, past in (("top", r - geo.cy), ("bottom", geo.cy + r - (geo.height - 1)),
                                    ("left", r - geo.cx), ("right", geo.cx + r - (geo.width - 1))) if past > t]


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


def _crop_side(cx: float, cy: float, r: float) -> int:
    """The crop's side in pixels, ``floor(2r)`` or ``ceil(2r)``: the one whose centre
    ``(side - 1) / 2`` falls on the circle's centre with the least sub-pixel remainder (no
    interpolation where the centre sits on a pixel or between two)."""
    def off(side: int) -> float:
        half = (side - 1) / 2.0
        return sum(abs((c - half) - round(c - half)) for c in (cx, cy))
    lo, hi = max(1, int(np.floor(2 * r))), max(1, int(np.ceil(2 * r)))
    return min((lo, hi), key=lambda side: (off(side), abs(side - 2 * r)))


def crop_circle(image: np.ndarray, geometry: CameraGeometry, out_size: int) -> np.ndarray:
    """Crop the square around the image circle, resize to ``out_size`` and mask outside the annulus.

    ``[H, W, 3]`` uint8 BGR -> ``[out_size, out_size, 3]`` uint8 BGR, black outside the
    outer radius and inside the inner radius.
    """
    r = geometry.r_outer
    side = _crop_side(geometry.cx, geometry.cy, r)
    half = (side - 1) / 2.0  # the crop's centre in its own pixels: the circle's centre lands there exactly
    h, w = image.shape[:2]
    margin = 2  # black beyond the frame, so a circle the frame cuts is not padded with replicated edges
    pad_y0 = max(0, margin - int(np.floor(geometry.cy - half)))
    pad_y1 = max(0, int(np.ceil(geometry.cy + half)) + margin - h + 1)
    pad_x0 = max(0, margin - int(np.floor(geometry.cx - half)))
    pad_x1 = max(0, int(np.ceil(geometry.cx + half)) + margin - w + 1)
    if pad_y0 or pad_y1 or pad_x0 or pad_x1:
        image = cv2.copyMakeBorder(image, pad_y0, pad_y1, pad_x0, pad_x1, cv2.BORDER_CONSTANT, value=0)
    # sub-pixel: a crop off the centre by half a pixel turns a 90-degree yaw into a shift of the scene
    crop = cv2.getRectSubPix(np.ascontiguousarray(image), (side, side),
                             (float(geometry.cx + pad_x0), float(geometry.cy + pad_y0)))
    interp = cv2.INTER_AREA if side > out_size else cv2.INTER_LINEAR
    out = cv2.resize(crop, (out_size, out_size), interpolation=interp)
    mask = circle_mask(out_size, round(geometry.r_inner / r, 4))
    out[~mask] = 0
    return out


@functools.lru_cache(maxsize=32)
def _frame_mask(size: int, cx: float, cy: float, r_outer: float, r_inner: float, width: int, height: int
                ) -> np.ndarray:
    sx, sy = width / size, height / size
    yy, xx = np.mgrid[0:size, 0:size]
    d = np.hypot((xx + 0.5) * sx - 0.5 - cx, (yy + 0.5) * sy - 0.5 - cy)
    m = (d <= r_outer) & (d >= r_inner)
    m.setflags(write=False)
    return m


def input_mask(geometry: CameraGeometry, out_size: int) -> np.ndarray | None:
    """Boolean ``[S, S]`` mask of the scene in the network input (False: blacked out), None where
    the whole input is scene (``equirect``, ``perspective``)."""
    if geometry.model in CIRCLE_MODELS:
        return circle_mask(out_size, round(geometry.r_inner / geometry.r_outer, 4))
    if geometry.model == "frame":
        if not geometry.width or not geometry.height:
            raise PlacerecError("a frame camera geometry needs its frame size (width, height)")
        return _frame_mask(out_size, geometry.cx, geometry.cy, geometry.r_outer, geometry.r_inner,
                           geometry.width, geometry.height)
    return None


def to_input(image: np.ndarray, geometry: CameraGeometry, out_size: int) -> np.ndarray:
    """The network's view of a decoded frame, ``[S, S, 3]`` uint8 BGR, by camera model: the masked
    square around the circle (``circle``, ``catadioptric``: :func:`crop_circle`), or the whole frame
    resized (``frame``: black outside the circle; ``equirect``, ``perspective``: unmasked)."""
    if geometry.model in CIRCLE_MODELS:
        return crop_circle(image, geometry, out_size)
    h, w = image.shape[:2]
    interp = cv2.INTER_AREA if min(h, w) > out_size else cv2.INTER_LINEAR
    out = cv2.resize(image, (out_size, out_size), interpolation=interp)
    if geometry.model == "frame":
        mask = input_mask(replace(geometry, width=w, height=h) if not geometry.width else geometry, out_size)
        assert mask is not None
        out[~mask] = 0
    return out


def yaw_matrix(geometry: CameraGeometry, out_size: int, angle_deg: float) -> np.ndarray:
    """``2 x 3`` affine map of input pixels turning the robot by ``angle_deg`` for a model with
    ``yaw == "rotate"``: a rotation about the circle's centre in the frame's own (square) pixels,
    which for ``frame`` inputs (the frame squeezed to a square) is not a plain rotation."""
    if geometry.model in CIRCLE_MODELS or not geometry.width or not geometry.height:
        mid = (out_size - 1) / 2.0
        return cv2.getRotationMatrix2D((mid, mid), angle_deg, 1.0)
    sx, sy = out_size / geometry.width, out_size / geometry.height  # frame pixels -> input pixels
    c = np.array([(geometry.cx + 0.5) * sx - 0.5, (geometry.cy + 0.5) * sy - 0.5])
    t = float(np.deg2rad(angle_deg))
    rot = np.array([[np.cos(t), np.sin(t)], [-np.sin(t), np.cos(t)]])  # OpenCV's: counter-clockwise on screen
    a = np.diag([sx, sy]) @ rot @ np.diag([1 / sx, 1 / sy])
    return np.c_[a, c - a @ c]


def turn_input(image: np.ndarray, geometry: CameraGeometry, angle_deg: float) -> np.ndarray:
    """A network input ``[S, S, 3]`` as if the robot had turned by ``angle_deg`` (yaw): rotated
    (:func:`yaw_matrix`), circularly shifted (``equirect``) or unchanged (``perspective``)."""
    s = image.shape[0]
    if geometry.yaw == "shift":
        return np.roll(image, int(round(angle_deg / 360.0 * image.shape[1])), axis=1)
    if geometry.yaw == "none":
        return image
    return cv2.warpAffine(image, yaw_matrix(geometry, s, angle_deg), (s, s), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))


def normalise(image: np.ndarray, mean: tuple[float, ...], std: tuple[float, ...],
              photometric: str = "model") -> np.ndarray:
    """BGR uint8 ``[H, W, 3]`` -> RGB float32 ``[3, H, W]``: the ``photometric`` spec's tone steps and
    normalisation (:mod:`placerec.data.photometric`; ``model``: ``mean``/``std``, 0..1 scale)."""
    return photometric_apply(image, photometric, mean, std)


def read_frame(path: str | Path, geometry: CameraGeometry, out_size: int) -> tuple[np.ndarray, CameraGeometry]:
    """Decode an image file at the smallest resolution the output allows and check its frame size.

    Returns ``(image [H', W', 3] uint8 BGR, geometry scaled to that decode)``.

    Raises:
        PlacerecError: unreadable, or the frame is not the size the geometry was measured on
            (checked at full and at reduced decode resolution alike; a panorama only needs to be 2:1, and
            an ordinary ``perspective`` frame may be any size: the whole frame is resized).
    """
    if isinstance(geometry, ModelOnly):  # every stage completes it first (camera.complete, resolve_geometry)
        raise PlacerecError(f"{path}: camera model {geometry.model} without its geometry; pass camera.json or numbers")
    f = reduce_factor(geometry, out_size)
    img = read_image(path, reduce=f)
    if geometry.width and geometry.height and geometry.model != "perspective":
        h, w = img.shape[:2]
        ok_h: tuple[int, ...] = ((geometry.height + f - 1) // f, geometry.height // f)
        ok_w: tuple[int, ...] = ((geometry.width + f - 1) // f, geometry.width // f)
        if geometry.model == "equirect":  # a panorama of any size is the same camera if it is 2:1 (resized anyway)
            ok_h, ok_w = (h,), ((w,) if EQUIRECT_ASPECT[0] <= w / h <= EQUIRECT_ASPECT[1] else ())
        if h not in ok_h or w not in ok_w:
            size = f"{w * f}x{h * f}" if f > 1 else f"{w}x{h}"
            raise PlacerecError(
                f"{path}: image is {'about ' if f > 1 else ''}{size} but the camera geometry is for "
                f"{geometry.width}x{geometry.height}; use images from the same camera, or give this camera's "
                "geometry (camera.json beside the manifest, or --geometry where the command has it)"
            )
    geo = geometry.scaled(1.0 / f) if f > 1 else geometry
    h, w = img.shape[:2]
    if geometry.model in ("equirect", "perspective"):  # the whole frame, whatever its size: no circle to fit
        return img, replace(CameraGeometry.whole_frame(geometry.model, w, h), turn=geometry.turn)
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
    (:func:`to_input`): ``(crop, load_s, crop_s)``. The one implementation of decode + crop."""
    t0 = time.perf_counter()
    img, geo = read_frame(path, geometry, out_size)
    t1 = time.perf_counter()
    crop = to_input(img, geo, out_size)
    return crop, t1 - t0, time.perf_counter() - t1


def load_cropped(path: str | Path, geometry: CameraGeometry, out_size: int) -> np.ndarray:
    """Read an image file (:func:`read_frame`) and return the network's view of it (:func:`to_input`)
    ``[out_size, out_size, 3]`` uint8 BGR."""
    return load_cropped_timed(path, geometry, out_size)[0]


def load_and_preprocess(
    path: str | Path, geometry: CameraGeometry, out_size: int,
    mean: tuple[float, ...], std: tuple[float, ...], photometric: str = "model",
) -> np.ndarray:
    """Read an image file and return the network input ``[3, out_size, out_size]`` float32
    (``mean``/``std``/``photometric``: the model's, e.g. ``EmbedderConfig.mean``)."""
    return normalise(load_cropped(path, geometry, out_size), mean, std, photometric)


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


MAX_SIZE = 1024  # network input side, pixels: larger inputs only exhaust memory
