"""Sequences of frames: the drives of a manifest in time order (:func:`sequences_of`, :func:`row_order`),
the kidnap frames, and the motion between consecutive frames from its odometry columns
(:func:`motions`: ``dx,dy[,dheading]`` in the robot frame or an odometry pose ``x_odom,y_odom
[,heading_odom]``; each step checked for units and order). Tracking, adaptation and odometry read
sequences only through here."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from placerec.core.errors import PlacerecError
from placerec.data.manifest import Manifest, check_time_order, is_number, kidnap_flags

log = logging.getLogger(__name__)


MAX_STEP = 10.0  # metres of odometry between two frames beyond which a step is refused as implausible


@dataclass(frozen=True)
class Motion:
    """Motion since the previous frame.

    ``frame``: ``robot`` (``forward``/``left`` metres in the robot frame at the previous frame,
    ``turn`` degrees counter-clockwise), ``world`` (``forward``/``left`` are world dx/dy: odometry
    without heading, taken as aligned with the map) or ``none`` (no odometry: only ``dt``).
    """

    frame: str
    forward: float = 0.0
    left: float = 0.0
    turn: float = 0.0
    dt: float = 0.1


def wrap_deg(deg: np.ndarray | float) -> np.ndarray | float:
    return (np.asarray(deg) + 180.0) % 360.0 - 180.0


def odometry_source(columns: list[str]) -> str:
    """Which odometry :func:`motions` reads from these columns: ``robot`` (``dx,dy``, or
    ``x_odom,y_odom,heading_odom``), ``world`` (``x_odom,y_odom`` without heading) or ``none``."""
    cols = set(columns)
    if {"dx", "dy"} <= cols:
        return "robot"
    if {"x_odom", "y_odom"} <= cols:
        return "robot" if "heading_odom" in cols else "world"
    return "none"


def relative_motion(x0: float, y0: float, h0: float, x1: float, y1: float, h1: float) -> tuple[float, float, float]:
    """Pose 1 in the frame of pose 0: ``(forward m, left m, turn deg in (-180, 180])``, the robot's x and y at
    pose 0 (a ROS ``base_link``), as ``dx,dy,dheading`` are given. Poses are placerec's: heading in degrees, 0
    facing +y, counter-clockwise, so forward is ``(-sin h, cos h)`` and left ``(-cos h, -sin h)`` in the map.
    The one convention of a motion in placerec: odometry poses differenced, LiDAR odometry and the tracker's
    motion model (:func:`compose`) all use it."""
    a = math.radians(h0)
    dxw, dyw = x1 - x0, y1 - y0
    turn = float(wrap_deg(h1 - h0))
    return -math.sin(a) * dxw + math.cos(a) * dyw, -math.cos(a) * dxw - math.sin(a) * dyw, turn


def compose(x: float, y: float, h: float, dx: float, dy: float, dh: float) -> tuple[float, float, float]:
    """Apply a robot-frame motion (forward, left, turn) to a pose (the inverse of :func:`relative_motion`)."""
    a = math.radians(h)
    return x - math.sin(a) * dx - math.cos(a) * dy, y + math.cos(a) * dx - math.sin(a) * dy, (h + dh) % 360.0


def motions(manifest: Manifest, rate: float = 10.0) -> list[Motion]:
    """One :class:`Motion` per row (the first row's is zero) from the manifest's odometry columns.

    ``dx,dy[,dheading]``: robot-frame motion since the previous row (x forward, y left, as a ROS
    ``base_link``). ``x_odom,y_odom[,heading_odom]``: the odometry pose of each row, differenced.
    Neither: ``none``. ``dt`` from ``timestamp`` (seconds) where present, else ``1 / rate``.
    """
    cols = set(manifest.columns)
    n = len(manifest)
    for have, need in (("dx", "dy"), ("dy", "dx"), ("dheading", "dx"), ("x_odom", "y_odom"), ("y_odom", "x_odom"),
                       ("heading_odom", "x_odom")):
        if have in cols and need not in cols:
            raise PlacerecError(f"{manifest.source}: has a {have!r} column but no {need!r}; odometry is "
                                "dx,dy[,dheading] or x_odom,y_odom[,heading_odom]: add the missing column or drop "
                                "the partial one")
    dts = _time_steps(manifest, rate)
    source = odometry_source(manifest.columns)
    if {"dx", "dy"} <= cols:
        dx, dy = _numbers(manifest, "dx"), _numbers(manifest, "dy")
        _plausible(manifest, dx, "dx")
        _plausible(manifest, dy, "dy")
        dh = _numbers(manifest, "dheading") if "dheading" in cols else np.zeros(n)
        return [Motion("robot", float(dx[i]), float(dy[i]), float(dh[i]), float(dts[i])) if i else Motion("robot")
                for i in range(n)]
    if source == "none":
        return [Motion("none", dt=float(d)) for d in dts]
    xo, yo = _numbers(manifest, "x_odom"), _numbers(manifest, "y_odom")
    _plausible(manifest, np.r_[0.0, np.diff(xo)], "x_odom")
    _plausible(manifest, np.r_[0.0, np.diff(yo)], "y_odom")
    out = [Motion(source, dt=0.0)]
    if source == "robot":
        ho = _numbers(manifest, "heading_odom")
        for i in range(1, n):
            fwd, left, turn = relative_motion(xo[i - 1], yo[i - 1], ho[i - 1], xo[i], yo[i], ho[i])
            out.append(Motion("robot", fwd, left, turn, float(dts[i])))
        return out
    return out + [Motion("world", float(xo[i] - xo[i - 1]), float(yo[i] - yo[i - 1]), 0.0, float(dts[i]))
                  for i in range(1, n)]


def _numbers(manifest: Manifest, name: str) -> np.ndarray:
    """A column as finite floats; a bad value is an error naming its line."""
    vals = manifest.column(name)
    try:
        out = np.array([float(v) for v in vals])
    except ValueError:
        bad = next(i for i, v in enumerate(vals) if not is_number(v))
        raise PlacerecError(f"{manifest.where(bad)}: {name}={vals[bad]!r} is not a number; fix the odometry "
                            "column or drop it") from None
    if not np.isfinite(out).all():
        bad = int(np.flatnonzero(~np.isfinite(out))[0])
        raise PlacerecError(f"{manifest.where(bad)}: {name} is {vals[bad]!r}; it must be a finite number "
                            "(fill the gap or drop the column)")
    return out


def _time_steps(manifest: Manifest, rate: float) -> np.ndarray:
    """Seconds since the previous row (0 for the first): from ``timestamp``, else ``1 / rate``."""
    if "timestamp" not in manifest.columns:
        dts = np.full(len(manifest), 1.0 / rate)
        dts[0] = 0.0
        return dts
    t = _numbers(manifest, "timestamp")
    dts = np.diff(t, prepend=t[0])
    if (dts[1:] < 0).any():
        bad = int(np.flatnonzero(dts < 0)[0])
        raise PlacerecError(f"{manifest.where(bad)}: timestamp goes backwards; sort the frames by time")
    dts[0] = 0.0
    return dts


def _plausible(manifest: Manifest, steps: np.ndarray, name: str) -> None:
    """Refuse an odometry step beyond :data:`MAX_STEP` metres (wrong units or order)."""
    big = np.flatnonzero(np.abs(steps) > MAX_STEP)
    if big.size:
        i = int(big[0])
        raise PlacerecError(f"{manifest.where(i)}: {name} moves {abs(steps[i]):g} m since the previous frame "
                            f"(more than {MAX_STEP:g}); check the odometry units (metres) and order")


def sequences_of(manifest: Manifest) -> list[np.ndarray]:
    """Row indices of each sequence (``sequence`` column, in order of first appearance; one
    sequence without it), each in file order, which must be time order where there is a
    ``timestamp`` (a frame whose time goes backwards is an error naming its line)."""
    if "sequence" in manifest.columns:
        names = manifest.column("sequence")
        order = list(dict.fromkeys(names.tolist()))
        groups = [np.flatnonzero(names == s) for s in order]
    else:
        groups = [np.arange(len(manifest))]
    if "timestamp" in manifest.columns:
        sub = []
        for g in groups:
            bad = [i for i in g if not is_number(manifest.rows[i]["timestamp"])
                   or not math.isfinite(float(manifest.rows[i]["timestamp"]))]
            if bad:
                raise PlacerecError(f"{manifest.where(int(bad[0]))}: timestamp {manifest.rows[bad[0]]['timestamp']!r} "
                                    "is not a finite number; timestamps are seconds")
            t = np.array([float(manifest.rows[i]["timestamp"]) for i in g])
            if len(np.unique(t)) < len(t) and "sequence" not in manifest.columns:
                log.warning("%s: timestamps repeat and there is no 'sequence' column: if these are several drives, "
                            "add one (they are tracked as one drive now)", manifest.source)
            sub.append(g)
        seq = np.zeros(len(manifest), dtype=np.int64)
        for n, g in enumerate(groups):
            seq[g] = n
        check_time_order(manifest, seq, np.array([float(r["timestamp"]) for r in manifest.rows]))
        groups = sub
    return groups


def row_times(manifest: Manifest, rate: float) -> np.ndarray:
    """Seconds of each row: its ``timestamp`` where every row has one, else the row's number within its
    sequence over ``rate`` (what a trajectory's timestamps are: TUM files, the Rerun timeline)."""
    if "timestamp" in manifest.columns:
        ts = manifest.column("timestamp")
        if all(is_number(v) for v in ts):
            return np.array([float(v) for v in ts])
    out = np.zeros(len(manifest))
    for g in sequences_of(manifest):
        out[g] = np.arange(len(g)) / rate
    return out


def row_order(manifest: Manifest) -> np.ndarray:
    """The manifest rows in the order :func:`track` returns them."""
    return np.concatenate(sequences_of(manifest)) if len(manifest) else np.zeros(0, dtype=np.int64)


def kidnap_frames(manifest: Manifest, order: np.ndarray) -> np.ndarray:
    """Positions (in ``order``) where the robot was carried: rows with ``kidnap`` = 1 where the
    manifest has that column, else ground-truth jumps between consecutive frames of a sequence
    longer than 1 m and than 10 times the sequence's median step."""
    if "kidnap" in manifest.columns:
        return np.flatnonzero(kidnap_flags(manifest)[order])
    if not manifest.has_xy:
        return np.zeros(0, dtype=np.int64)
    xy = manifest.xy()[order]
    seq = manifest.column("sequence")[order] if "sequence" in manifest.columns else np.zeros(len(order))
    d = np.r_[0.0, np.hypot(*np.diff(xy, axis=0).T)]
    same = np.r_[False, seq[1:] == seq[:-1]]
    out = []
    for s in dict.fromkeys(seq.tolist()):
        idx = np.flatnonzero(seq == s)
        steps = d[idx][same[idx]]
        lim = max(1.0, 10 * float(np.median(steps))) if steps.size else 1.0
        out += [int(i) for i in idx if same[i] and d[i] > lim]
    return np.array(sorted(out), dtype=np.int64)
