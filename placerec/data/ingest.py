"""Stage: frames and odometry out of a ROS bag (``placerec ingest``).

Reads ROS 1 bags (``.bag``) and ROS 2 bags (a folder with ``metadata.yaml``, SQLite or MCAP)
with the pure-Python `rosbags <https://pypi.org/project/rosbags/>`_ library, and writes
``DIR/frames/NNNNNN.{jpg,png}`` and ``DIR/manifest.csv`` with ``path``, ``timestamp`` (seconds,
the image header's stamp, else the bag's receive time), ``sequence`` and, with an odometry topic
(``nav_msgs/Odometry``), ``x_odom``, ``y_odom``, ``heading_odom`` interpolated to each image's
time. ``placerec track`` reads that manifest as it is.

Images: ``sensor_msgs/CompressedImage`` (JPEG or PNG bytes, written as they are after a decode
check) or ``sensor_msgs/Image`` (``mono8``, ``rgb8``, ``bgr8``, ``rgba8``, ``bgra8``, ``mono16``,
written as PNG). Heading: the odometry's yaw turned into placerec's convention (degrees
counter-clockwise, 0 = +y): ``heading = yaw - 90``, so the robot's ROS forward axis (+x of
``base_link``) is placerec's forward.

The output folder is built under a temporary name and switched in whole; it must be new or
empty, or an earlier ingest output (``ingest.json``) with ``overwrite``.
"""

from __future__ import annotations

import logging
import math
import re
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from placerec.core import progress
from placerec.core.errors import OptionError, PlacerecError
from placerec.core.io import atomic_dir, write_json
from placerec.core.outputs import Kind, claim, json_object, table
from placerec.data.manifest import write_manifest

log = logging.getLogger(__name__)

IMAGE_TYPES = ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image")
ODOM_TYPES = ("nav_msgs/msg/Odometry",)
ENCODINGS = {"mono8": (1, np.uint8), "rgb8": (3, np.uint8), "bgr8": (3, np.uint8), "rgba8": (4, np.uint8),
             "bgra8": (4, np.uint8), "mono16": (1, np.uint16)}


def _reader(bag: Path) -> Any:
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError:  # pragma: no cover - a dependency of placerec
        raise PlacerecError("placerec ingest needs the rosbags package: pip install rosbags") from None
    if not bag.exists():
        raise PlacerecError(f"{bag}: no such bag (a ROS 1 .bag file or a ROS 2 bag folder)")
    if bag.is_dir() and not (bag / "metadata.yaml").is_file():
        raise PlacerecError(f"{bag}: a folder without metadata.yaml, so not a ROS 2 bag; pass the bag's own folder "
                            "or a ROS 1 .bag file")
    try:
        reader = AnyReader([bag], default_typestore=get_typestore(Stores.LATEST))
        reader.open()
    except Exception as e:  # rosbags raises several error types for a bad or foreign file
        raise PlacerecError(f"{bag}: not a readable ROS bag ({type(e).__name__}: {e}); pass a ROS 1 .bag file "
                            "or a ROS 2 bag folder (metadata.yaml)") from None
    return reader


def _topic(reader: Any, bag: Path, name: str, kinds: tuple[str, ...], what: str) -> list[Any]:
    conns = [c for c in reader.connections if c.topic == name]
    if not conns:
        known = sorted({f"{c.topic} ({c.msgtype})" for c in reader.connections})
        raise PlacerecError(f"{bag}: no topic {name!r}; its topics: {', '.join(known) or 'none'}")
    bad = [c for c in conns if c.msgtype not in kinds]
    if bad:
        raise PlacerecError(f"{bag}: topic {name!r} is {bad[0].msgtype}, not {what} ({' or '.join(kinds)})")
    return conns


def _stamp(msg: Any, t_bag: int) -> float:
    st = getattr(getattr(msg, "header", None), "stamp", None)
    if st is not None:
        ns = int(st.sec) * 1_000_000_000 + int(st.nanosec)
        if ns > 0:
            return ns / 1e9
    return t_bag / 1e9


