"""A geometric warehouse aisle rendered through omnidirectional cameras.

The scene is a box of textured planes in metres: two shelving faces along the aisle
(uprights, beams, boxes, rack labels, a fire extinguisher), the floor, the ceiling (pipes,
a duct, cross beams, a row of lights), end walls (door, exit sign, aisle sign) and far
walls behind the shelves. Each sweep (day) changes a share of the boxes, switches some lights
off and varies exposure and white balance; the pose at each grid point carries a little
noise. Rendering casts each pixel's ray (camera model in :mod:`placerec.synth.cameras`) to
the nearest plane and samples one texture atlas with ``cv2.remap``.

Frames: map x across the aisle (0 at the left shelf face), y along it, z up, metres;
heading in degrees, 0 facing +y, counter-clockwise positive seen from above.
"""

from __future__ import annotations

import json
import logging
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from placerec.core import outputs, progress
from placerec.core.errors import OptionError, PlacerecError
from placerec.core.io import write_json, write_text
from placerec.data.grid import FOOT, cell_id, cell_index, section_of
from placerec.data.manifest import write_manifest
from placerec.synth.cameras import CAMERAS
from placerec.synth.scene import AXES, BOX_COLOURS, QUERY_DAY, SceneConfig, day_boxes, is_query_day, seeded_rng

log = logging.getLogger(__name__)


@dataclass
class Plane:
    """An axis-aligned textured rectangle: ``axis`` = ``value``, bounded in the other two axes."""

    axis: str
    value: float
    u_axis: str
    u_range: tuple[float, float]
    v_axis: str
    v_range: tuple[float, float]
    texture: np.ndarray = field(repr=False)
    ppm: float = 32.0
    offset: tuple[int, int] = (0, 0)  # (row, col) of the texture in the atlas


# ------------------------------------------------------------------------------------ textures


def _canvas(w_m: float, h_m: float, ppm: float, colour: tuple[int, int, int]) -> np.ndarray:
    w, h = max(2, int(round(w_m * ppm))), max(2, int(round(h_m * ppm)))
    img = np.empty((h, w, 3), np.uint8)
    img[:] = colour
    return img


def _noise(img: np.ndarray, rng: np.random.Generator, sigma: float) -> np.ndarray:
    n = rng.normal(0, sigma, img.shape[:2])[..., None]
    return np.clip(img.astype(np.float32) + n, 0, 255).astype(np.uint8)


def shelf_texture(cfg: SceneConfig, aisle: int, face: int, sweep: int) -> np.ndarray:
    """One shelving face (y along the aisle, z up to the ceiling) on the day ``sweep``."""
    ppm = cfg.ppm
    L, H = cfg.length, cfg.ceiling_height
    img = _canvas(L, H, ppm, (38, 40, 44))
    hpx = img.shape[0]

    def px(y: float, z: float) -> tuple[int, int]:
        return int(round(y * ppm)), int(round(hpx - z * ppm))

    rng_day = seeded_rng(cfg.seed, 12, aisle, face, sweep)
    # far upper part: dim racking of other aisles above the shelf top
    cv2.rectangle(img, px(0, H), px(L, cfg.shelf_height), (55, 55, 58), -1)
    for yy in np.arange(0, L, 0.6):
        cv2.line(img, px(yy, H), px(yy, cfg.shelf_height), (70, 70, 72), max(1, int(0.02 * ppm)))
    for y0_, y1_, zb, h, ci, sid in day_boxes(cfg, aisle, face, sweep):
        col = np.array(BOX_COLOURS[ci], dtype=np.float64) * seeded_rng(cfg.seed, 14, aisle, face, sid).uniform(0.8, 1.1)
        a, b = px(y0_, zb + h), px(y1_, zb)
        cv2.rectangle(img, a, b, tuple(int(c) for c in np.clip(col, 0, 255)), -1)
        cv2.rectangle(img, a, b, tuple(int(c * 0.6) for c in col), max(1, int(0.015 * ppm)))
        ls = seeded_rng(cfg.seed, 15, aisle, face, sid)
        if ls.random() < 0.7:  # tape and a label
            ym = (y0_ + y1_) / 2
            cv2.line(img, px(ym, zb + h), px(ym, zb + h * 0.7), (150, 170, 180), max(1, int(0.03 * ppm)))
            ly = y0_ + (y1_ - y0_) * float(ls.uniform(0.1, 0.5))
            cv2.rectangle(img, px(ly, zb + h * 0.5), px(ly + 0.15, zb + h * 0.35), (235, 235, 235), -1)
    for zb in cfg.beam_levels:  # orange beams
        cv2.rectangle(img, px(0, zb + 0.1), px(L, zb), (0, 110, 230), -1)
    for i, y in enumerate(np.arange(0, L + 1e-6, cfg.bay_length)):  # blue uprights, rack labels
        cv2.rectangle(img, px(y - 0.04, cfg.shelf_height), px(y + 0.04, 0), (140, 70, 20), -1)
        for li, zb in enumerate(cfg.beam_levels[:3]):
            yl = y + 0.25
            cv2.rectangle(img, px(yl, zb + 0.09), px(yl + 0.3, zb + 0.01), (245, 245, 245), -1)
            cv2.putText(img, f"{aisle + 1}{i:02d}{li}", px(yl + 0.02, zb + 0.02), cv2.FONT_HERSHEY_SIMPLEX,
                        0.0016 * ppm, (20, 20, 20), 1, cv2.LINE_AA)
    lm = seeded_rng(cfg.seed, 16, aisle, face)
    if face == 0:  # fire extinguisher on the left face
        ye = float(lm.uniform(0.25, 0.45)) * L
        cv2.rectangle(img, px(ye, 1.2), px(ye + 0.18, 0.6), (20, 20, 200), -1)
        cv2.rectangle(img, px(ye - 0.1, 1.6), px(ye + 0.3, 1.3), (20, 20, 200), -1)
    # big aisle signs at both ends
    for ys in (0.2, L - 1.4):
        cv2.rectangle(img, px(ys, 3.9), px(ys + 1.2, 3.3), (230, 230, 230), -1)
        cv2.putText(img, f"A{aisle + 1}", px(ys + 0.2, 3.4), cv2.FONT_HERSHEY_SIMPLEX, 0.012 * ppm, (30, 30, 160),
                    max(1, int(0.03 * ppm)))
    img = _noise(img, rng_day, 5)
    return _light(img, cfg, sweep, aisle, along="u")


def _light_profile(cfg: SceneConfig, sweep: int, aisle: int, y: np.ndarray) -> np.ndarray:
    ys = np.arange(cfg.light_spacing / 2, cfg.length, cfg.light_spacing)
    on = lights_on(cfg, sweep, aisle) if sweep >= 0 else np.ones(len(ys), bool)
    p = 0.45 + 0.75 * (on[None] * np.exp(-((y[:, None] - ys[None]) ** 2) / (2 * 2.2**2))).sum(1)
    return np.clip(p, 0.35, 1.25)


def lights_on(cfg: SceneConfig, sweep: int, aisle: int) -> np.ndarray:
    """Which ceiling lights of ``aisle`` are on, on day ``sweep``: each off with ``lights_off``; on a
    query day (:func:`is_query_day`) also one bank of ``query_light_bank`` of the aisle's lights
    in a row, as when a circuit is switched off."""
    ys = np.arange(cfg.light_spacing / 2, cfg.length, cfg.light_spacing)
    on = seeded_rng(cfg.seed, 20, aisle, sweep).random(len(ys)) >= cfg.lights_off
    n_bank = int(round(cfg.query_light_bank * len(ys)))
    if is_query_day(cfg, sweep) and n_bank > 0:
        start = int(seeded_rng(cfg.seed, 21, aisle, sweep).integers(0, len(ys) - n_bank + 1))
        on[start:start + n_bank] = False
    return on


