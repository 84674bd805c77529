"""Other sensors of the synthetic warehouse, from the same scene and poses as the camera images
(``placerec synth warehouse --sensors camera,uwb,mmwave,lidar``).

- **UWB** (a Decawave-style tag): :data:`UWB_SLOTS` range slots, of which the first
  ``uwb_anchors`` are anchors under the ceiling (``uwb_anchor_height``); a reading is the tag-anchor
  distance plus Gaussian noise, plus a positive multipath bias (exponential) when a shelf blocks the line of sight, and
  only the ``uwb_best`` shortest readings of a sample are reported (the rest missing), each lost
  with probability ``uwb_dropout``.
- **60 GHz** (router RSSI): ``mmwave_anchors`` access points on the walls; RSSI = P0 - 10 n
  log10(d) - a loss per shelf crossed + a shadowing field fixed per anchor (smooth in space) +
  per-sample noise; readings below the floor are missing.
- **Days** (both radios, issue #44; :data:`RADIO_DAY_REASONS`): an anchor is down for a whole day with
  probability ``radio_outage`` (a tag then reports its best of the others); each link of each reading is
  blocked by a person or a forklift with probability ``radio_blocking`` (UWB: a positive bias, mean
  ``uwb_body_bias``; 60 GHz: ``mmwave_body_loss`` dB less); the 60 GHz field has a second shadowing
  component drawn anew each day (``mmwave_day_shadowing``: the boxes moved, so the multipath did). Each
  from random streams of its own (per radio and day for the outages, per radio and reading for the
  blocking): the readings' other draws are those of a scene without them.
- **LiDAR** (a VLP-16): 16 channels from -15 to +15 degrees, ``lidar_bins`` azimuth bins, ray-cast
  against the scene's solid geometry: floor, ceiling, walls, each shelf's uprights, beams and back
  panel, and the boxes of the day (the same boxes the camera sees, with a depth of their own), so
  boxes that move between days move in the point cloud too. A return has range noise, an
  intensity from the surface's reflectivity, and is lost with probability ``lidar_dropout``.
  Stored per sample as ``.npz``: ``range`` and ``intensity`` ``[16, bins]`` (0: no return, azimuth
  0 = the robot's forward direction, counter-clockwise) and ``points`` ``[P, 4]`` (x forward,
  y left, z up in the sensor frame, intensity).

Every parameter is a :class:`~placerec.synth.scene.SceneConfig` field, written to
``scene.json``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from placerec.synth.scene import SceneConfig

SENSORS = ("camera", "uwb", "mmwave", "lidar")
RADIO_DAY_REASONS = {  # written to scene.json beside the values; chosen before any model was trained on them
    "radio_outage": "an anchor unplugged, moved or without power for a day: about one day in twenty per anchor",
    "radio_blocking": "people and forklifts in the aisles: a tenth of the links of a reading pass through one",
    "uwb_body_bias": "a body in the line of sight delays the first path: tens of centimetres, as shelves do "
                     "(uwb_multipath)",
    "mmwave_body_loss": "a human body attenuates 60 GHz by 15-20 dB in published blockage measurements; the "
                        "lower end",
    "mmwave_day_shadowing": "boxes moved between days change the multipath: a field of its own each day, "
                            "somewhat weaker than the fixed one (mmwave_shadowing, 4 dB)",
}
UWB_SLOTS = 32
LIDAR_ELEVATIONS = np.arange(-15.0, 15.1, 2.0)  # VLP-16: 16 channels, 2 degrees apart
REFLECTIVITY = {"floor": 0.15, "ceiling": 0.3, "wall": 0.4, "upright": 0.5, "beam": 0.75, "back": 0.25}


def seeded_rng(*keys: int) -> np.random.Generator:
    return np.random.default_rng([abs(int(k)) for k in keys])


def uwb_anchors(cfg: SceneConfig, x_range: tuple[float, float], y_range: tuple[float, float]) -> np.ndarray:
    """``[uwb_anchors, 3]`` anchor positions: a near-square grid under the ceiling over the whole floor."""
    n = cfg.uwb_anchors
    w, h = x_range[1] - x_range[0], y_range[1] - y_range[0]
    cols = max(1, int(round(np.sqrt(n * w / h))))
    rows = int(np.ceil(n / cols))
    pts = [(x_range[0] + (i + 0.5) * w / cols, y_range[0] + (j + 0.5) * h / rows, cfg.uwb_anchor_height)
           for j in range(rows) for i in range(cols)][:n]
    return np.array(pts, np.float64)


def mmwave_anchors(cfg: SceneConfig, x_range: tuple[float, float], y_range: tuple[float, float]) -> np.ndarray:
    """``[mmwave_anchors, 3]`` access points on the four walls, 2.5 m up, spread evenly around."""
    n = cfg.mmwave_anchors
    (x0, x1), (y0, y1) = x_range, y_range
    per = 2 * (x1 - x0) + 2 * (y1 - y0)
    out = []
    for k in range(n):
        s = (k + 0.5) * per / n
        if s < x1 - x0:
            out.append((x0 + s, y0 + 0.05, 2.5))
        elif s < (x1 - x0) + (y1 - y0):
            out.append((x1 - 0.05, y0 + s - (x1 - x0), 2.5))
        elif s < 2 * (x1 - x0) + (y1 - y0):
            out.append((x1 - (s - (x1 - x0) - (y1 - y0)), y1 - 0.05, 2.5))
        else:
            out.append((x0 + 0.05, y1 - (s - 2 * (x1 - x0) - (y1 - y0)), 2.5))
    return np.array(out, np.float64)


def shelf_blocks(cfg: SceneConfig) -> list[tuple[float, float]]:
    """x extents ``(x0, x1)`` of every shelf unit (they stand from y = 0 to the aisle length)."""
    out = []
    for a in range(cfg.aisles):
        left, right = a * cfg.pitch, a * cfg.pitch + cfg.width
        out += [(left - cfg.shelf_depth, left), (right, right + cfg.shelf_depth)]
    return out


def shelves_crossed(cfg: SceneConfig, p: np.ndarray, q: np.ndarray, samples: int = 25) -> np.ndarray:
    """For segments ``p[i] -> q[j]`` (``[N, 3]``, ``[M, 3]``), how many shelf units each passes through
    below the shelf top (sampled at ``samples`` points along it): ``[N, M]`` int."""
    out = np.zeros((len(p), len(q)), np.int64)
    steps = np.linspace(0.02, 0.98, samples)
    for x0, x1 in shelf_blocks(cfg):
        crossed = np.zeros((len(p), len(q)), bool)
        for s in steps:
            pt = p[:, None, :] + s * (q[None, :, :] - p[:, None, :])
            crossed |= ((pt[..., 0] > x0) & (pt[..., 0] < x1) & (pt[..., 1] > 0) & (pt[..., 1] < cfg.length)
                        & (pt[..., 2] < cfg.shelf_height))
        out += crossed
    return out


def uwb_reading(cfg: SceneConfig, anchors: np.ndarray, x: float, y: float, rng: np.random.Generator,
                day: int = 0, day_rng: np.random.Generator | None = None) -> np.ndarray:
    """``[UWB_SLOTS]`` ranges in metres, NaN where missing (see the module docstring); ``day`` and
    ``day_rng`` (the reading's own stream for its blocked links) give the day effects."""
    tag = np.array([[x, y, cfg.uwb_height]])
    d = np.linalg.norm(anchors - tag, axis=1)
    blocked = shelves_crossed(cfg, tag, anchors)[0] > 0
    r = d + rng.normal(0, cfg.uwb_noise, len(d)) + blocked * rng.exponential(cfg.uwb_multipath, len(d))
    down, body = day_effects(cfg, len(d), 94, day, day_rng)
    if day_rng is not None:  # drawn whatever the bias (0 included): the stream's draws stay the same
        r = r + body * day_rng.exponential(max(cfg.uwb_body_bias, 0.0), len(d))
    r = np.where(down, np.inf, r)  # a tag reports its best of the anchors it hears
    out = np.full(UWB_SLOTS, np.nan)
    best = np.argsort(r)[: cfg.uwb_best]
    keep = best[(rng.random(len(best)) >= cfg.uwb_dropout) & np.isfinite(r[best])]
    out[keep] = np.round(r[keep], 3)
    return out


def day_effects(cfg: SceneConfig, n: int, stream: int, day: int, day_rng: np.random.Generator | None
                ) -> tuple[np.ndarray, np.ndarray]:
    """``([n] anchors down all of ``day``, [n] links blocked by a body in this reading)``: the outage from a
    stream of its own per day and radio, the blocking from ``day_rng`` (none without it)."""
    down = seeded_rng(cfg.seed, stream, day).random(n) < cfg.radio_outage
    body = (day_rng.random(n) < cfg.radio_blocking) if day_rng is not None else np.zeros(n, bool)
    return down, body


def mmwave_field(cfg: SceneConfig, k: int, x: np.ndarray | float, y: np.ndarray | float,
                 day: int | None = None) -> np.ndarray:
    """Anchor ``k``'s shadowing in dB at (x, y): a fixed smooth random field (a few plane waves), or with
    ``day`` that day's own field (amplitude ``mmwave_day_shadowing``)."""
    r = seeded_rng(cfg.seed, 90, k) if day is None else seeded_rng(cfg.seed, 96, day, k)
    out = np.zeros(np.broadcast(x, y).shape)
    for _ in range(4):
        kx, ky = r.normal(0, 2 * np.pi / 3.0, 2)
        out = out + np.cos(kx * x + ky * y + r.uniform(0, 2 * np.pi))
    return (cfg.mmwave_shadowing if day is None else cfg.mmwave_day_shadowing) * out / 2.0


def mmwave_reading(cfg: SceneConfig, anchors: np.ndarray, x: float, y: float, rng: np.random.Generator,
                   day: int = 0, day_rng: np.random.Generator | None = None) -> np.ndarray:
    """``[mmwave_anchors]`` RSSI in dBm, NaN below the receiver's floor or from an anchor down that day."""
    rx = np.array([[x, y, cfg.uwb_height]])
    d = np.maximum(np.linalg.norm(anchors - rx, axis=1), 0.1)
    walls = shelves_crossed(cfg, rx, anchors)[0]
    rssi = (cfg.mmwave_p0 - 10 * cfg.mmwave_exponent * np.log10(d) - cfg.mmwave_shelf_loss * walls
            + np.array([mmwave_field(cfg, k, x, y) for k in range(len(anchors))])
            + rng.normal(0, cfg.mmwave_noise, len(d)))
    down, body = day_effects(cfg, len(d), 95, day, day_rng)
    if cfg.mmwave_day_shadowing > 0:
        rssi = rssi + np.array([mmwave_field(cfg, k, x, y, day) for k in range(len(anchors))])
    rssi = rssi - cfg.mmwave_body_loss * body
    return np.where((rssi >= cfg.mmwave_floor) & ~down, np.round(rssi, 1), np.nan)


def solid_boxes(cfg: SceneConfig, sweep: int) -> tuple[np.ndarray, np.ndarray]:
    """The day's solid geometry as axis-aligned boxes ``[B, 6]`` (x0, x1, y0, y1, z0, z1) and their
    reflectivity ``[B]``: per shelf unit the uprights, beams and back panel, and the boxes of the day."""
    from placerec.synth.scene import BOX_COLOURS, day_boxes

    boxes, refl = [], []
    L = cfg.length
    for a in range(cfg.aisles):
        for face, xf in ((0, a * cfg.pitch), (1, a * cfg.pitch + cfg.width)):
            sign = -1.0 if face == 0 else 1.0  # the shelf lies behind its face, away from the aisle
            deep = xf + sign * cfg.shelf_depth
            sx = (min(xf, deep), max(xf, deep))
            for y in np.arange(0, L + 1e-6, cfg.bay_length):
                boxes.append((*sx, y - 0.04, y + 0.04, 0.0, cfg.shelf_height))
                refl.append(REFLECTIVITY["upright"])
            for zb in cfg.beam_levels:
                boxes.append((*sx, 0.0, L, zb, zb + 0.1))
                refl.append(REFLECTIVITY["beam"])
            back = deep - sign * 0.03
            boxes.append((min(back, deep), max(back, deep), 0.0, L, 0.0, cfg.shelf_height))
            refl.append(REFLECTIVITY["back"])
            for y0, y1, zb, h, ci, sid in day_boxes(cfg, a, face, sweep):
                r = seeded_rng(cfg.seed, 17, a, face, sid)
                inset, depth = float(r.uniform(0.0, 0.2)), float(r.uniform(0.4, 0.85))
                x_near, x_far = xf + sign * inset, xf + sign * min(inset + depth, cfg.shelf_depth - 0.05)
                boxes.append((min(x_near, x_far), max(x_near, x_far), y0, y1, zb, zb + h))
                refl.append(0.25 + 0.5 * ci / max(1, len(BOX_COLOURS) - 1))
    return np.array(boxes, np.float64), np.array(refl, np.float64)


def lidar_rays(cfg: SceneConfig) -> np.ndarray:
    """``[16, bins, 3]`` unit ray directions in the sensor frame (x forward, y left, z up)."""
    el = np.deg2rad(LIDAR_ELEVATIONS)[:, None]
    az = (np.arange(cfg.lidar_bins) + 0.5) * 2 * np.pi / cfg.lidar_bins
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el) * np.ones_like(az)], -1)


