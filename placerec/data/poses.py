"""Reference poses from a 6-DoF reconstruction: a COLMAP sparse model or a kapture folder, as a manifest
(``placerec ingest MODEL``).

Both store, per image, the rotation ``R`` and translation ``t`` from world to camera (COLMAP's
``images.txt`` / ``images.bin``; kapture's ``sensors/trajectories.txt``, through ``rigs.txt`` where a
trajectory is a rig's). The camera centre is ``-R^T t``. A robot drives on a plane, so the map frame
placerec writes is that plane:

- **up**: the normal of the plane through the camera centres where they span one (their smallest principal
  direction), else (centres on a line) the one camera axis the images share (the image's up axis of
  forward cameras driven both ways, the optical axis of upward ones turned), else ask for ``up``; its sign
  from the cameras (the image's down axis points down, or an upward-looking camera looks up). ``up=`` (``+z``,
  ``-y``, ...) names a model axis instead, for a gravity-aligned model.
- **x, y**: metres in the model's units along the plane: x is the model axis least aligned with up (the first
  of those within 0.1 of it, so a camera's wobble does not flip the frame), projected
  onto the plane; y = up x x (right-handed, so headings turn counter-clockwise seen from above).
- **heading**: placerec's (degrees, 0 facing +y, counter-clockwise) of the camera's optical axis projected
  onto the plane, or of the image's up axis (-y) for a camera that looks up or down (an omnidirectional
  one: its optical axis has no heading).
- ``z``: the height of the centre along up, carried as an extra column.

The choices are written to ``ingest.json`` beside the manifest, so the frame is stated, not guessed.
"""

from __future__ import annotations

import math
import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from placerec.core.errors import OptionError, PlacerecError


@dataclass(frozen=True)
class CameraPose:
    """One image of the model: ``name`` relative to the image root, world-to-camera ``R [3, 3]`` and
    ``t [3]``, and a ``timestamp`` where the format has one."""

    name: str
    R: np.ndarray
    t: np.ndarray
    timestamp: str | None = None

    @property
    def centre(self) -> np.ndarray:
        return -self.R.T @ self.t

    def axis(self, i: int) -> np.ndarray:
        """Camera axis ``i`` (0 right, 1 down in the image, 2 optical) in world coordinates."""
        return self.R[i]


def quat_to_R(qw: float, qx: float, qy: float, qz: float) -> np.ndarray:
    """Rotation matrix of a unit quaternion (Hamilton, w first, as COLMAP and kapture write it)."""
    q = np.array([qw, qx, qy, qz], float)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError("a zero quaternion")
    w, x, y, z = q / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


# -- COLMAP

def colmap_model_dir(path: Path) -> Path | None:
    """The folder holding ``images.txt`` or ``images.bin``: ``path`` itself, or COLMAP's ``sparse/0`` or
    ``sparse`` under it; None when there is none."""
    for d in (path, path / "sparse" / "0", path / "sparse"):
        if (d / "images.bin").is_file() or (d / "images.txt").is_file():
            return d
    return None


def read_colmap(model: Path) -> list[CameraPose]:
    """The registered images of a COLMAP sparse model folder (``images.bin`` preferred, as COLMAP
    writes both only when asked)."""
    binary, text = model / "images.bin", model / "images.txt"
    try:
        return _colmap_bin(binary) if binary.is_file() else _colmap_txt(text)
    except (ValueError, IndexError, struct.error, UnicodeDecodeError) as e:
        src = binary if binary.is_file() else text
        raise PlacerecError(f"{src}: not a COLMAP images file ({type(e).__name__}: {e}); export the model again "
                            "with colmap model_converter --output_type TXT") from None


def _colmap_txt(path: Path) -> list[CameraPose]:
    out = []
    with open(path, encoding="utf-8") as f:
        while True:
            line = f.readline()
            if not line:
                break
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            e = line.split()  # IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, then a line of 2D points
            if len(e) < 10:
                raise ValueError(f"an image line of {len(e)} fields, expected 10: {line[:80]!r}")
            out.append(CameraPose(" ".join(e[9:]), quat_to_R(*map(float, e[1:5])), np.array(e[5:8], float)))
            f.readline()
    return out