def _light(img: np.ndarray, cfg: SceneConfig, sweep: int, aisle: int, along: str, y0: float = 0.0) -> np.ndarray:
    """Bake the day's illumination along the aisle into a texture (u or v axis = y from y0)."""
    n = img.shape[1] if along == "u" else img.shape[0]
    y = y0 + (np.arange(n) + 0.5) / cfg.ppm if along == "u" else y0 + (n - np.arange(n) - 0.5) / cfg.ppm
    p = _light_profile(cfg, sweep, aisle, y).astype(np.float32)
    shape = (1, n, 1) if along == "u" else (n, 1, 1)
    return np.clip(img.astype(np.float32) * p.reshape(shape), 0, 255).astype(np.uint8)


def ceiling_texture(cfg: SceneConfig, sweep: int, x_range: tuple[float, float], y_range: tuple[float, float]
                    ) -> np.ndarray:
    """The ceiling seen from below: u = x, v = y (row 0 at y_range[1])."""
    ppm = cfg.ppm / 2
    (x0, x1), (y0, y1) = x_range, y_range
    img = _canvas(x1 - x0, y1 - y0, ppm, (150, 150, 145))
    hpx = img.shape[0]

    def px(x: float, y: float) -> tuple[int, int]:
        return int(round((x - x0) * ppm)), int(round(hpx - (y - y0) * ppm))

    for x in np.arange(x0, x1, 0.25):  # corrugated deck
        cv2.line(img, px(x, y0), px(x, y1), (125, 125, 122), max(1, int(0.05 * ppm)))
    for y in np.arange(y0, y1, 6.0):  # cross beams
        cv2.rectangle(img, px(x0, y), px(x1, y + 0.3), (80, 80, 85), -1)
    for a in range(cfg.aisles):
        ax = a * cfg.pitch
        cv2.rectangle(img, px(ax - 1.3, y0), px(ax - 0.7, y1), (175, 175, 178), -1)  # duct
        for y in np.arange(y0, y1, 1.5):
            cv2.line(img, px(ax - 1.3, y), px(ax - 0.7, y), (120, 120, 125), 1)
        for dx, colour in ((cfg.width + 0.4, (40, 40, 160)), (cfg.width + 0.6, (60, 60, 60)), (0.3, (40, 120, 40))):
            cv2.line(img, px(ax + dx, y0), px(ax + dx, y1), colour, max(1, int(0.08 * ppm)))  # pipes
        on = lights_on(cfg, sweep, a)
        for i, y in enumerate(np.arange(cfg.light_spacing / 2, cfg.length, cfg.light_spacing)):
            c = (255, 255, 250) if on[i] else (95, 95, 95)
            cx = ax + cfg.width / 2
            cv2.rectangle(img, px(cx - 0.15, y - 0.6), px(cx + 0.15, y + 0.6), c, -1)
    img = _noise(img, seeded_rng(cfg.seed, 30, sweep), 4)
    return cv2.GaussianBlur(img, (3, 3), 0.7)


def floor_texture(cfg: SceneConfig, sweep: int, x_range: tuple[float, float], y_range: tuple[float, float]
                  ) -> np.ndarray:
    ppm = cfg.ppm / 2
    (x0, x1), (y0, y1) = x_range, y_range
    img = _canvas(x1 - x0, y1 - y0, ppm, (120, 125, 128))
    hpx = img.shape[0]

    def px(x: float, y: float) -> tuple[int, int]:
        return int(round((x - x0) * ppm)), int(round(hpx - (y - y0) * ppm))

    for a in range(cfg.aisles):
        ax = a * cfg.pitch
        for dx in (0.08, cfg.width - 0.08):
            cv2.line(img, px(ax + dx, y0), px(ax + dx, y1), (0, 200, 230), max(1, int(0.06 * ppm)))
    r = seeded_rng(cfg.seed, 40)
    for _ in range(int((x1 - x0) * (y1 - y0) / 4)):  # stains and cracks, permanent
        x, y = r.uniform(x0, x1), r.uniform(y0, y1)
        cv2.circle(img, px(x, y), int(r.uniform(0.05, 0.3) * ppm), (100, 105, 110), -1)
    return _noise(img, seeded_rng(cfg.seed, 41, sweep), 5)


def wall_texture(cfg: SceneConfig, kind: str, span: tuple[float, float]) -> np.ndarray:
    ppm = cfg.ppm / 3
    s0, s1 = span
    img = _canvas(s1 - s0, cfg.ceiling_height, ppm, (170, 175, 170))
    hpx = img.shape[0]

    def px(s: float, z: float) -> tuple[int, int]:
        return int(round((s - s0) * ppm)), int(round(hpx - z * ppm))

    for z in np.arange(0.6, cfg.ceiling_height, 0.6):
        cv2.line(img, px(s0, z), px(s1, z), (150, 155, 150), 1)
    cv2.rectangle(img, px(s0, 1.0), px(s1, 0), (90, 100, 110), -1)
    if kind == "front":  # door with exit sign
        d = s0 + (s1 - s0) * 0.35
        cv2.rectangle(img, px(d, 3.0), px(d + 2.5, 0), (110, 110, 100), -1)
        cv2.rectangle(img, px(d + 0.8, 3.5), px(d + 1.7, 3.15), (40, 170, 40), -1)
    elif kind == "back":  # a column and a dock door
        c = s0 + (s1 - s0) * 0.6
        cv2.rectangle(img, px(c, cfg.ceiling_height), px(c + 0.5, 0), (60, 60, 160), -1)
        cv2.rectangle(img, px(s0 + 1, 3.5), px(s0 + 4.5, 0), (140, 140, 140), -1)
    else:
        for s in np.arange(s0, s1, 7.0):
            cv2.rectangle(img, px(s, 5.0), px(s + 3.0, 4.0), (200, 210, 220), -1)  # windows
    return _noise(img, seeded_rng(cfg.seed, 50, ("back", "front", "side").index(kind)), 3)