AZIMUTH_MARGIN = 1e-3  # rad: rays this far outside a box's azimuth span are not tested against it (they miss it)


def _rays_towards(lo: np.ndarray, hi: np.ndarray, order: np.ndarray, az_sorted: np.ndarray) -> np.ndarray:
    """Indices of the rays whose azimuth lies in the span of the box ``lo..hi`` (relative to the origin) as
    seen from the origin, widened by :data:`AZIMUTH_MARGIN`: only they can hit it, since a ray's horizontal
    projection is a half-line at its azimuth and the box's footprint is convex. All rays where the origin
    is above or below the footprint. ``order`` sorts the rays by azimuth, ``az_sorted`` is that sort."""
    if lo[0] <= 0 <= hi[0] and lo[1] <= 0 <= hi[1]:
        return order
    cx, cy = np.array([lo[0], hi[0], hi[0], lo[0]], np.float64), np.array([lo[1], lo[1], hi[1], hi[1]], np.float64)
    mid = np.arctan2(cy.mean(), cx.mean())
    rel = (np.arctan2(cy, cx) - mid + np.pi) % (2 * np.pi) - np.pi  # the span is under a half turn: no wrap here
    a0, a1 = mid + rel.min() - AZIMUTH_MARGIN, mid + rel.max() + AZIMUTH_MARGIN
    spans = [(a0, a1)]
    if a0 < -np.pi:
        spans = [(a0 + 2 * np.pi, np.pi), (-np.pi, a1)]
    elif a1 > np.pi:
        spans = [(a0, np.pi), (-np.pi, a1 - 2 * np.pi)]
    parts = [order[np.searchsorted(az_sorted, a, "left"):np.searchsorted(az_sorted, b, "right")] for a, b in spans]
    return parts[0] if len(parts) == 1 else np.concatenate(parts)


