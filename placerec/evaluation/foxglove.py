"""Runs for Foxglove (``--foxglove``): the same entities as the Rerun recording
(:mod:`placerec.evaluation.viewer`), as Foxglove's own message types, to an MCAP file or a live
WebSocket server. The ``foxglove-sdk`` package is an optional extra (``[foxglove]``).

``--foxglove`` takes ``FILE.mcap`` (written under the write rule, renamed into place when the run ends,
so never half a file; Foxglove opens it) or ``ws://HOST:PORT`` (a server placerec starts there: open a
connection to that address in Foxglove to watch the robot live; ``ws://127.0.0.1:8765`` is Foxglove's
default).

Topics, all in the frame ``map`` (x, y metres; z 0): ``/placerec/map/references`` (PointCloud, once),
``/placerec/map/candidates`` (PointCloud: the frame's top-k), ``/placerec/map/estimate`` and
``/placerec/map/truth`` (PoseInFrame, heading as yaw), ``/placerec/map/particles`` (PointCloud),
``/placerec/map/trajectory`` (SceneUpdate: the paths so far), ``/placerec/query/image``
(CompressedImage), ``/placerec/query/neighbors`` (JSON: the top-k's distances and files),
``/placerec/tracker/status`` (JSON: confidence, lost, error), ``/placerec/tracker/costs`` (JSON),
``/placerec/lidar/sweep`` (PointCloud in ``lidar``). Message times: the run's start plus each frame's
seconds (the manifest's timestamps, a video's container times, or 1 / rate).
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from placerec.core.errors import OptionError, PlacerecError
from placerec.core.io import atomic_path
from placerec.core.outputs import Kind, claim

EXTRA = "the Foxglove SDK is not installed: pip install 'placerec[foxglove]' (the foxglove-sdk package)"
PREFIX = "/placerec"
MAGIC = b"\x89MCAP0\r\n"


def _mcap_own(path: Path) -> str | None:
    try:
        with path.open("rb") as f:
            head = f.read(1 << 16)
    except OSError:
        return "not readable"
    if not head.startswith(MAGIC):
        return "not an MCAP file"
    return None if b"placerec" in head else "an MCAP file of another application"


MCAP = Kind("MCAP recording", False, _mcap_own)


@dataclass
class FoxgloveTarget:
    """``file`` (an .mcap) or ``host``/``port`` of a live server."""

    file: Path | None = None
    host: str = "127.0.0.1"
    port: int = 8765

    @classmethod
    def parse(cls, spec: str | Path | None) -> FoxgloveTarget | None:
        if spec is None:
            return None
        text = str(spec)
        if text.startswith("ws://"):
            host, _, port = text[len("ws://"):].rstrip("/").partition(":")
            try:
                return cls(host=host or "127.0.0.1", port=int(port or 8765))
            except ValueError:
                raise OptionError(f"--foxglove {text}: expected ws://HOST:PORT, e.g. ws://127.0.0.1:8765") from None
        if Path(text).suffix != ".mcap":
            raise OptionError(f"--foxglove {text}: name a FILE.mcap, or ws://HOST:PORT for a live server")
        return cls(file=Path(text))

    def claim(self, inputs: Sequence[str | Path | None] = (), overwrite: bool = False) -> None:
        if self.file is not None:
            claim(self.file, MCAP, inputs, overwrite, option="--foxglove")


def _sdk() -> Any:
    try:
        import foxglove
    except ImportError:
        raise PlacerecError(EXTRA) from None
    return foxglove


def _quat(heading_deg: float) -> Any:
    """placerec's heading (0 facing +y, counter-clockwise) as a yaw about z from +x."""
    yaw = math.radians(heading_deg + 90.0)
    return math.sin(yaw / 2), math.cos(yaw / 2)