def occluder_texture(cfg: SceneConfig, kind: str) -> np.ndarray:
    ppm = cfg.ppm
    if kind == "person":
        img = _canvas(0.5, 1.8, ppm, (0, 0, 0))
        h = img.shape[0]
        cv2.rectangle(img, (0, int(0.25 * h)), (img.shape[1], int(0.6 * h)), (40, 140, 230), -1)  # hi-vis vest
        cv2.rectangle(img, (0, int(0.6 * h)), (img.shape[1], h), (70, 50, 40), -1)
        cv2.circle(img, (img.shape[1] // 2, int(0.12 * h)), int(0.1 * ppm), (120, 150, 190), -1)
        return img
    img = _canvas(1.2, 2.2, ppm, (20, 190, 230))  # forklift
    cv2.rectangle(img, (int(0.1 * ppm), int(0.1 * ppm)), (int(1.1 * ppm), int(1.0 * ppm)), (30, 30, 30), 2)
    return img


# ------------------------------------------------------------------------------------ scene


class WarehouseScene:
    """The scene of one configuration; textures are built per (sweep) on first use and cached."""

    def __init__(self, cfg: SceneConfig) -> None:
        self.cfg = cfg
        self.camera = CAMERAS[cfg.camera]()
        self.rays, self.valid = self.camera.rays(cfg.size)
        self.geometry = self.camera.geometry(cfg.size)
        g = self.geometry
        v, u = np.mgrid[0:cfg.size, 0:cfg.size]
        rho = np.hypot(u - g.cx, v - g.cy) / g.r_outer
        self.vignette = (1.0 - 0.35 * np.clip(rho, 0, 1) ** 4).astype(np.float32)[..., None]
        self._sweep_cache: dict[int, tuple[np.ndarray, list[Plane]]] = {}
        self._solid: tuple[int, np.ndarray, np.ndarray] | None = None  # LiDAR geometry of one day

    # -- geometry of the box
    @property
    def x_range(self) -> tuple[float, float]:
        c = self.cfg
        return (-c.shelf_depth - c.side_gap, (c.aisles - 1) * c.pitch + c.width + c.shelf_depth + c.side_gap)

    @property
    def y_range(self) -> tuple[float, float]:
        return (-self.cfg.end_gap, self.cfg.length + self.cfg.end_gap)

    def planes(self, sweep: int) -> tuple[np.ndarray, list[Plane]]:
        """The texture atlas and the planes of the scene on day ``sweep``."""
        if sweep in self._sweep_cache:
            return self._sweep_cache[sweep]
        c = self.cfg
        xr, yr = self.x_range, self.y_range
        H = c.ceiling_height
        planes = [
            Plane("z", H, "x", xr, "y", yr, ceiling_texture(c, sweep, xr, yr), c.ppm / 2),
            Plane("z", 0.0, "x", xr, "y", yr, floor_texture(c, sweep, xr, yr), c.ppm / 2),
            Plane("y", yr[0], "x", xr, "z", (0, H), wall_texture(c, "back", xr), c.ppm / 3),
            Plane("y", yr[1], "x", xr, "z", (0, H), wall_texture(c, "front", xr), c.ppm / 3),
            Plane("x", xr[0], "y", yr, "z", (0, H), wall_texture(c, "side", yr), c.ppm / 3),
            Plane("x", xr[1], "y", yr, "z", (0, H), wall_texture(c, "side", yr), c.ppm / 3),
        ]
        for a in range(c.aisles):
            for face, x in ((0, a * c.pitch), (1, a * c.pitch + c.width)):
                planes.append(Plane("x", x, "y", (0.0, c.length), "z", (0.0, H), shelf_texture(c, a, face, sweep),
                                    c.ppm))
        for kind in ("person", "forklift"):
            t = occluder_texture(c, kind)
            planes.append(Plane("y", np.inf, "x", (0, 0), "z", (0, t.shape[0] / c.ppm), t, c.ppm))
        atlas = self._atlas(planes)
        self._sweep_cache = {sweep: (atlas, planes)}  # one day at a time keeps memory flat
        return atlas, planes

    @staticmethod
    def _atlas(planes: list[Plane]) -> np.ndarray:
        pad = 4
        width = max(p.texture.shape[1] for p in planes) + 2 * pad
        height = sum(p.texture.shape[0] + 2 * pad for p in planes)
        atlas = np.zeros((height, width, 3), np.uint8)
        row = 0
        for p in planes:
            h, w = p.texture.shape[:2]
            atlas[row + pad: row + pad + h, pad: pad + w] = p.texture
            p.offset = (row + pad, pad)
            row += h + 2 * pad
        return atlas

    def render(self, x: float, y: float, heading: float, sweep: int, rng: np.random.Generator | None = None,
               occluder: tuple[str, float, float] | None = None, tilt: tuple[float, float] = (0.0, 0.0),
               dz: float = 0.0, image_gain: np.ndarray | None = None, noise: float | None = None,
               motion_blur: float | None = None) -> np.ndarray:
        """Render the camera image (BGR uint8 ``[size, size, 3]``) at map pose (x, y, heading).

        Args:
            sweep: the day; decides box contents, lights and (with ``rng``) exposure.
            rng: draws sensor noise and nuisances; None renders noise-free.
            occluder: ``(kind, x, y)`` of a person or forklift standing in the aisle.
            tilt: camera tilt about its x and y axes, degrees (the robot's suspension).
            dz: camera height change, metres.
            image_gain: per-image BGR gain on top of the day's exposure and white balance (auto exposure).
            noise, motion_blur: this image's sensor noise (grey levels) and chance of motion blur
                (default: the scene's ``noise`` and ``motion_blur``).
        """
        c = self.cfg
        atlas, planes = self.planes(sweep)
        map_x, map_y = self._cast(planes, x, y, heading, occluder, tilt, dz)
        size = c.size
        img = cv2.remap(atlas, map_x.reshape(size, size), map_y.reshape(size, size), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        gain: np.ndarray = np.ones(3, np.float32)
        if rng is not None or sweep != 0:
            day = seeded_rng(c.seed, 60, sweep)
            gain = (1 + day.uniform(-c.exposure, c.exposure)) * (1 + day.uniform(-c.white_balance, c.white_balance, 3))
        if image_gain is not None:
            gain = gain * np.asarray(image_gain, np.float32)
        out = img.astype(np.float32) * (self.vignette * gain.astype(np.float32))
        noise = c.noise if noise is None else noise
        if rng is not None and noise > 0:
            out += rng.normal(0, noise, out.shape[:2])[..., None].astype(np.float32)
        out = np.clip(out, 0, 255).astype(np.uint8)
        motion_blur = c.motion_blur if motion_blur is None else motion_blur
        if rng is not None and motion_blur > 0 and rng.random() < motion_blur:
            out = _motion_blur(out, rng)
        if c.camera == "catadioptric":
            _draw_camera_reflection(out, self.geometry)
        out.reshape(-1, 3)[~self.valid] = 0
        if c.camera == "catadioptric":
            _draw_camera_reflection(out, self.geometry)
        return out

    def _cast(self, planes: list[Plane], x: float, y: float, heading: float,
              occluder: tuple[str, float, float] | None, tilt: tuple[float, float], dz: float
              ) -> tuple[np.ndarray, np.ndarray]:
        """Each pixel's ray cast from the pose to the nearest plane: its texture atlas coordinates
        (``map_x``, ``map_y`` for ``cv2.remap``; -10 where it hits nothing)."""
        c = self.cfg
        d = self.rays
        if tilt != (0.0, 0.0):
            a, b = np.deg2rad(tilt[0]), np.deg2rad(tilt[1])
            rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
            ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
            d = (d @ (ry @ rx).T).astype(np.float32)
        h = np.deg2rad(heading)
        ch, sh = np.cos(h), np.sin(h)
        dx = d[:, 0] * ch - d[:, 1] * sh
        dy = d[:, 0] * sh + d[:, 1] * ch
        dirs = (dx, dy, d[:, 2])
        origin = (x, y, c.camera_height + dz)
        n = d.shape[0]
        best_t = np.full(n, np.inf, np.float32)
        map_x = np.full(n, -10.0, np.float32)
        map_y = np.full(n, -10.0, np.float32)
        for p in planes:
            if p.value == np.inf:  # occluder slot
                if occluder is None or not p.texture.shape or occluder[0] not in ("person", "forklift"):
                    continue
                kind, ox, oy = occluder
                wdt = p.texture.shape[1] / c.ppm
                if (kind == "person") != (p.texture.shape[1] / c.ppm < 0.8):
                    continue
                pv = Plane("y", oy, "x", (ox - wdt / 2, ox + wdt / 2), "z", p.v_range, p.texture, p.ppm, p.offset)
            else:
                pv = p
            ai = AXES[pv.axis]
            comp = dirs[ai]
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (pv.value - origin[ai]) / comp
            ok = (t > 1e-4) & (t < best_t)
            ui, vi = AXES[pv.u_axis], AXES[pv.v_axis]
            uu = origin[ui] + t * dirs[ui]
            vv = origin[vi] + t * dirs[vi]
            ok &= (uu >= pv.u_range[0]) & (uu <= pv.u_range[1]) & (vv >= pv.v_range[0]) & (vv <= pv.v_range[1])
            if not ok.any():
                continue
            best_t[ok] = t[ok]
            map_x[ok] = pv.offset[1] + (uu[ok] - pv.u_range[0]) * pv.ppm - 0.5
            map_y[ok] = pv.offset[0] + (pv.v_range[1] - vv[ok]) * pv.ppm - 0.5
        return map_x, map_y


def _motion_blur(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    k = int(rng.integers(3, 8))
    kernel = np.zeros((k, k), np.float32)
    kernel[k // 2, :] = 1.0 / k
    m = cv2.getRotationMatrix2D((k / 2 - 0.5, k / 2 - 0.5), float(rng.uniform(0, 180)), 1.0)
    rotated = np.asarray(cv2.warpAffine(kernel, m, (k, k)), dtype=np.float32)
    return cv2.filter2D(img, -1, rotated / max(float(rotated.sum()), 1e-6))


def _draw_camera_reflection(img: np.ndarray, g) -> None:  # type: ignore[no-untyped-def]
    c = (int(round(g.cx)), int(round(g.cy)))
    cv2.circle(img, c, int(g.r_inner), (25, 25, 25), -1, cv2.LINE_AA)
    cv2.circle(img, c, int(g.r_inner * 0.75), (70, 70, 70), max(1, int(g.r_inner * 0.08)), cv2.LINE_AA)
    cv2.circle(img, c, int(g.r_inner * 0.35), (10, 10, 10), -1, cv2.LINE_AA)


# ------------------------------------------------------------------------------------ data set


def n_test_sweeps(sweeps: int) -> int:
    """Held-out sweeps: 3 of 11 as in the seed protocol, at least 1 when there are 2 or more."""
    return 0 if sweeps < 2 else max(1, int(round(sweeps * 3 / 11)))


def query_day(cfg: SceneConfig, sweep: int) -> int:
    """The day id a held-out sweep's images are rendered on (its boxes and lights)."""
    return QUERY_DAY + sweep if cfg.queries == "robot" else sweep


def query_poses(cfg: SceneConfig, sweep: int) -> list[dict[str, object]]:
    """The robot queries of held-out sweep ``sweep``: ``query_count`` (default as many as the grid has
    points), at poses the
    references never had. Positions uniform over the area the reference grid covers (anywhere
    between grid points: up to half a cell and more from the nearest reference); headings along
    the aisle in either driving direction with ``query_yaw_sigma`` of wobble, or, for a share
    ``query_turns``, any heading (turning); camera tilt and height from the suspension; a
    per-image exposure / white-balance change; occluders, motion blur and noise by the ``query_*``
    chances. The day is :func:`query_day` (its own boxes and a bank of lights off)."""
    grid = cfg.grid()
    out: list[dict[str, object]] = []
    margin = FOOT / 2
    day = query_day(cfg, sweep)
    for i in range(cfg.query_count or cfg.aisles * cfg.rows * cfg.cols):
        r = seeded_rng(cfg.seed, 75, sweep, i)
        a = int(r.integers(cfg.aisles))
        x = a * cfg.pitch + float(r.uniform(margin, cfg.width - margin))
        y = float(r.uniform(margin, cfg.length - margin))
        if r.random() < cfg.query_turns:
            heading = float(r.uniform(0, 360))
        else:
            heading = (180.0 * int(r.integers(2)) + float(r.normal(0, cfg.query_yaw_sigma))) % 360.0
        tilt = tuple(float(v) for v in np.clip(r.normal(0, cfg.query_tilt, 2), -3.0, 3.0))
        dz = float(np.clip(r.normal(0, cfg.query_height), -0.05, 0.05))
        gain = (1 + r.uniform(-cfg.query_exposure, cfg.query_exposure)) * (
            1 + r.uniform(-cfg.query_white_balance, cfg.query_white_balance, 3))
        _, giy = cell_index(x, y, grid)
        out.append({
            "path": f"sweep_{sweep:02d}/q{i:04d}.jpg", "x": round(x, 4), "y": round(y, 4),
            "heading": round(heading, 3), "cell": cell_id(x, y, grid)[0],
            "section": str(a * cfg.sections + int(section_of(giy, cfg.rows, cfg.sections))),
            "sweep": sweep, "split": "test", "aisle": a,
            "_seed": [cfg.seed, 76, sweep, i], "_sweep": day,
            "_query": {"tilt": tilt, "dz": dz, "gain": [float(g) for g in gain]},
        })
    return out


TUNE_SWEEP = 100  # tuning day t is rendered as held-out sweep TUNE_SWEEP + t: its own poses, boxes and lights


def tuning_poses(cfg: SceneConfig, days: int) -> list[dict[str, object]]:
    """Robot queries on ``days`` tuning days (``split=tune``, ``tune_TT/qNNNN.jpg``): drawn as the test sweeps'
    (:func:`query_poses`, the same kinds of pose, light and image change) but from streams and days of their own,
    so a default or a calibration chosen on them is reported on the test days without having seen them."""
    if days and cfg.queries != "robot":
        raise OptionError("tuning days are robot queries; use --queries robot, or render no tuning days")
    out = []
    for t in range(days):
        for p in query_poses(cfg, TUNE_SWEEP + t):
            out.append({**p, "path": f"tune_{t:02d}/" + str(p["path"]).split("/", 1)[1], "split": "tune"})
    return out


def labelled_poses(cfg: SceneConfig, sweeps: int) -> list[dict[str, object]]:
    """One pose per grid point per training sweep, with the noise of that day; the held-out sweeps
    are :func:`query_poses` (``queries="robot"``) or the grid again (``"grid"``)."""
    grid = cfg.grid()
    out = []
    n_test = n_test_sweeps(sweeps)
    for s in range(sweeps):
        if s >= sweeps - n_test and cfg.queries == "robot":
            out += query_poses(cfg, s)
            continue
        for a in range(cfg.aisles):
            for iy in range(cfg.rows):
                for ix in range(cfg.cols):
                    r = seeded_rng(cfg.seed, 70, s, a, iy, ix)
                    nx = float(np.clip(r.normal(0, cfg.pose_sigma), -0.1, 0.1))
                    ny = float(np.clip(r.normal(0, cfg.pose_sigma), -0.1, 0.1))
                    x = a * cfg.pitch + (ix + 0.5) * FOOT + nx
                    y = (iy + 0.5) * FOOT + ny
                    heading = float(r.normal(0, cfg.heading_sigma)) % 360.0
                    _, giy = cell_index(x, y, grid)
                    out.append({
                        "path": f"sweep_{s:02d}/a{a}_r{iy:02d}_c{ix}.jpg", "x": round(x, 4), "y": round(y, 4),
                        "heading": round(heading, 3), "cell": cell_id(x, y, grid)[0],
                        "section": str(a * cfg.sections + int(section_of(giy, cfg.rows, cfg.sections))),
                        "sweep": s, "split": "test" if s >= sweeps - n_test else "train", "aisle": a,
                        "_seed": [cfg.seed, 71, s, a, iy, ix], "_sweep": s,
                    })
    return out




def unlabelled_poses(cfg: SceneConfig, n: int, days: int = 4) -> list[dict[str, object]]:
    """Unlabelled poses on ``days`` extra days unlike the labelled sweeps.

    ``cfg.drives``:

    - ``aisle`` (default): how a robot drives an aisle. Most images are taken driving along
      it, in either direction with equal odds (heading 0 or 180 plus Gaussian yaw noise of
      ``drive_yaw_sigma`` degrees), across the aisle's width (lanes) anywhere along it; a share
      ``drive_turns`` is taken while turning (any heading) within 1.5 m of the aisle's ends.
    - ``uniform``: positions anywhere in the aisles and any heading.
    """
    if not 0 <= cfg.drive_turns <= 1 or cfg.drive_yaw_sigma < 0:
        raise PlacerecError("drive_turns must lie in [0, 1] and drive_yaw_sigma be >= 0")
    r = seeded_rng(cfg.seed, 80)
    out = []
    for i in range(n):
        a = int(r.integers(cfg.aisles))
        x = a * cfg.pitch + float(r.uniform(0.05, cfg.width - 0.05))
        if cfg.drives == "uniform":
            y = float(r.uniform(0.0, cfg.length))
            heading = float(r.uniform(0, 360))
        elif r.random() < cfg.drive_turns:
            end = min(1.5, cfg.length / 2)
            y = float(r.uniform(0.0, end)) if r.random() < 0.5 else float(r.uniform(cfg.length - end, cfg.length))
            heading = float(r.uniform(0, 360))
        else:
            y = float(r.uniform(0.0, cfg.length))
            heading = (180.0 * int(r.integers(2)) + float(r.normal(0, cfg.drive_yaw_sigma))) % 360.0
        out.append({"path": f"unlabelled/u{i:05d}.jpg", "x": round(x, 4), "y": round(y, 4),
                    "heading": round(heading, 3), "_seed": [cfg.seed, 81, i],
                    "_sweep": 1000 + i % max(1, days)})
    return out


def drive_poses(cfg: SceneConfig, sequences: int, frames: int, sweeps: int, training_days: bool = False,
                tuning_days: int = 0) -> list[dict[str, object]]:
    """Continuous drives with ground truth and noisy wheel odometry (``sequences/``; with
    ``training_days``, ``drives/``: on the training sweeps' days, without kidnaps, from another
    random stream: the unlabelled drives ``placerec adapt`` learns from; with ``tuning_days``,
    ``tune_sequences/``: drives like ``sequences/`` on the tuning days of :func:`tuning_poses`, from
    a stream of their own, to choose a tracker's settings on).

    Each drive is a unicycle at ``drive_speed`` (``drive_rate`` frames per second) driving to
    waypoints at alternate ends of the aisle in random lanes, turning at most
    ``drive_turn_rate``. Days: the held-out sweeps in turn (their boxes and lights), so a drive
    is a held-out query sequence for an index of the training sweeps; with no held-out sweep (one sweep) a
    day of their own, never the references'. Wheel odometry integrates
    the true motion with a per-drive distance scale error (``odom_scale_sigma``), random error
    per metre (``odom_noise``), heading drift per metre (``odom_yaw_bias``) and heading noise per
    frame (``odom_yaw_noise``); its frame is the world's at the drive's start. ``kidnaps`` times
    per drive (in its second half), the robot is carried at least a third of the aisle away:
    that frame has ``kidnap=1`` and the odometry does not move. With ``drive_speed_jitter`` the speed
    is ``drive_speed`` times a smooth random factor (an AR(1) process with correlation 0.9 per frame
    and standard deviation ``drive_speed_jitter``, clipped to 0..2): the robot speeds up, slows down
    and stops (from another random stream, so a steady drive's poses are unchanged).

    Headings: degrees counter-clockwise, 0 = +y, so forward is ``(-sin h, cos h)``.
    """
    if frames < 2 or sequences < 0:
        raise PlacerecError(f"need >= 2 frames per sequence, got {frames}")
    if cfg.drive_speed_jitter < 0:
        raise PlacerecError(f"drive_speed_jitter must be >= 0, got {cfg.drive_speed_jitter}")
    n_test = n_test_sweeps(sweeps)
    days = (list(range(sweeps - n_test)) or [0] if training_days
            else [query_day(cfg, TUNE_SWEEP + t) for t in range(tuning_days)] if tuning_days
            else [query_day(cfg, s) for s in range(sweeps - n_test, sweeps)] or [query_day(cfg, sweeps)])
    # held out without held-out sweeps (one sweep): a day of their own, never the references' (issue #44)
    folder, stream, kidnaps = (("drives", 92, 0) if training_days else ("tune_sequences", 94, cfg.kidnaps)
                               if tuning_days else ("sequences", 90, cfg.kidnaps))
    grid = cfg.grid()
    dt = 1.0 / cfg.drive_rate
    out: list[dict[str, object]] = []
    margin = min(0.6, cfg.length / 4)
    for q in range(sequences):
        d = _Drive(cfg, seeded_rng(cfg.seed, stream, q), margin, frames, kidnaps,
                   seeded_rng(cfg.seed, stream + 7, q) if cfg.drive_speed_jitter > 0 else None)
        day = days[q % len(days)]
        for f in range(frames):
            kidnap = f in d.kid
            if f > 0 and kidnap:
                d.carry()
            elif f > 0:
                d.drive(dt)
            _, giy = cell_index(d.x, d.y, grid)
            out.append({
                "path": f"{folder}/seq{q:02d}/f{f:05d}.jpg", "x": round(d.x, 4), "y": round(d.y, 4),
                "heading": round(d.h, 3), "cell": cell_id(d.x, d.y, grid)[0],
                "section": str(d.aisle * cfg.sections + int(section_of(giy, cfg.rows, cfg.sections))),
                "sequence": f"seq{q:02d}", "timestamp": round(f * dt, 4), "x_odom": round(d.ox, 4),
                "y_odom": round(d.oy, 4), "heading_odom": round(d.oh, 3), "kidnap": int(kidnap), "day": day,
                "_seed": [cfg.seed, stream + 1, q, f], "_sweep": day,
            })
    return out


class _Drive:
    """One drive of :func:`drive_poses`: the true pose, the waypoint, the wheel odometry's pose and the
    random streams, in the order the draws were always made (the data sets stay the same)."""

    def __init__(self, cfg: SceneConfig, r: np.random.Generator, margin: float, frames: int, kidnaps: int,
                 jitter: np.random.Generator | None) -> None:
        self.cfg, self.r, self.margin, self.jitter, self.z = cfg, r, margin, jitter, 0.0
        self.aisle = int(r.integers(cfg.aisles))
        self.x0 = self.aisle * cfg.pitch
        up = bool(r.integers(2))
        self.x, self.y = self.lane(), margin if up else cfg.length - margin
        self.h = 0.0 if up else 180.0
        self.target = (self.lane(), cfg.length - margin if up else margin)
        self.scale = 1 + float(r.normal(0, cfg.odom_scale_sigma))
        self.bias = cfg.odom_yaw_bias * (1 if r.random() < 0.5 else -1)
        self.ox, self.oy, self.oh = self.x, self.y, self.h
        self.kid = set(int(k) for k in r.choice(np.arange(frames // 2, frames), size=min(kidnaps, frames // 2),
                                               replace=False)) if kidnaps > 0 else set()

    def lane(self) -> float:
        return self.x0 + float(self.r.uniform(0.25, self.cfg.width - 0.25))

    def carry(self) -> None:
        """A kidnap: carried at least a third of the aisle away; the odometry sees nothing."""
        cfg, r, margin = self.cfg, self.r, self.margin
        for _ in range(100):
            ny = float(r.uniform(margin, cfg.length - margin))
            if abs(ny - self.y) >= cfg.length / 3:
                break
        else:  # a short aisle with the robot near its middle: the farther end
            ny = margin if self.y - margin > cfg.length - margin - self.y else cfg.length - margin
        self.x, self.y, self.h = self.lane(), ny, float(r.uniform(0, 360))
        self.target = (self.lane(), cfg.length - margin if r.random() < 0.5 else margin)

    def drive(self, dt: float) -> None:
        """One frame towards the waypoint (a new one when reached), and the wheel odometry of it."""
        cfg, r = self.cfg, self.r
        want = np.rad2deg(np.arctan2(-(self.target[0] - self.x), self.target[1] - self.y))
        turn = float(np.clip((want - self.h + 180) % 360 - 180, -cfg.drive_turn_rate * dt, cfg.drive_turn_rate * dt))
        ds = cfg.drive_speed * dt * (0.5 if abs(turn) > 0.5 * cfg.drive_turn_rate * dt else 1.0)
        if self.jitter is not None:
            self.z = 0.9 * self.z + float(np.sqrt(1 - 0.81) * self.jitter.normal())
            ds *= float(np.clip(1.0 + cfg.drive_speed_jitter * self.z, 0.0, 2.0))
        self.h = (self.h + turn) % 360
        hr = np.deg2rad(self.h)
        self.x = float(np.clip(self.x - np.sin(hr) * ds, self.x0 + 0.1, self.x0 + cfg.width - 0.1))
        self.y = float(np.clip(self.y + np.cos(hr) * ds, 0.1, cfg.length - 0.1))
        if np.hypot(self.target[0] - self.x, self.target[1] - self.y) < 0.3:
            self.target = (self.lane(), self.margin if self.target[1] > cfg.length / 2 else cfg.length - self.margin)
        # wheel odometry: measured distance and turn, integrated in the odometry frame
        ds_o = ds * self.scale + float(r.normal(0, cfg.odom_noise * np.sqrt(ds)))
        self.oh = (self.oh + turn + self.bias * ds + float(r.normal(0, cfg.odom_yaw_noise))) % 360
        ohr = np.deg2rad(self.oh)
        self.ox += -np.sin(ohr) * ds_o
        self.oy += np.cos(ohr) * ds_o


_worker_scene: WarehouseScene | None = None


def _init_worker(cfg_dict: dict[str, object]) -> None:
    global _worker_scene
    cv2.setNumThreads(1)
    _worker_scene = WarehouseScene(SceneConfig(**cfg_dict))  # type: ignore[arg-type]


def sensor_set(cfg: SceneConfig) -> set[str]:
    """The sensors ``cfg.sensors`` names (``camera`` always renders: a sample's path is its image)."""
    from placerec.synth.sensors import SENSORS

    names = {n.strip() for n in cfg.sensors.split(",") if n.strip()}
    bad = sorted(names - set(SENSORS))
    if bad:
        raise PlacerecError(f"--sensors: unknown {', '.join(bad)}; known: {', '.join(SENSORS)}")
    return names | {"camera"}


def lidar_path(pose: dict[str, object]) -> str:
    return "lidar/" + str(pose["path"]).rsplit(".", 1)[0] + ".npz"


def _write_lidar(scene: WarehouseScene, pose: dict[str, object], out_dir: Path) -> None:
    from placerec.core.io import atomic_path
    from placerec.synth import sensors

    cfg, sweep = scene.cfg, int(pose["_sweep"])  # type: ignore[call-overload]
    if scene._solid is None or scene._solid[0] != sweep:
        scene._solid = (sweep, *sensors.solid_boxes(cfg, sweep))
    _, boxes, refl = scene._solid
    room = (*scene.x_range, *scene.y_range, 0.0, cfg.ceiling_height)
    rng = np.random.default_rng([*pose["_seed"], 92])  # type: ignore[misc]
    sweep_ = sensors.lidar_sweep(cfg, boxes, refl, room, float(pose["x"]), float(pose["y"]),  # type: ignore[arg-type]
                                 float(pose["heading"]), rng)  # type: ignore[arg-type]
    path = out_dir / lidar_path(pose)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, durable=False) as tmp, tmp.open("wb") as fh:  # synced once, before scene.json says
        np.savez_compressed(fh, range=sweep_["range"], intensity=sweep_["intensity"], points=sweep_["points"])


def radio_readings(cfg: SceneConfig, scene: WarehouseScene, poses: list[dict[str, object]], names: set[str]) -> None:
    """Add the ``uwb`` and ``mmwave`` columns (semicolon-separated, empty = missing) to ``poses``."""
    from placerec.synth import sensors

    ua = sensors.uwb_anchors(cfg, scene.x_range, scene.y_range)
    ma = sensors.mmwave_anchors(cfg, scene.x_range, scene.y_range)
    for p in poses:
        rng = np.random.default_rng([*p["_seed"], 91])  # type: ignore[misc]
        x, y, day = float(p["x"]), float(p["y"]), int(p["_sweep"])  # type: ignore[arg-type, call-overload]
        if "uwb" in names:  # each radio's blocked links from a stream of its own
            p["uwb"] = _join(sensors.uwb_reading(cfg, ua, x, y, rng, day,
                                                 np.random.default_rng([*p["_seed"], 93])), 3)  # type: ignore[misc]
        if "mmwave" in names:
            p["mmwave"] = _join(sensors.mmwave_reading(cfg, ma, x, y, rng, day,
                                                       np.random.default_rng([*p["_seed"], 97])), 1)  # type: ignore[misc]


def _join(values: np.ndarray, decimals: int) -> str:
    return ";".join("" if np.isnan(v) else f"{v:.{decimals}f}" for v in values)


def _render_one(scene: WarehouseScene, pose: dict[str, object], out_dir: Path, quality: int) -> None:
    cfg = scene.cfg
    if pose.get("lidar") and not (out_dir / lidar_path(pose)).is_file():
        _write_lidar(scene, pose, out_dir)
    if (out_dir / str(pose["path"])).is_file() and not pose.get("_overwrite"):
        return
    rng = np.random.default_rng(pose["_seed"])  # type: ignore[arg-type]
    occ = None
    if cfg.occluders > 0 and rng.random() < cfg.occluders:
        kind = "person" if rng.random() < 0.7 else "forklift"
        ox = float(pose["x"]) + float(rng.uniform(-0.5, 0.5))  # type: ignore[arg-type]
        oy = float(pose["y"]) + float(rng.choice([-1, 1]) * rng.uniform(1.0, 4.0))  # type: ignore[arg-type]
        occ = (kind, ox, oy)
    q: dict[str, Any] = pose.get("_query") or {}  # type: ignore[assignment]
    if q and cfg.query_occluders > 0 and rng.random() < cfg.query_occluders:
        kind = "person" if rng.random() < 0.6 else "forklift"
        ox = float(pose["x"]) + float(rng.uniform(-0.5, 0.5))  # type: ignore[arg-type]
        oy = float(pose["y"]) + float(rng.choice([-1, 1]) * rng.uniform(0.8, 3.0))  # type: ignore[arg-type]
        occ = (kind, ox, oy)
    img = scene.render(float(pose["x"]), float(pose["y"]), float(pose["heading"]),  # type: ignore[arg-type]
                       int(pose["_sweep"]), rng, occ,  # type: ignore[call-overload]
                       **({"tilt": tuple(q["tilt"]), "dz": q["dz"], "image_gain": np.asarray(q["gain"]),
                           "noise": cfg.query_noise, "motion_blur": cfg.query_motion_blur} if q else {}))
    path = out_dir / str(pose["path"])
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    from placerec.core.io import atomic_path

    with atomic_path(path, durable=False) as tmp:  # synced once, before scene.json says complete
        tmp.write_bytes(buf.tobytes())


def _render_chunk(args: tuple[list[dict[str, object]], str, int]) -> int:
    poses, out_dir, quality = args
    assert _worker_scene is not None
    for p in poses:
        _render_one(_worker_scene, p, Path(out_dir), quality)
    return len(poses)


def render_dataset(out_dir: str | Path, cfg: SceneConfig = SceneConfig(), sweeps: int = 11,
                   unlabelled: int = 2000, workers: int = 1, quality: int = 92, overwrite: bool = False,
                   sequences: int = 0, sequence_frames: int = 300, adapt_drives: int = 0,
                   tuning_days: int = 0) -> Path:
    """Write the labelled sweeps, the unlabelled drives, ``manifest.csv``, ``unlabelled/manifest.csv``,
    ``camera.json`` and ``README.txt`` to ``out_dir``; with ``sequences``, that many continuous
    drives of ``sequence_frames`` frames with odometry (:func:`drive_poses`) in
    ``sequences/manifest.csv``; with ``adapt_drives``, that many continuous drives on the training
    days in ``drives/manifest.csv`` with only what a robot knows unlabelled (image, sequence,
    timestamp, wheel odometry: no position), for ``placerec adapt``; with ``tuning_days``, that many
    days of robot queries apart from the test days (``split=tune`` rows of ``manifest.csv``,
    :func:`tuning_poses`) and, with ``sequences``, as many drives on them (``tune_sequences/``), to
    choose defaults and calibrations on. Same config and seed: byte-identical files.

    Images already on disk are kept unless ``overwrite`` (re-running completes an interrupted run).
    """
    out = Path(out_dir)
    cfg_dict = asdict(cfg)
    if tuning_days < 0 or (tuning_days and sweeps > TUNE_SWEEP):
        raise OptionError(f"--tuning-days {tuning_days}: needs 0 or more, and at most {TUNE_SWEEP} sweeps beside them")
    tuning_poses(cfg, min(tuning_days, 1))  # refused (robot queries only) before anything is written
    settings: dict[str, Any] = {**cfg_dict, "sweeps": sweeps, "unlabelled": unlabelled, "sequences": sequences,
                "sequence_frames": sequence_frames if sequences or adapt_drives else 0, "adapt_drives": adapt_drives,
                **({"tuning_days": tuning_days} if tuning_days else {})}  # absent: the data sets made before it
    if sensor_set(cfg) & {"uwb", "mmwave"}:
        from placerec.synth.sensors import RADIO_DAY_REASONS

        settings["radio_day_reasons"] = RADIO_DAY_REASONS  # why each day effect has its value
    if claim_dataset(out, settings, overwrite):  # an earlier data set of other settings, only its own files
        delete_dataset(out, json.loads((out / "scene.json").read_text()))
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "scene.json", {**settings, "complete": False})  # first: the folder is a data set being made
    names = sensor_set(cfg)
    labelled = labelled_poses(cfg, sweeps) + tuning_poses(cfg, tuning_days)
    unl = unlabelled_poses(cfg, unlabelled)
    seq = drive_poses(cfg, sequences, sequence_frames, sweeps) if sequences else []
    seq += drive_poses(cfg, adapt_drives, sequence_frames, sweeps, training_days=True) if adapt_drives else []
    seq += drive_poses(cfg, sequences, sequence_frames, sweeps, tuning_days=tuning_days) if sequences and tuning_days \
        else []
    if names & {"uwb", "mmwave"}:
        radio_readings(cfg, WarehouseScene(cfg), labelled + seq, names)
    if "lidar" in names:
        for p in labelled + seq:
            p["lidar"] = lidar_path(p)
    for p in labelled + unl + seq:
        p["_overwrite"] = overwrite
    _render_all([p for p in labelled + unl + seq if overwrite or not (out / str(p["path"])).is_file()
                 or (p.get("lidar") and not (out / str(p["lidar"])).is_file())], cfg_dict, out, quality, workers)
    _write_tables(out, cfg, names, labelled, unl, seq)
    write_text(out / "README.txt", _readme(cfg, sweeps, unlabelled, len(labelled), sequences, sequence_frames,
                                           adapt_drives, tuning_days))  # (with the tuning rows)
    if hasattr(os, "sync"):
        os.sync()  # the images (written without a sync each) are on the disk before the data set says complete
    write_json(out / "scene.json", {**settings, "complete": True})  # last: the data set is whole
    return out


def _render_all(todo: list[dict[str, object]], cfg_dict: dict[str, object], out: Path, quality: int,
                workers: int) -> None:
    """Render the poses ``todo`` (in worker processes where there are several chunks), a progress bar over
    them all; chunks of one day each, so a worker builds a day's textures once."""
    # group by day so each worker builds a day's textures once
    todo.sort(key=lambda p: (int(p["_sweep"]), str(p["path"])))  # type: ignore[call-overload]
    chunks: list[list[dict[str, object]]] = []
    for p in todo:
        if not chunks or len(chunks[-1]) >= 64 or chunks[-1][0]["_sweep"] != p["_sweep"]:
            chunks.append([])
        chunks[-1].append(p)
    bar = progress.track(range(len(todo)), total=len(todo), desc="rendering")
    if workers > 1 and len(chunks) > 1:
        from placerec.core.workers import worker_context  # never a plain fork (see placerec.core.workers)

        with ProcessPoolExecutor(workers, mp_context=worker_context(), initializer=_init_worker,
                                 initargs=(cfg_dict,)) as ex:
            for n in ex.map(_render_chunk, [(ch, str(out), quality) for ch in chunks]):
                for _ in range(n):
                    next(bar, None)
    else:
        _init_worker(cfg_dict)
        for ch in chunks:
            _render_chunk((ch, str(out), quality))
            for _ in range(len(ch)):
                next(bar, None)
    for _ in bar:
        pass


def _write_tables(out: Path, cfg: SceneConfig, names: set[str], labelled: list[dict[str, object]],
                  unl: list[dict[str, object]], seq: list[dict[str, object]]) -> None:
    """The manifests (references and queries, unlabelled images, drives) and their ``camera.json``."""
    extra = [n for n in ("uwb", "mmwave", "lidar") if n in names]
    cols = ["path", "x", "y", "heading", "cell", "section", "sweep", "split", "aisle", *extra]
    write_manifest(out / "manifest.csv", labelled, cols)  # type: ignore[arg-type]
    if unl:
        ucols = ["path", "x", "y", "heading"]
        write_manifest(out / "unlabelled" / "manifest.csv",
                       [{**p, "path": str(p["path"]).split("/", 1)[1]} for p in unl], ucols)
    geo = CAMERAS[cfg.camera]().geometry(cfg.size)
    drive_cols = ["path", "x", "y", "heading", "cell", "section", "sequence", "timestamp", "x_odom", "y_odom",
                  "heading_odom", "kidnap", "day", *extra]
    for folder, cols_ in (("sequences", drive_cols), ("tune_sequences", drive_cols),
                          ("drives", ["path", "sequence", "timestamp", "x_odom", "y_odom", "heading_odom"])):
        rows = [p for p in seq if str(p["path"]).startswith(folder + "/")]
        if not rows:
            continue
        write_manifest(out / folder / "manifest.csv",
                       [{**p, "path": str(p["path"]).split("/", 1)[1],
                         **({"lidar": "../" + str(p["lidar"])} if p.get("lidar") else {})} for p in rows], cols_)
        write_json(out / folder / "camera.json", geo.to_dict())
    write_json(out / "camera.json", geo.to_dict())
    for_unl = out / "unlabelled" / "camera.json"
    if unl:
        write_json(for_unl, geo.to_dict())


DATASET_NAMES = ("README.txt", "camera.json", "manifest.csv", "preview.png", "sweep_*", "tune_*", "unlabelled",
                 "sequences", "tune_sequences", "drives", "lidar")


ADDED_LATER = {"query_count", "radio_outage", "radio_blocking", "uwb_body_bias", "mmwave_body_loss",
               "mmwave_day_shadowing"}  # fields a data set rendered before them lacks in its scene.json


def _is_scene(obj: dict) -> bool:
    return {f.name for f in fields(SceneConfig)} - ADDED_LATER <= set(obj)


DATASET = outputs.folder("data set", "scene.json", DATASET_NAMES, _is_scene)


def claim_dataset(out: Path, settings: dict[str, Any], overwrite: bool) -> bool:
    """The write-safety rule for ``synth warehouse OUT``: a new or empty folder; an earlier data set of
    the same settings, completed (its images on disk are kept, or all re-rendered with
    ``overwrite``); or, with ``overwrite``, an earlier data set of other settings, deleted and
    rendered anew (never mixed: old images beside new manifests). Returns True when the earlier
    data set must be deleted first.

    Raises:
        OptionError: ``out`` holds anything else, or a data set of other settings without ``overwrite``.
    """
    earlier = outputs.json_object(out / "scene.json") if out.is_dir() else None
    same = earlier is not None and {k: v for k, v in earlier.items() if k != "complete"} == json.loads(
        json.dumps(settings))
    if earlier is not None and _is_scene(earlier):
        extra = sorted(set(_files_under(out)) - dataset_files(earlier, out))
        if extra:  # the user's files among the data set's: neither completing nor replacing may touch them
            more = f" and {len(extra) - 3} more" if len(extra) > 3 else ""
            raise OptionError(f"{out}: holds files that are not the data set's ({', '.join(extra[:3])}{more}); move "
                              "them out, or render into a new folder")
        if not same and not overwrite:
            now = json.loads(json.dumps(settings))
            keys = [*now, *sorted(set(earlier) - set(now) - {"complete"})]  # a setting dropped counts too
            changed = [f"{k} {earlier.get(k, 'not set')!r} (now {now.get(k, 'not set')!r})" for k in keys
                       if earlier.get(k) != now.get(k)]
            more = f" and {len(changed) - 3} more" if len(changed) > 3 else ""
            raise OptionError(f"{out}: holds a data set rendered with other settings ({', '.join(changed[:3])}{more});"
                              " pass --overwrite to delete it and render anew, or name a new folder")
    outputs.claim(out, DATASET, overwrite=overwrite, continues=same, option="synth warehouse")
    return earlier is not None and not same


def _files_under(folder: Path) -> list[str]:
    """Every file (and link) under ``folder``, relative, bar an interrupted atomic write's temporaries."""
    return [str(p.relative_to(folder)) for p in folder.rglob("*")
            if (p.is_file() or p.is_symlink()) and not outputs.is_leftover(p.name)]


def dataset_files(settings: dict[str, Any], folder: Path) -> set[str]:
    """The files a data set rendered with ``settings`` (its scene.json) consists of, relative to its
    folder: every image and LiDAR sweep its poses name, its manifests, camera.json files, README,
    scene.json, and a preview sheet placerec drew. Nothing else in the folder is the data set's."""
    kw: dict[str, Any] = {f.name: tuple(v) if isinstance(v := settings[f.name], list) else v  # JSON lists: tuples
                          for f in fields(SceneConfig) if f.name in settings}
    cfg = SceneConfig(**kw)
    sweeps, frames = int(settings.get("sweeps", 0)), int(settings.get("sequence_frames", 0))
    tuning = int(settings.get("tuning_days", 0)) if cfg.queries == "robot" else 0  # (a refused render's: none)
    poses = (labelled_poses(cfg, sweeps) + tuning_poses(cfg, tuning)
             + unlabelled_poses(cfg, int(settings.get("unlabelled", 0))))
    if settings.get("sequences"):
        poses += drive_poses(cfg, int(settings["sequences"]), frames, sweeps)
        poses += drive_poses(cfg, int(settings["sequences"]), frames, sweeps, tuning_days=tuning) if tuning else []
    if settings.get("adapt_drives"):
        poses += drive_poses(cfg, int(settings["adapt_drives"]), frames, sweeps, training_days=True)
    own = {str(p["path"]) for p in poses}
    if "lidar" in sensor_set(cfg):
        own |= {lidar_path(p) for p in poses if not str(p["path"]).startswith("unlabelled/")}
    own |= {"README.txt", "camera.json", "manifest.csv", "scene.json"}
    own |= {f"{d}/{n}" for d in ("unlabelled", "sequences", "tune_sequences", "drives")
            for n in ("manifest.csv", "camera.json")}
    if outputs.is_figure(folder / "preview.png"):
        own.add("preview.png")
    return own


def delete_dataset(out: Path, settings: dict[str, Any]) -> None:
    """Delete the files of the data set in ``out`` (:func:`dataset_files`), then its emptied folders."""
    for rel in dataset_files(settings, out):
        (out / rel).unlink(missing_ok=True)
    for d in sorted((p for p in out.rglob("*") if p.is_dir()), key=lambda p: len(p.parts), reverse=True):
        if not any(d.iterdir()):
            d.rmdir()


def _drives_text(cfg: SceneConfig) -> str:
    if cfg.drives == "uniform":
        return "random poses (uniform position and heading)"
    return (f"drives along the aisle (both directions, yaw noise {cfg.drive_yaw_sigma} deg sigma, "
            f"{100 * cfg.drive_turns:.0f}% turning near the ends)")


def _readme(cfg: SceneConfig, sweeps: int, unlabelled: int, n_labelled: int, sequences: int = 0,
            frames: int = 0, adapt_drives: int = 0, tuning_days: int = 0) -> str:
    n_test = n_test_sweeps(sweeps)
    return (
        "placerec synthetic warehouse\n"
        "============================\n\n"
        f"{cfg.aisles} aisle(s) of {cfg.cols} x {cfg.rows} cells on a 1 ft grid ({cfg.width:.3f} m x "
        f"{cfg.length:.3f} m each), {cfg.sections} sections per aisle.\n"
        f"camera: {cfg.camera}, {cfg.size}x{cfg.size} px, {cfg.camera_height} m above the floor, looking up.\n"
        f"labelled: {n_labelled} images in {sweeps} sweeps{' and the tuning days' if tuning_days else ''} of the "
        f"{cfg.aisles * cfg.cols * cfg.rows} grid points"
        f" (manifest.csv); the last {n_test} sweep(s) are split=test"
        + (f": {cfg.query_count or 'as many as the grid has points:'} robot queries each, at poses the references "
           "never had (anywhere in the "
           f"aisle; driving either way with {cfg.query_yaw_sigma:g} deg of wobble, {100 * cfg.query_turns:.0f}% "
           f"turning; camera tilt {cfg.query_tilt:g} deg and height {100 * cfg.query_height:g} cm sigma), on days "
           f"of their own ({100 * cfg.query_light_bank:.0f}% of the lights off in one bank; per-image exposure "
           f"+-{100 * cfg.query_exposure:.0f}% and white balance +-{100 * cfg.query_white_balance:.0f}%; "
           f"occluders p={cfg.query_occluders}, motion blur p={cfg.query_motion_blur}, noise {cfg.query_noise:g})"
           if cfg.queries == "robot" else ": the grid points again (near-duplicates of the references)") + ".\n"
        f"unlabelled: {unlabelled} images from {_drives_text(cfg)} (unlabelled/manifest.csv).\n"
        + (f"sequences: {sequences} continuous drive(s) of {frames} frames at {cfg.drive_rate:g} Hz, "
           f"{cfg.drive_speed:g} m/s, on the held-out days, with wheel odometry (x_odom, y_odom, heading_odom; "
           f"scale error {100 * cfg.odom_scale_sigma:g}%, heading drift {cfg.odom_yaw_bias:g} deg/m) and "
           f"{cfg.kidnaps} kidnap(s) each (sequences/manifest.csv).\n" if sequences else "")
        + (f"tuning: {tuning_days} day(s) of robot queries like the test sweeps' on days of their own (split=tune, "
           "tune_TT/), to choose defaults and calibrations on" + (f", and {sequences} drive(s) on them "
           "(tune_sequences/manifest.csv)" if sequences else "") + ".\n" if tuning_days else "")
        + (f"drives: {adapt_drives} continuous drive(s) of {frames} frames on the training days, without "
           "positions (sequence, timestamp and wheel odometry only: unlabelled, for placerec adapt; "
           "drives/manifest.csv).\n" if adapt_drives else "") +
        f"between sweeps: {100 * cfg.box_change:.0f}% of box slots change, each light is off with p={cfg.lights_off}, "
        f"exposure +-{100 * cfg.exposure:.0f}%, white balance +-{100 * cfg.white_balance:.0f}%; pose noise "
        f"{100 * cfg.pose_sigma:.0f} cm and {cfg.heading_sigma} deg (sigma).\n"
        f"occluders p={cfg.occluders}, motion blur p={cfg.motion_blur}; seed {cfg.seed}.\n"
        "x is across the aisle (0 at the left shelf face), y along it, metres; heading in degrees, 0 = +y.\n"
        "All parameters: scene.json. Camera geometry: camera.json.\n"
    )