def _colmap_bin(path: Path) -> list[CameraPose]:
    data = path.read_bytes()
    (n,), o = struct.unpack_from("<Q", data, 0), 8
    out = []
    for _ in range(n):
        vals = struct.unpack_from("<i7di", data, o)
        o += struct.calcsize("<i7di")
        end = data.index(b"\x00", o)
        name = data[o:end].decode("utf-8")
        o = end + 1
        (n2d,) = struct.unpack_from("<Q", data, o)
        o += 8 + 24 * n2d  # x, y (double) and point3D_id (int64) per 2D point
        if o > len(data):
            raise ValueError("the file ends inside an image's 2D points")
        out.append(CameraPose(name, quat_to_R(*vals[1:5]), np.array(vals[5:8], float)))
    return out


def colmap_images_root(model: Path, poses: list[CameraPose], images: Path | None) -> Path:
    """Where the model's image names are relative to: ``images`` if given, else COLMAP's project layout
    (an ``images`` folder beside ``sparse/``, or beside the model) where it holds the first image."""
    if images is not None:
        return images
    probe = poses[0].name if poses else ""
    for up in (model, *list(model.parents)[:3]):
        cand = up / "images"
        if (cand / probe).is_file():
            return cand
    raise OptionError(f"{model}: cannot find the images its names ({probe!r}) are relative to; pass --images DIR "
                      "(COLMAP's --image_path)")


# -- kapture

def is_kapture(path: Path) -> bool:
    return (path / "sensors" / "records_camera.txt").is_file()


def _kapture_rows(path: Path, fields: int) -> list[list[str]]:
    rows = []
    with open(path, encoding="utf-8") as f:
        for i, line in enumerate(f, 1):
            if not line.strip() or line.lstrip().startswith("#"):
                continue
            cells = [c.strip() for c in line.rstrip("\n").split(",")]
            if len(cells) < fields:
                raise PlacerecError(f"{path} line {i}: {len(cells)} fields, expected {fields}; see the kapture "
                                    "format's sensors section")
            rows.append(cells)
    return rows


def _pose(cells: list[str], where: str) -> tuple[np.ndarray, np.ndarray]:
    try:
        return quat_to_R(*map(float, cells[:4])), np.array([float(c) for c in cells[4:7]])
    except ValueError as e:
        raise PlacerecError(f"{where}: not a pose qw, qx, qy, qz, tx, ty, tz ({e})") from None


def read_kapture(root: Path) -> list[CameraPose]:
    """The posed images of a kapture folder: ``records_camera.txt`` joined with ``trajectories.txt`` on
    (timestamp, device), a rig's trajectory composed with ``rigs.txt``; images without a pose are left out."""
    sensors = root / "sensors"
    traj_file = sensors / "trajectories.txt"
    if not traj_file.is_file():
        raise PlacerecError(f"{root}: a kapture folder without sensors/trajectories.txt, so no poses; localise its "
                            "images first (kapture-localization) or pass a folder with trajectories")
    rigs: dict[str, list[tuple[str, np.ndarray, np.ndarray]]] = {}
    if (sensors / "rigs.txt").is_file():
        for i, c in enumerate(_kapture_rows(sensors / "rigs.txt", 9)):
            R, t = _pose(c[2:9], f"{sensors / 'rigs.txt'} row {i + 1}")
            rigs.setdefault(c[0], []).append((c[1], R, t))
    poses: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = {}
    for i, c in enumerate(_kapture_rows(traj_file, 9)):
        R, t = _pose(c[2:9], f"{traj_file} row {i + 1}")
        poses[(c[0], c[1])] = (R, t)
        for sensor, Rs, ts in rigs.get(c[1], []):  # world -> rig, then rig -> sensor
            poses.setdefault((c[0], sensor), (Rs @ R, Rs @ t + ts))
    out = []
    for c in _kapture_rows(sensors / "records_camera.txt", 3):
        p = poses.get((c[0], c[1]))
        if p is not None:
            out.append(CameraPose(c[2], p[0], p[1], timestamp=c[0]))
    return out


# -- the map plane

AXES = {"+x": (0, 1.0), "-x": (0, -1.0), "+y": (1, 1.0), "-y": (1, -1.0), "+z": (2, 1.0), "-z": (2, -1.0)}