def cast(origin: np.ndarray, dirs: np.ndarray, boxes: np.ndarray, refl: np.ndarray,
         room: tuple[float, float, float, float, float, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First hits of rays ``dirs [R, 3]`` from ``origin [3]`` against ``boxes [B, 6]`` and the inside
    of ``room`` (x0, x1, y0, y1, z0, z1: floor, ceiling and walls). Returns ``(t [R], reflectivity [R],
    what [R])``: distance along each ray, the surface's reflectivity, and the box index hit (-1: the
    room's floor, -2 ceiling, -3 wall)."""
    if len(boxes):
        d = np.where(np.abs(dirs) < 1e-9, 1e-9, dirs).astype(np.float32)  # no 0 components: no inf * 0
        inv = 1.0 / d
        lo = (boxes[:, 0::2] - origin).astype(np.float32)  # [B, 3] (x0, y0, z0) relative to the origin
        hi = (boxes[:, 1::2] - origin).astype(np.float32)
        tb = np.full(len(dirs), np.inf, np.float32)
        best = np.zeros(len(dirs), np.int64)
        az = np.arctan2(dirs[:, 1], dirs[:, 0])
        order = np.argsort(az, kind="stable")
        az_sorted = az[order]
        for j in range(len(boxes)):  # in box order, a hit replacing only a strictly nearer one: the first box wins ties
            idx = _rays_towards(lo[j], hi[j], order, az_sorted)
            if not len(idx):
                continue
            t1, t2 = lo[j] * inv[idx], hi[j] * inv[idx]
            tmin = np.minimum(t1, t2).max(axis=1)
            tmax = np.maximum(t1, t2).min(axis=1)
            hit = (tmax >= np.maximum(tmin, 0)) & (tmin > 1e-6)
            nearer = hit & (tmin < tb[idx])
            tb[idx[nearer]] = tmin[nearer]
            best[idx[nearer]] = j
        t = tb.astype(np.float64)
        what = np.where(np.isfinite(t), best, -9)
    else:
        t, what = np.full(len(dirs), np.inf), np.full(len(dirs), -9)
    # the room: the exit distance through its walls, floor and ceiling
    r = np.array(room, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        walls = np.where(dirs > 0, (r[1::2] - origin) / dirs, (r[0::2] - origin) / dirs)  # [R, 3]
    walls = np.where(np.isfinite(walls) & (walls > 0), walls, np.inf)
    axis = np.argmin(walls, axis=1)
    t_room = walls[np.arange(len(dirs)), axis]
    room_kind = np.where(axis == 2, np.where(dirs[:, 2] < 0, -1, -2), -3)
    use_room = t_room < t
    t = np.where(use_room, t_room, t)
    what = np.where(use_room, room_kind, what)
    kinds = {-1: REFLECTIVITY["floor"], -2: REFLECTIVITY["ceiling"], -3: REFLECTIVITY["wall"]}
    rf = np.where(what >= 0, refl[np.maximum(what, 0)], 0.0) if len(refl) else np.zeros(len(dirs))
    for k, v in kinds.items():
        rf = np.where(what == k, v, rf)
    return t, rf, what


def lidar_sweep(cfg: SceneConfig, boxes: np.ndarray, refl: np.ndarray, room: tuple[float, ...], x: float, y: float,
                heading: float, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """One VLP-16 sweep at the pose: ``range``, ``intensity`` ``[16, bins]`` and ``points [P, 4]``."""
    local = lidar_rays(cfg).reshape(-1, 3)  # x forward, y left
    h = np.deg2rad(heading)  # placerec's heading: 0 faces +y, so forward is (-sin h, cos h), left (-cos h, -sin h)
    world = local.copy()
    world[:, 0] = -local[:, 0] * np.sin(h) - local[:, 1] * np.cos(h)
    world[:, 1] = local[:, 0] * np.cos(h) - local[:, 1] * np.sin(h)
    origin = np.array([x, y, cfg.lidar_height])
    parts = [cast(origin, world[i:i + 4096], boxes, refl, room) for i in range(0, len(world), 4096)]  # type: ignore[arg-type]
    t, rf = np.concatenate([q[0] for q in parts]), np.concatenate([q[1] for q in parts])
    t = t + rng.normal(0, cfg.lidar_noise, len(t))
    inten = np.clip(rf / np.maximum(t, 0.5) ** 0.25 + rng.normal(0, 0.03, len(t)), 0.0, 1.0)
    ok = (t > 0.3) & (t < cfg.lidar_max_range) & (rng.random(len(t)) >= cfg.lidar_dropout)
    t = np.where(ok, t, 0.0)
    inten = np.where(ok, inten, 0.0)
    pts = np.concatenate([local[ok] * t[ok, None], inten[ok, None]], axis=1)
    shape = (len(LIDAR_ELEVATIONS), cfg.lidar_bins)
    return {"range": t.reshape(shape).astype(np.float32), "intensity": inten.reshape(shape).astype(np.float32),
            "points": pts.astype(np.float32)}
