"""Sensor readings of a manifest: ultra-wideband ranges, 60 GHz RSSI, LiDAR sweeps, and the camera as
a frozen embedding (``placerec train --sensors``).

Manifest columns (one row per sample; the same rows as the camera images):

- ``uwb``: semicolon-separated ranges in metres, one per anchor slot (32 for a Decawave-style tag);
  an empty field is a missing reading. Every row has the same number of fields.
- ``mmwave``: semicolon-separated RSSI in dBm, one per access point; empty = missing.
- ``lidar``: path (relative to the manifest) of a ``.npz`` with ``range`` ``[channels, bins]`` in
  metres (0: no return) and optionally ``intensity`` (same shape) and ``points`` ``[P, 4]``
  (x, y, z in metres in the sensor frame, intensity).
- ``camera``: the image in ``path``, embedded once by an off-the-shelf network (EfficientNet-Lite0
  with its ImageNet weights by default) whose vectors feed a small trained encoder; the CNN itself
  is not fine-tuned here (the image models of ``placerec train`` do that).

A row without a sensor's reading (empty ``uwb`` field, empty ``lidar`` path) has that sensor absent;
the fused model answers from the others.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from placerec.core.errors import OptionError, PlacerecError
from placerec.data.manifest import Manifest

log = logging.getLogger(__name__)

SENSORS = ("camera", "uwb", "mmwave", "lidar")
RADIO = ("uwb", "mmwave")
POINTS = 512  # points per LiDAR sweep fed to the point encoder (sampled; a VLP-16 gives ~29k)


def parse_sensors(text: str) -> tuple[str, ...]:
    """``"uwb,mmwave"`` -> ``("uwb", "mmwave")`` in canonical order; unknown names are an error."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    bad = [n for n in names if n not in SENSORS]
    if bad or not names:
        raise OptionError(f"--sensors {text!r}: {'unknown ' + ', '.join(bad) if bad else 'none named'}; "
                          f"known: {', '.join(SENSORS)}")
    return tuple(s for s in SENSORS if s in names)


def radio_values(manifest: Manifest, column: str, skip_bad: bool = False, width: int | None = None) -> np.ndarray:
    """``[N, K]`` float32 readings of a ``uwb``/``mmwave`` column, NaN where missing.

    ``width``: the number of fields every row must have (a trained model's), else the most common.
    A bad field (not a number, inf, or a row with another number of fields) raises naming the line;
    with ``skip_bad`` that row's reading counts as missing instead (one warning). A column empty on
    every row is an error without ``width`` (nothing to learn from), else the sensor is absent."""
    if column not in manifest.columns:
        raise PlacerecError(f"{manifest.source}: no {column!r} column; add one (semicolon-separated readings, "
                            f"empty = missing; a sensor that is off: an empty field on every row), or leave "
                            f"{column} out of --sensors")
    rows = [r.get(column, "") or "" for r in manifest.rows]
    counts = [len(v.split(";")) if v else 0 for v in rows]
    widths = {c for c in counts if c}
    if not widths and width is None:
        raise PlacerecError(f"{manifest.source}: column {column!r} is empty on every row: no {column} reading to "
                            f"train on; leave {column} out of --sensors")
    if not widths:
        log.warning("%s: no %s reading on any row; answering without %s", manifest.source, column, column)
    k = width if width is not None else max(widths, key=lambda w: counts.count(w))
    what = "the model's" if width is not None else "most rows'"
    out = np.full((len(rows), k), np.nan, np.float32)
    bad: list[str] = []
    for i, v in enumerate(rows):
        if not v:
            continue
        try:
            if counts[i] != k:
                raise PlacerecError(f"{manifest.where(i)}: {column} has {counts[i]} fields, {what} {k}; every "
                                    "row needs that number (one per anchor slot, empty = missing)")
            out[i] = _radio_row(v, column, manifest.where(i))
        except PlacerecError as e:
            if not skip_bad:
                raise
            out[i] = np.nan
            bad.append(str(e))
    if bad:
        log.warning("--skip-bad: %d row(s) with a bad %s reading count as missing, e.g. %s", len(bad), column, bad[0])
    return out


def _radio_row(v: str, column: str, where: str) -> np.ndarray:
    fields = v.split(";")
    out = np.full(len(fields), np.nan, np.float32)
    for j, f in enumerate(fields):
        f = f.strip()
        if not f:
            continue
        try:
            x = float(f)
        except ValueError:
            raise PlacerecError(f"{where}: {column} field {j + 1} is {f!r}, not a number; leave it empty for a "
                                "missing reading") from None
        if not math.isfinite(x):
            raise PlacerecError(f"{where}: {column} field {j + 1} is {f}; leave it empty for a missing reading")
        out[j] = x
    return out