def plane_frame(poses: list[CameraPose], up: str = "auto") -> tuple[np.ndarray, dict[str, Any]]:
    """``[3, 3]`` rows x, y, up of the map frame in model coordinates, and how each was chosen."""
    centres = np.array([p.centre for p in poses])
    down = np.mean([p.axis(1) for p in poses], 0)   # the image's down axis, averaged
    optical = np.mean([p.axis(2) for p in poses], 0)
    how: dict[str, Any] = {}
    if up != "auto":
        if up not in AXES:
            raise OptionError(f"--up {up!r}: expected auto or one of {', '.join(AXES)}")
        n = np.zeros(3)
        n[AXES[up][0]] = AXES[up][1]
        how["up"] = f"the model's {up} axis (given)"
    else:
        spread = np.linalg.svd(centres - centres.mean(0), full_matrices=False)[1] if len(poses) >= 3 else np.zeros(3)
        if len(spread) == 3 and spread[1] > 0.1 * spread[0] > 0 and spread[2] < 0.5 * spread[1]:
            n = np.linalg.svd(centres - centres.mean(0), full_matrices=False)[2][2]
            how["up"] = "the normal of the plane through the camera centres"
        else:  # a line of centres (or one camera): the one camera axis the images share is up
            n, how["up"] = _shared_axis(centres, down, optical)
        n = n / np.linalg.norm(n)
        # the sign: the image's down axis points down, or (cameras that look up or down) the optical axis up
        s = -float(down @ n) if abs(float(down @ n)) >= abs(float(optical @ n)) else float(optical @ n)
        n = n if s >= 0 else -n
    # x: the model axis least aligned with up, the first of those within 0.1 of it (about 6 degrees: a frame
    # that does not flip with a camera's wobble when two axes are equally far from up)
    k = int(np.flatnonzero(np.abs(n) <= np.abs(n).min() + 0.1)[0])
    x = np.eye(3)[k] - n * n[k]
    x /= np.linalg.norm(x)
    y = np.cross(n, x)
    how["x"] = f"the model's {'xyz'[k]} axis on the plane"
    return np.stack([x, y, n]), how


def _tidy(v: float) -> float:
    """No ``-0.0`` in a table."""
    return v + 0.0


def _shared_axis(centres: np.ndarray, down: np.ndarray, optical: np.ndarray) -> tuple[np.ndarray, str]:
    """Up for centres on a line: a forward camera driven along it shares its image-down axis (its optical
    axis turns with the robot), an upward one its optical axis. A candidate along the line itself is out
    (the robot would climb); of two, the one the images share more closely (its mean's length nearer 1 by
    half); else the caller is asked for ``--up``."""
    line = None
    if len(centres) >= 2:
        _, sv, vt = np.linalg.svd(centres - centres.mean(0), full_matrices=False)
        line = vt[0] if sv[0] > 1e-9 else None
    cands = []
    for v, name in ((-down, "the cameras' image-up axis"), (optical, "the cameras' optical axis")):
        length = float(np.linalg.norm(v))
        if length < 0.5 or (line is not None and abs(float(v @ line)) / length > 0.5):
            continue
        cands.append((1.0 - length, name, v))
    cands.sort(key=lambda c: c[0])
    if len(cands) == 1 or (len(cands) == 2 and cands[0][0] < 0.5 * cands[1][0]):
        return cands[0][2], cands[0][1] + " (the centres lie on a line)"
    raise PlacerecError("cannot tell which way is up: the camera centres lie on a line and the cameras' "
                        "orientations fit both a forward and an upward camera; pass --up (+z, -y, ...) naming the "
                        "model's up axis")


def heading_deg(forward_xy: np.ndarray) -> float:
    """placerec's heading (degrees, 0 facing +y, counter-clockwise) of a direction in the map plane."""
    return math.degrees(math.atan2(-forward_xy[0], forward_xy[1])) % 360.0


def pose_rows(poses: list[CameraPose], frame: np.ndarray, images: Path, out: Path
              ) -> tuple[list[dict[str, object]], str]:
    """Manifest rows (path relative to ``out``, x, y, heading, z[, timestamp]) and where headings come from."""
    up = frame[2]
    tilt = np.mean([abs(float(p.axis(2) @ up)) for p in poses])
    axis, source = (2, "the optical axis") if tilt < 0.7 else (1, "the image's up axis (-y): the cameras look up "
                                                                "or down")
    rows: list[dict[str, object]] = []
    for p in poses:
        f = p.axis(axis) * (1.0 if axis == 2 else -1.0)
        c = frame @ p.centre
        fx, fy = float(f @ frame[0]), float(f @ frame[1])
        row: dict[str, object] = {"path": os.path.relpath(images / p.name, out), "x": _tidy(round(float(c[0]), 5)),
                                  "y": _tidy(round(float(c[1]), 5)),
                                  "heading": _tidy(round(heading_deg(np.array([fx, fy])), 3) % 360.0)
                                  if math.hypot(fx, fy) > 1e-6 else "", "z": _tidy(round(float(c[2]), 5))}
        if p.timestamp is not None:
            row["timestamp"] = p.timestamp
        rows.append(row)
    return rows, source