def _image_bytes(msg: Any, where: str) -> tuple[bytes, str]:
    if hasattr(msg, "format"):  # CompressedImage
        data = bytes(msg.data)
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise PlacerecError(f"{where}: compressed image (format {msg.format!r}) does not decode")
        ext = ".png" if data[:4] == b"\x89PNG" else ".jpg"
        return data, ext
    enc = str(msg.encoding).lower()
    if enc not in ENCODINGS:
        raise PlacerecError(f"{where}: image encoding {msg.encoding!r} is not supported (supported: "
                            f"{', '.join(ENCODINGS)})")
    ch, dt = ENCODINGS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    raw = np.frombuffer(bytes(msg.data), np.uint8)
    if raw.size < h * step or step < w * ch * np.dtype(dt).itemsize:
        raise PlacerecError(f"{where}: image data holds {raw.size} bytes, {h} rows of {step} expected")
    rows = raw[: h * step].reshape(h, step)[:, : w * ch * np.dtype(dt).itemsize]
    img = np.ascontiguousarray(rows).view(dt).reshape(h, w, ch)
    if int(getattr(msg, "is_bigendian", 0)) and dt == np.uint16:
        img = img.byteswap()
    if enc in ("rgb8", "rgba8"):
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR if ch == 3 else cv2.COLOR_RGBA2BGRA)
    ok, buf = cv2.imencode(".png", img if ch > 1 else img[..., 0])
    if not ok:
        raise PlacerecError(f"{where}: could not encode the image as PNG")
    return buf.tobytes(), ".png"


def _yaw(q: Any) -> float:
    return math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))