@dataclass
class FoxgloveViewer:
    """One run to Foxglove, made by :func:`open_foxglove`; the methods of the Rerun :class:`Viewer`."""

    fg: Any
    ctx: Any
    t0_ns: int = field(default_factory=time.time_ns)
    now_ns: int = 0
    frame: int = 0
    paths: dict[str, tuple[list[tuple[float, float]], list[int]]] = field(default_factory=dict)
    channels: dict[str, Any] = field(default_factory=dict)

    def _ch(self, topic: str, kind: str | None) -> Any:
        if topic not in self.channels:
            fg = self.fg
            self.channels[topic] = (getattr(fg.channels, f"{kind}Channel")(PREFIX + topic, context=self.ctx)
                                    if kind else fg.Channel(PREFIX + topic, message_encoding="json", context=self.ctx))
        return self.channels[topic]

    def _log(self, topic: str, msg: Any, kind: str | None = None, at_start: bool = False) -> None:
        self._ch(topic, kind).log(msg, log_time=self.t0_ns if at_start else (self.now_ns or self.t0_ns))

    def _stamp(self, at_start: bool = False) -> Any:
        ns = self.t0_ns if at_start else (self.now_ns or self.t0_ns)
        return self.fg.messages.Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)

    def _cloud(self, topic: str, xy: np.ndarray, extra: np.ndarray | None = None, frame: str = "map",
               at_start: bool = False) -> None:
        m = self.fg.messages
        pts = np.asarray(xy, np.float32).reshape(len(xy), -1)
        pts = pts[np.isfinite(pts).all(1)]
        cols = np.zeros((len(pts), 3), np.float32)
        cols[:, : min(3, pts.shape[1])] = pts[:, :3]
        fields = [m.PackedElementField(name=n, offset=4 * i, type=m.PackedElementFieldNumericType.Float32)
                  for i, n in enumerate("xyz")]
        if extra is not None:
            cols = np.c_[cols, np.asarray(extra, np.float32)[: len(cols)]]
            fields.append(m.PackedElementField(name="intensity", offset=12,
                                               type=m.PackedElementFieldNumericType.Float32))
        self._log(topic, m.PointCloud(timestamp=self._stamp(at_start), frame_id=frame, point_stride=4 * cols.shape[1],
                                      fields=fields, data=np.ascontiguousarray(cols, np.float32).tobytes()),
                  "PointCloud", at_start)

    def _pose(self, topic: str, x: float, y: float, heading: float | None) -> None:
        m = self.fg.messages
        s, c = _quat(heading) if heading is not None and math.isfinite(heading) else (0.0, 1.0)
        self._log(topic, m.PoseInFrame(timestamp=self._stamp(), frame_id="map",
                                       pose=m.Pose(position=m.Vector3(x=x, y=y, z=0.0),
                                                   orientation=m.Quaternion(x=0.0, y=0.0, z=s, w=c))),
                  "PoseInFrame")

    # -- the Viewer's methods
    def drain(self, flush: bool = False) -> None:
        pass

    def at(self, frame: int, seconds: float | None = None) -> None:
        self.frame = int(frame)
        sec = seconds if seconds is not None and np.isfinite(seconds) else 0.1 * frame
        self.now_ns = self.t0_ns + int(round(float(sec) * 1e9))

    def references(self, xy: np.ndarray, labels: Sequence[str] | np.ndarray) -> None:
        names = np.asarray([str(v) for v in labels])
        _, cls = np.unique(names, return_inverse=True)
        self._cloud("/map/references", np.asarray(xy, np.float64).reshape(-1, 2), cls.astype(np.float32),
                    at_start=True)  # the map, at the run's first moment: a player shows it from the start

    def query(self, image: Path | None, ref_files: Sequence[Path], distances: np.ndarray,
              cand_xy: np.ndarray) -> None:
        m = self.fg.messages
        if image is not None and Path(image).is_file():
            data, fmt = _jpeg_or_png(Path(image))
            self._log("/query/image", m.CompressedImage(timestamp=self._stamp(), frame_id="camera", data=data,
                                                        format=fmt), "CompressedImage")
        d = [float(v) if np.isfinite(v) else None for v in np.asarray(distances, np.float64)]
        self._log("/query/neighbors", {"frame": self.frame, "distances": d, "files": [str(f) for f in ref_files]})
        self._cloud("/map/candidates", np.asarray(cand_xy, np.float64).reshape(-1, 2))

    def answer(self, x: float, y: float, confidence: float, truth: tuple[float, float] | None,
               correct: bool | None) -> None:
        self.fix(x, y, confidence, False, truth, "", record_path=False)
        if correct is not None:
            self._log("/query/correct", {"frame": self.frame, "correct": bool(correct)})

    def fix(self, x: float | None, y: float | None, confidence: float | None, lost: bool,
            truth: tuple[float, float] | None = None, sequence: str = "", heading: float | None = None,
            record_path: bool = True) -> None:
        at = None if x is None or y is None or lost or not np.isfinite([x, y]).all() else (float(x), float(y))
        status: dict[str, Any] = {"frame": self.frame, "lost": bool(lost),
                                  "confidence": None if confidence is None else float(confidence)}
        if at is not None:
            self._pose("/map/estimate", at[0], at[1], heading)
            if record_path:
                self.path(f"estimate{'/' + sequence if sequence else ''}", at, [0, 120, 255])
        if truth is not None and np.isfinite(truth).all():
            self.truth(truth, sequence)
            if at is not None:
                status["error_m"] = float(math.hypot(at[0] - truth[0], at[1] - truth[1]))
        self._log("/tracker/status", status)

    def truth(self, xy: tuple[float, float], sequence: str = "") -> None:
        self._pose("/map/truth", float(xy[0]), float(xy[1]), None)
        self.path(f"truth{'/' + sequence if sequence else ''}", xy, [40, 200, 40])

    def path(self, entity: str, point: tuple[float, float], color: Sequence[int]) -> None:
        self.paths.setdefault(entity, ([], list(color)))[0].append((float(point[0]), float(point[1])))

    def pose(self, entity: str, pose: np.ndarray, color: Sequence[int]) -> None:
        x, y, h = (float(v) for v in pose[:3])
        self._pose("/" + entity.strip("/"), x, y, h)

    def particles(self, p: np.ndarray, w: np.ndarray) -> None:
        self._cloud("/map/particles", np.asarray(p)[:, :2], np.asarray(w, np.float32))

    def costs(self, costs: np.ndarray) -> None:
        c = np.asarray(costs, np.float64)
        self._log("/tracker/costs", {"frame": self.frame, "costs": [float(v) if np.isfinite(v) else None for v in c]})

    def sweep(self, points: np.ndarray) -> None:
        self._cloud("/lidar/sweep", np.asarray(points, np.float32), frame="lidar")

    def finish(self, timeout_s: float | None = None) -> None:
        """The paths so far as one scene update (lines in the map)."""
        if not self.paths:
            return
        m = self.fg.messages
        ents = []
        for name, (pts, color) in self.paths.items():
            line = m.LinePrimitive(type=m.LinePrimitiveLineType.LineStrip, thickness=0.04,
                                   points=[m.Point3(x=a, y=b, z=0.0) for a, b in pts],
                                   color=m.Color(r=color[0] / 255, g=color[1] / 255, b=color[2] / 255, a=1.0))
            ents.append(m.SceneEntity(timestamp=self._stamp(), frame_id="map", id=name, lines=[line]))
        self._log("/map/trajectory", m.SceneUpdate(entities=ents), "SceneUpdate")