def range_input(r: np.ndarray) -> np.ndarray:
    """A range image in metres (0: no return) -> the networks' channel: log(1 + r) / log(31) (place
    models and the odometry CNN)."""
    return (np.log1p(np.maximum(r, 0)) / np.log1p(30.0)).astype(np.float32)


def log_range(x: np.ndarray) -> np.ndarray:
    """The range channel of read LiDAR values (:func:`range_input`) back to log(1 + r)."""
    return (x * np.log1p(30.0)).astype(np.float32)


def read_lidar(path: Path, where: str) -> dict[str, np.ndarray]:
    """A LiDAR sweep file (see the module docstring); ``where`` names it in errors."""
    try:
        with np.load(path) as z:
            data = {k: np.asarray(z[k], np.float32) for k in z.files if k in ("range", "intensity", "points")}
    except FileNotFoundError:
        raise PlacerecError(f"{where}: LiDAR file {path} not found; fix the lidar column") from None
    except Exception as e:  # truncated or not an .npz
        raise PlacerecError(f"{where}: LiDAR file {path} is unreadable ({type(e).__name__}); write it again "
                            "with numpy.savez") from None
    r = data.get("range")
    if r is None or r.ndim != 2 or not np.isfinite(r).all():
        raise PlacerecError(f"{where}: {path} needs a finite 2-D 'range' array [channels, bins]")
    return data


@dataclass
class SensorData:
    """Readings of a manifest's rows for some sensors; ``present[name]`` marks rows that have it."""

    values: dict[str, np.ndarray]
    present: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(next(iter(self.present.values())))

    def subset(self, idx: np.ndarray) -> SensorData:
        return SensorData({k: v[idx] for k, v in self.values.items()}, {k: v[idx] for k, v in self.present.items()})


def load_sensor_data(manifest: Manifest, sensors: tuple[str, ...], lidar_encoder: str = "range",
                     camera: dict[str, object] | None = None, lidar_shape: tuple[int, int] | None = None,
                     skip_bad: bool = False, points: int = POINTS, widths: dict[str, int] | None = None
                     ) -> SensorData:
    """Read ``sensors`` for every row of ``manifest`` (see the module docstring).

    Args:
        lidar_encoder: ``range`` (keep range and intensity images) or ``points`` (sample
            ``points`` points per sweep, default :data:`POINTS`).
        camera: ``{"model": name, "size": px, "cache": bool}`` of the frozen camera embedder (``cache``:
            read and extend the embedding cache, default yes; a query does not).
        lidar_shape: the ``[channels, bins]`` every sweep must have (a trained model's); default: the first's.
        skip_bad: a bad reading (unreadable or missing LiDAR file, wrong size, a field that is not a
            number, an image that cannot be decoded) counts as missing, with one warning per sensor,
            instead of stopping with its line.
        widths: fields per row of each radio sensor (a trained model's).
    """
    values: dict[str, np.ndarray] = {}
    present: dict[str, np.ndarray] = {}
    for s in sensors:
        if s in RADIO:
            v = radio_values(manifest, s, skip_bad, (widths or {}).get(s))
            values[s], present[s] = v, np.isfinite(v).any(1)
        elif s == "lidar":
            values[s], present[s] = _lidar(manifest, lidar_encoder, lidar_shape, skip_bad, points)
        elif s == "camera":
            values[s], present[s] = _camera(manifest, camera or {}, skip_bad)
    return SensorData(values, present)