def interpolate_odometry(t: np.ndarray, t_odom: np.ndarray, x: np.ndarray, y: np.ndarray,
                         heading: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x, y and heading (degrees, unwrapped for the interpolation) at times ``t``; held at the
    first/last odometry message outside its time range."""
    order = np.argsort(t_odom, kind="stable")
    t_odom, x, y, heading = t_odom[order], x[order], y[order], heading[order]
    hu = np.degrees(np.unwrap(np.radians(heading)))
    return np.interp(t, t_odom, x), np.interp(t, t_odom, y), np.interp(t, t_odom, hu) % 360.0


FRAME_NAME = re.compile(r"^\d{6}\.(jpg|png)$")


def _foreign(out: Path) -> list[str]:
    """Entries of an earlier ingest folder that ``ingest`` did not write (they would be lost): other
    names, and a manifest.csv without ingest's columns."""
    bad = [e.name for e in out.iterdir() if e.name not in ("ingest.json", "manifest.csv", "frames")]
    if (out / "manifest.csv").is_file() and table("path", "timestamp", "sequence").own(out / "manifest.csv"):
        bad.append("manifest.csv")
    frames = out / "frames"
    if frames.is_dir():
        bad += [f"frames/{e.name}" for e in frames.iterdir() if not (e.is_file() and FRAME_NAME.match(e.name))]
    elif frames.exists():
        bad.append("frames")
    return sorted(bad)


def _is_ingest(path: Path) -> str | None:
    """None when ``path/ingest.json`` is the summary an ingest wrote (a bag's: its bag, topic and frame
    count; a video's or a model's: its source and kind)."""
    keys = set(json_object(path / "ingest.json") or {})
    return None if {"bag", "image_topic", "frames"} <= keys or {"source", "kind", "frames"} <= keys else \
        "no placerec ingest.json"


INGEST = Kind("ingest", True, _is_ingest, entries=_foreign)


def check_ingest_out(out: Path, overwrite: bool, bag: Path | None = None) -> None:
    """The write-safety rule (:func:`placerec.core.outputs.claim`) for ``ingest --out``: new or empty, or
    (with ``overwrite``) an earlier ingest holding only what ingest writes (frames included): it is
    replaced whole, so anything else in it would be lost."""
    claim(out, INGEST, [bag], overwrite)


def ingest(bag: str | Path, out: str | Path, image_topic: str, odom_topic: str | None = None, every: int = 1,
           sequence: str | None = None, overwrite: bool = False) -> dict[str, Any]:
    """Write the frames of ``image_topic`` (every ``every``-th) and a manifest to ``out``.

    Returns a summary (frames, seconds, topics). Raises :class:`PlacerecError` naming the bag and
    the fix for a missing topic, a wrong message type, an undecodable image or an empty topic.
    """
    bag, out = Path(bag), Path(out)
    if every < 1:
        raise OptionError(f"--every must be >= 1, got {every}")
    check_ingest_out(out, overwrite, bag)
    reader = _reader(bag)
    try:
        img_conns = _topic(reader, bag, image_topic, IMAGE_TYPES, "an image")
        odo_conns = _topic(reader, bag, odom_topic, ODOM_TYPES, "odometry") if odom_topic else []
        t_o, x_o, y_o, h_o = [], [], [], []
        for conn, t, raw in reader.messages(connections=odo_conns) if odo_conns else ():
            msg = reader.deserialize(raw, conn.msgtype)
            p = msg.pose.pose
            t_o.append(_stamp(msg, t))
            x_o.append(float(p.position.x))
            y_o.append(float(p.position.y))
            h_o.append((math.degrees(_yaw(p.orientation)) - 90.0) % 360.0)
        if odo_conns and not t_o:
            raise PlacerecError(f"{bag}: topic {odom_topic!r} has no messages; drop --odom-topic or record odometry")
        seq = sequence or bag.stem
        rows: list[dict[str, object]] = []
        n_seen = 0
        total = sum(c.msgcount for c in img_conns)
        with atomic_dir(out) as tmp:
            (tmp / "frames").mkdir()
            for conn, t, raw in progress.track(reader.messages(connections=img_conns), total=total,
                                               desc="ingesting frames"):
                n_seen += 1
                if (n_seen - 1) % every:
                    continue
                msg = reader.deserialize(raw, conn.msgtype)
                where = f"{bag} {image_topic} message {n_seen}"
                data, ext = _image_bytes(msg, where)
                name = f"frames/{len(rows):06d}{ext}"
                (tmp / name).write_bytes(data)
                rows.append({"path": name, "timestamp": round(_stamp(msg, t), 6), "sequence": seq})
            if not rows:
                raise PlacerecError(f"{bag}: topic {image_topic!r} has no messages")
            cols = ["path", "timestamp", "sequence"]
            if t_o:
                ts = np.array([float(r["timestamp"]) for r in rows])  # type: ignore[arg-type]
                xi, yi, hi = interpolate_odometry(ts, np.array(t_o), np.array(x_o), np.array(y_o), np.array(h_o))
                for r, a, b, c in zip(rows, xi, yi, hi):
                    r.update(x_odom=round(float(a), 5), y_odom=round(float(b), 5), heading_odom=round(float(c), 4))
                cols += ["x_odom", "y_odom", "heading_odom"]
            rows.sort(key=lambda r: float(r["timestamp"]))  # type: ignore[arg-type]
            write_manifest(tmp / "manifest.csv", rows, cols)
            summary = {"bag": str(bag.resolve()), "image_topic": image_topic, "odom_topic": odom_topic,
                       "frames": len(rows), "every": every, "sequence": seq,
                       "seconds": float(rows[-1]["timestamp"]) - float(rows[0]["timestamp"]),  # type: ignore[arg-type]
                       "odometry_messages": len(t_o)}
            write_json(tmp / "ingest.json", summary)
    finally:
        reader.close()
    return summary


JPEG_QUALITY = 95  # a video's frames as files: the video is lossy already; a stream's frames are written alike


def ingest_video(video: str | Path, out: str | Path, every: int = 1, fps: float | None = None,
                 sequence: str | None = None, overwrite: bool = False, interruptible: bool = False) -> dict[str, Any]:
    """Write the frames of a video file (every ``every``-th, or at most ``fps`` a second) as
    ``out/frames/NNNNNN.jpg`` (JPEG quality 95: the video is lossy already) and a manifest with
    ``path``, ``timestamp`` (the container's seconds), ``sequence`` and ``frame`` (its index in the video).
    ``interruptible``: Ctrl-C ends the decoding and keeps the frames so far (``query`` and ``track`` of a
    video answer those); otherwise it abandons the folder (nothing is written)."""
    from placerec.data.video import check_thinning, frame_count, frames

    video, out = Path(video), Path(out)
    check_thinning(every, fps)
    check_ingest_out(out, overwrite, video)
    seq = sequence or video.stem
    rows: list[dict[str, object]] = []
    total = frame_count(video)
    kept = -(-total // every) if total is not None and fps is None else None  # what the bar counts to
    with atomic_dir(out) as tmp:
        (tmp / "frames").mkdir()
        decoded = 0
        try:
            for f in progress.track(frames(video, every, fps), total=kept, desc="ingesting frames"):
                name = f"frames/{len(rows):06d}.jpg"
                if not cv2.imwrite(str(tmp / name), f.image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]):
                    raise PlacerecError(f"{out}: could not write {name} (disk full?)")
                rows.append({"path": name, "timestamp": f.time, "sequence": seq, "frame": f.index})
                decoded = f.index + 1
        except KeyboardInterrupt:
            if not interruptible or not rows:
                raise
            log.warning("%s: decoding stopped by Ctrl-C at frame %d; the %d frames so far are used", video, decoded,
                        len(rows))
        idx = [int(r["frame"]) for r in rows]  # type: ignore[call-overload]
        spacing = (idx[-1] - idx[0]) / (len(idx) - 1) if len(idx) > 1 else float(every)
        write_manifest(tmp / "manifest.csv", rows, ["path", "timestamp", "sequence", "frame"])
        summary = {"source": str(video.resolve()), "kind": "video", "frames": len(rows), "decoded": decoded,
                   "spacing": round(spacing, 4),
                   "every": every, "fps": fps,
                   "sequence": seq, "seconds": float(rows[-1]["timestamp"]) - float(rows[0]["timestamp"])}  # type: ignore[arg-type]
        write_json(tmp / "ingest.json", summary)
    return summary


def ingest_poses(model: str | Path, out: str | Path, images: str | Path | None = None, up: str = "auto",
                 overwrite: bool = False) -> dict[str, Any]:
    """A manifest of a COLMAP sparse model's or a kapture folder's posed images (x, y, heading in the
    plane the robot drives on: :mod:`placerec.data.poses`), the images left where they are (paths
    relative to ``out``); ``ingest.json`` states the map frame's axes."""
    from placerec.data import poses as P

    model, out = Path(model), Path(out)
    check_ingest_out(out, overwrite, model)
    colmap = P.colmap_model_dir(model)
    if colmap is not None:
        kind, found = "colmap", P.read_colmap(colmap)
        root = P.colmap_images_root(colmap, found, Path(images) if images is not None else None)
    elif P.is_kapture(model):
        kind, found = "kapture", P.read_kapture(model)
        root = Path(images) if images is not None else model / "sensors" / "records_data"
    else:
        raise PlacerecError(f"{model}: neither a COLMAP model (images.txt or images.bin, or sparse/0 under it) nor a "
                            "kapture folder (sensors/records_camera.txt)")
    if not found:
        raise PlacerecError(f"{model}: the {kind} model has no posed images")
    missing = [p.name for p in found if not (root / p.name).is_file()]
    if missing:
        raise PlacerecError(f"{root / missing[0]}: no such image ({len(missing)} of the model's {len(found)} are "
                            "missing); pass --images DIR, the folder its image names are relative to")
    frame, how = P.plane_frame(found, up)
    rows, heading_from = P.pose_rows(found, frame, root, out.resolve().parent / out.name)
    cols = ["path", "x", "y", "heading", "z"] + (["kapture_timestamp"] if kind == "kapture" else [])
    for r in rows:
        if "timestamp" in r:
            r["kapture_timestamp"] = r.pop("timestamp")
    with atomic_dir(out) as tmp:
        write_manifest(tmp / "manifest.csv", rows, cols)
        axes = {name: [round(float(v), 6) for v in frame[i]] for i, name in enumerate(("x", "y", "up"))}
        summary = {"source": str(model.resolve()), "kind": kind, "frames": len(rows), "images": str(root.resolve()),
                   "map_frame": {**axes, "units": "the model's",
                                 "how": how, "heading_from": heading_from,
                                 "heading": "degrees, 0 facing +y, counter-clockwise seen from above"}}
        write_json(tmp / "ingest.json", summary)
    return summary