def _jpeg_or_png(f: Path) -> tuple[bytes, str]:
    suffix = f.suffix.lower()
    if suffix in (".jpg", ".jpeg", ".png"):
        return f.read_bytes(), "png" if suffix == ".png" else "jpeg"
    import cv2

    img = cv2.imread(str(f), cv2.IMREAD_COLOR)
    return (cv2.imencode(".jpg", img)[1].tobytes() if img is not None else b""), "jpeg"


@contextlib.contextmanager
def open_foxglove(target: FoxgloveTarget | None, name: str) -> Iterator[FoxgloveViewer | None]:
    """A run named ``name`` to ``target`` (None: nothing): an MCAP file written beside its name and
    renamed into place when the block ends without an error, or a live server stopped at the end."""
    if target is None:
        yield None
        return
    fg = _sdk()
    ctx = fg.Context()
    viewer = FoxgloveViewer(fg, ctx)
    if target.file is None:
        try:
            server = fg.start_server(name=f"placerec: {name}", host=target.host, port=target.port, context=ctx)
        except Exception as e:  # the port is taken, or the host is not this machine's
            raise PlacerecError(f"--foxglove ws://{target.host}:{target.port}: cannot listen there ({e}); choose "
                                "another port") from None
        try:
            yield viewer
            viewer.finish()
        finally:
            server.stop()
        return
    with atomic_path(target.file) as tmp:
        writer = fg.open_mcap(tmp, allow_overwrite=True, context=ctx)
        try:
            writer.write_metadata("placerec", {"run": name})  # near the file's start: marks it placerec's
            yield viewer
            viewer.finish()
        finally:
            writer.close()