def _lidar(manifest: Manifest, encoder: str, shape: tuple[int, int] | None, skip_bad: bool = False,
           points: int = POINTS) -> tuple[np.ndarray, np.ndarray]:
    if "lidar" not in manifest.columns:
        raise PlacerecError(f"{manifest.source}: no 'lidar' column; add one (a .npz path per row) or leave lidar "
                            "out of --sensors")
    from placerec.core import progress

    n = len(manifest.rows)
    present = np.zeros(n, bool)
    out: np.ndarray | None = None
    bad: list[str] = []
    base = Path(manifest.source).parent
    for i in progress.track(range(n), total=n, desc="reading LiDAR sweeps"):
        rel = (manifest.rows[i].get("lidar") or "").strip()
        if not rel:
            continue
        where = manifest.where(i)
        try:
            d = read_lidar(base / rel, where)
            r = d["range"]
            if shape is None:
                shape = (int(r.shape[0]), int(r.shape[1]))
            if tuple(r.shape) != shape:
                raise PlacerecError(f"{where}: {rel} has a {r.shape[0]} x {r.shape[1]} range image, the others "
                                    f"(or the model) {shape[0]} x {shape[1]}; resample it to that size")
        except PlacerecError as e:
            if not skip_bad:
                raise
            bad.append(str(e))
            continue
        if encoder == "points":
            x = _points(d, r, i, points)
        else:
            inten = d.get("intensity", np.zeros_like(r))
            x = np.stack([range_input(r), inten]).astype(np.float32)
        if out is None:
            out = np.zeros((n, *x.shape), np.float32)
        out[i] = x
        present[i] = True
    if bad:
        log.warning("--skip-bad: %d LiDAR sweep(s) count as missing, e.g. %s", len(bad), bad[0])
    if out is None and (shape is not None or encoder == "points"):  # rows of a model's (a query, one timed row):
        dims = (n, points, 4) if encoder == "points" else (n, 2, *(shape or ()))
        out = np.zeros(dims, np.float32)  # their LiDAR missing
    if out is None:
        raise PlacerecError(f"{manifest.source}: no row has a {'readable ' if bad else ''}LiDAR file")
    return out, present


def _points(d: dict[str, np.ndarray], r: np.ndarray, seed: int, n: int = POINTS) -> np.ndarray:
    """``n`` points ``[n, 4]`` (x, y, z scaled by 1/10 m, intensity), sampled reproducibly."""
    pts = d.get("points")
    if pts is None:  # from the range image: channels spread over +-15 degrees like a VLP-16
        ch, bins = r.shape
        el = np.deg2rad(np.linspace(-15, 15, ch))[:, None]
        az = ((np.arange(bins) + 0.5) * 2 * np.pi / bins)[None, :]
        xyz = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], -1)
        inten = d.get("intensity", np.zeros_like(r))
        pts = np.concatenate([xyz.reshape(-1, 3), inten.reshape(-1, 1)], 1)[r.reshape(-1) > 0]
    if len(pts) == 0:
        return np.zeros((n, 4), np.float32)
    idx = np.random.default_rng(seed).choice(len(pts), n, replace=len(pts) < n)
    p = pts[idx].astype(np.float32)
    p[:, :3] /= 10.0
    return p


def _camera(manifest: Manifest, cfg: dict[str, object], skip_bad: bool = False) -> tuple[np.ndarray, np.ndarray]:
    from placerec.data.camera import resolve_geometry
    from placerec.inference.embed import embed_manifest
    from placerec.inference.features import default_cache_dir
    from placerec.inference.options import EmbedOptions
    from placerec.models.embedder import load_model
    from placerec.models.registry import BACKBONES

    name = str(cfg.get("model", "efficientnet_lite0"))
    size = {"input_size": int(cfg.get("size", 128))} if name in BACKBONES else {}  # type: ignore[call-overload]
    model = load_model(name, **size)  # a checkpoint embeds at the size it was trained at
    geo = resolve_geometry(manifest, skip_bad=skip_bad)
    cache = default_cache_dir() if cfg.get("cache", True) else None
    options = EmbedOptions(workers=2, cache_dir=cache, skip_bad=skip_bad)
    views = int(cfg.get("rotations", 1))  # type: ignore[call-overload]
    if views > 1:  # [N, views * D]: each image at views yaw turns, as an index's query is (the match encoder)
        return _camera_views(model, manifest, geo, options, views)
    emb, ok = embed_manifest(model, manifest, geo, options, desc="embedding camera images")
    if not ok.all() and not skip_bad:
        raise PlacerecError(f"{manifest.source}: {int((~ok).sum())} image(s) could not be embedded")
    return np.nan_to_num(emb.astype(np.float32)), ok


def _camera_views(model: Any, manifest: Manifest, geo: Any, options: Any, views: int) -> tuple[np.ndarray, np.ndarray]:
    from placerec.inference.localizer import usable_rotations, view_outputs

    views = usable_rotations(views, geo)
    out, ok = view_outputs(model, list(manifest.files), geo, geo, options, views,
                           f"embedding camera images x {views} rotations", where=manifest.where)
    if not ok.all() and not options.skip_bad:
        raise PlacerecError(f"{manifest.source}: {int((~ok).sum())} image(s) could not be embedded")
    return np.nan_to_num(out.astype(np.float32)), ok
