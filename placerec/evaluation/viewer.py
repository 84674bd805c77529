"""Runs in the Rerun viewer (``--rerun``): the map, every query with its top-k references, the
trajectories, the tracker's particles or sequence-match costs, confidence and ``lost`` over time,
LiDAR sweeps and odometry paths. The ``rerun-sdk`` package is an optional extra (``[viz]``).

``--rerun`` takes one of

* ``FILE.rrd``: a recording file (written atomically under the write rule; ``rerun FILE.rrd`` opens it);
* ``spawn``: start a local viewer and stream to it (a desktop with the viewer installed);
* ``rerun+http://HOST:PORT/proxy``: stream to a viewer already running there (``rerun`` listens on
  ``rerun+http://127.0.0.1:9876/proxy`` by default).

Entity paths (the README's table): ``map/references`` (points coloured by place, static),
``map/candidates`` (the frame's top-k), ``map/estimate`` and ``map/truth`` (this frame),
``map/trajectory/estimate`` and ``map/trajectory/truth`` (paths so far), ``map/particles``,
``map/odometry/METHOD``, ``query/image``, ``query/top/J`` (reference thumbnails),
``query/distances`` (bar chart of the top-k distances), ``tracker/confidence``, ``tracker/lost``,
``tracker/error_m``, ``tracker/costs`` (sequence matching's cost of each reference or place),
``lidar/sweep``. Timelines: ``frame`` (the frame's position in the run) and ``timestamp``
(seconds, from the manifest's ``timestamp`` or the frame rate).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from placerec.core.errors import OptionError, PlacerecError, one_line
from placerec.core.io import atomic_path, name_part
from placerec.core.outputs import Kind, claim

APP_ID = "placerec"
EXTRA = "the Rerun SDK is not installed: pip install 'placerec[viz]' (the rerun-sdk package)"
THUMB_PX = 96  # the longer side of a reference thumbnail
THUMBS = 3  # reference thumbnails per query


def _rrd_own(path: Path) -> str | None:
    try:
        from rerun.chunk import RrdReader

        stores = RrdReader(str(path)).recordings()
    except ImportError:
        return "not checked: rerun-sdk is not installed"
    except Exception:
        return "not a Rerun recording"
    if not any(s.application_id == APP_ID for s in stores):
        return "a Rerun recording of another application"
    return None


RRD = Kind("Rerun recording", False, _rrd_own)


@dataclass
class ViewerTarget:
    """Where a recording goes: ``file`` (an .rrd), ``spawn`` or ``url`` (a running viewer)."""

    file: Path | None = None
    spawn: bool = False
    url: str | None = None

    @classmethod
    def parse(cls, spec: str | Path | None) -> ViewerTarget | None:
        if spec is None:
            return None
        text = str(spec)
        if text == "spawn":
            return cls(spawn=True)
        if text.startswith(("rerun://", "rerun+http://", "rerun+https://")):
            return cls(url=text)
        if Path(text).suffix != ".rrd":
            raise OptionError(f"--rerun {text}: name a FILE.rrd, 'spawn', or a viewer's rerun+http://HOST:PORT/proxy")
        return cls(file=Path(text))

    def claim(self, inputs: Iterable[str | Path | None] = (), overwrite: bool = False) -> None:
        """The write rule for a recording file, before anything is computed."""
        if self.file is not None:
            claim(self.file, RRD, inputs, overwrite, option="--rerun")


def _rerun() -> Any:
    try:
        import rerun
    except ImportError:
        raise PlacerecError(EXTRA) from None
    return rerun


@dataclass
class Viewer:
    """One recording of a run, made by :func:`open_viewer`."""

    rec: Any
    rr: Any
    paths: dict[str, tuple[list[list[float]], list[int]]] = field(default_factory=dict)
    _thumbs: dict[str, bytes] = field(default_factory=dict)
    stream: Any = None  # a file recording: Rerun's bytes, which placerec writes itself (see open_viewer)
    out: Any = None  # the open temporary file they go to

    def drain(self, flush: bool = False) -> None:
        """Write what the recording has encoded to the file, once, at the end (a full disk is an OSError here,
        in this thread: Rerun's own file writer only logged it and could then wait forever). Reads taken
        part-way and joined failed Rerun's CRC check, so the recording stays in memory until then: its
        size, e.g. 127 KB for 8 queries with their thumbnails."""
        if self.stream is not None:
            data = self.stream.read(flush=flush)
            if data:
                self.out.write(data)

    def at(self, frame: int, seconds: float | None = None) -> None:
        """Set the time of what is logged next."""
        self.rec.set_time("frame", sequence=int(frame))
        if seconds is not None and np.isfinite(seconds):
            self.rec.set_time("timestamp", duration=float(seconds))

    def references(self, xy: np.ndarray, labels: Sequence[str] | np.ndarray) -> None:
        """The map: every reference with a position, coloured by its place (static)."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        ok = np.isfinite(xy).all(1)
        names = np.asarray([str(v) for v in labels])
        _, cls = np.unique(names, return_inverse=True)
        self.rec.log("map/references", self.rr.Points2D(xy[ok], class_ids=cls[ok], radii=0.05,
                                                        labels=names[ok] if ok.sum() <= 200 else None), static=True)

    def query(self, image: Path | None, ref_files: Sequence[Path], distances: np.ndarray,
              cand_xy: np.ndarray) -> None:
        """The frame's image, its top references as thumbnails, their distances and places."""
        rr = self.rr
        if image is not None and Path(image).is_file():
            self.rec.log("query/image", _encoded(rr, Path(image)))
        for j, f in enumerate(ref_files[:THUMBS]):
            if f is not None:
                self.rec.log(f"query/top/{j}", rr.EncodedImage(contents=self._thumb(Path(f)), media_type="image/jpeg"))
        d = np.asarray(distances, np.float64)
        self.rec.log("query/distances", rr.BarChart(np.where(np.isfinite(d), d, 0.0)))
        xy = np.asarray(cand_xy, np.float64).reshape(-1, 2)
        self.rec.log("map/candidates", rr.Points2D(xy[np.isfinite(xy).all(1)], radii=0.08, colors=[255, 170, 0]))

    def _thumb(self, f: Path) -> bytes:
        key = str(f)
        if key not in self._thumbs:
            import cv2

            img = cv2.imread(key, cv2.IMREAD_COLOR)
            if img is None:
                img = np.zeros((THUMB_PX, THUMB_PX, 3), np.uint8)
            s = THUMB_PX / max(img.shape[:2])
            img = cv2.resize(img, (max(1, round(img.shape[1] * s)), max(1, round(img.shape[0] * s))),
                             interpolation=cv2.INTER_AREA)
            self._thumbs[key] = cv2.imencode(".jpg", img)[1].tobytes()
        return self._thumbs[key]

    def answer(self, x: float, y: float, confidence: float, truth: tuple[float, float] | None,
               correct: bool | None) -> None:
        """A single image's voted answer (``evaluate``), its truth and error."""
        rr = self.rr
        self.rec.log("query/confidence", rr.Scalars(float(confidence)))
        if correct is not None:
            self.rec.log("query/correct", rr.Scalars(float(correct)))
        if np.isfinite([x, y]).all():
            self.rec.log("map/estimate", rr.Points2D([[x, y]], radii=0.15, colors=[0, 120, 255]))
        else:
            self.rec.log("map/estimate", rr.Clear(recursive=False))
        if truth is not None and np.isfinite(truth).all():
            self.rec.log("map/truth", rr.Points2D([truth], radii=0.12, colors=[40, 200, 40]))
            if np.isfinite([x, y]).all():
                self.rec.log("query/error_m", rr.Scalars(float(np.hypot(x - truth[0], y - truth[1]))))

    def fix(self, x: float | None, y: float | None, confidence: float | None, lost: bool,
            truth: tuple[float, float] | None = None, sequence: str = "", heading: float | None = None) -> None:
        """The tracker's (or the single image's) answer, the truth and the error, and the paths so far
        (``heading``: Foxglove's pose carries it; here the point alone)."""
        rr = self.rr
        if confidence is not None:
            self.rec.log("tracker/confidence", rr.Scalars(float(confidence)))
        self.rec.log("tracker/lost", rr.Scalars(float(lost)))
        at = None if x is None or y is None or lost or not np.isfinite([x, y]).all() else (float(x), float(y))
        if at is not None:
            self.rec.log("map/estimate", rr.Points2D([at], radii=0.15, colors=[0, 120, 255]))
            self.path(f"map/trajectory/estimate{_part(sequence)}", at, [0, 120, 255])
        else:
            self.rec.log("map/estimate", rr.Clear(recursive=False))
        if truth is not None and np.isfinite(truth).all():
            self.truth(truth, sequence)
            if at is not None:
                self.rec.log("tracker/error_m", rr.Scalars(float(np.hypot(at[0] - truth[0], at[1] - truth[1]))))

    def truth(self, xy: tuple[float, float], sequence: str = "") -> None:
        """Where the robot truly is, and its true path."""
        self.rec.log("map/truth", self.rr.Points2D([xy], radii=0.12, colors=[40, 200, 40]))
        self.path(f"map/trajectory/truth{_part(sequence)}", xy, [40, 200, 40])

    def path(self, entity: str, point: tuple[float, float], color: Sequence[int]) -> None:
        """Extend the path ``entity`` by ``point`` (logged whole, static, when the recording ends)."""
        self.paths.setdefault(entity, ([], list(color)))[0].append([float(point[0]), float(point[1])])

    def pose(self, entity: str, pose: np.ndarray, color: Sequence[int]) -> None:
        """A pose (x, y, heading in placerec's convention) as a point and an arrow 0.5 m forward."""
        x, y, h = (float(v) for v in pose[:3])
        a = np.radians(h)
        self.rec.log(entity, self.rr.Arrows2D(origins=[[x, y]], vectors=[[-0.5 * np.sin(a), 0.5 * np.cos(a)]],
                                              colors=[list(color)]))

    def particles(self, p: np.ndarray, w: np.ndarray) -> None:
        """A particle filter's particles (x, y), bigger where heavier."""
        w = np.asarray(w, np.float64)
        r = 0.02 + 0.1 * w / max(float(w.max()), 1e-12)
        self.rec.log("map/particles", self.rr.Points2D(np.asarray(p)[:, :2], radii=r, colors=[200, 60, 200]))

    def costs(self, costs: np.ndarray) -> None:
        """Sequence matching's cost of each reference (route) or place this frame."""
        c = np.asarray(costs, np.float64)
        self.rec.log("tracker/costs", self.rr.BarChart(np.where(np.isfinite(c), c, 0.0)))

    def sweep(self, points: np.ndarray) -> None:
        """A LiDAR sweep in the sensor's frame."""
        self.rec.log("lidar/sweep", self.rr.Points3D(np.asarray(points, np.float32), radii=0.02))

    def finish(self, timeout_s: float | None = None) -> None:
        """Log the paths whole and flush (waiting at most ``timeout_s`` where given); a file recording's
        last bytes, its footer included, are written after the stream is closed."""
        for entity, (pts, color) in self.paths.items():
            self.rec.log(entity, self.rr.LineStrips2D([pts], colors=[color], radii=0.03), static=True)
        if timeout_s is None:
            self.rec.flush()
        else:
            self.rec.flush(timeout_sec=timeout_s)
        self.rec.disconnect()
        self.drain(flush=True)


def _part(sequence: str) -> str:
    return f"/{name_part(sequence)}" if sequence else ""


def _encoded(rr: Any, f: Path) -> Any:
    suffix = f.suffix.lower()
    if suffix in (".jpg", ".jpeg", ".png"):
        return rr.EncodedImage(contents=f.read_bytes(), media_type="image/png" if suffix == ".png" else "image/jpeg")
    import cv2

    img = cv2.imread(str(f), cv2.IMREAD_COLOR)
    return rr.Image(img[:, :, ::-1] if img is not None else np.zeros((8, 8, 3), np.uint8))


STREAM_TIMEOUT_S = 30.0  # a viewer that has not taken the recording by then is reported, not waited on


def _check_stream(target: ViewerTarget) -> None:
    """Refuse at once, in one line, a stream no viewer will take: ``spawn`` without a display, a URL
    where nothing listens (Rerun itself would wait for ever)."""
    import os
    import socket
    import sys
    from urllib.parse import urlparse

    if target.spawn:
        if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise PlacerecError("--rerun spawn: no display here (neither DISPLAY nor WAYLAND_DISPLAY is set); write "
                                "a FILE.rrd and open it with rerun FILE.rrd where there is one")
        return
    u = urlparse(str(target.url))
    host, port = u.hostname or "127.0.0.1", u.port or 9876
    try:
        socket.create_connection((host, port), timeout=3).close()
    except OSError as e:
        raise PlacerecError(f"--rerun {target.url}: no viewer listens at {host}:{port} ({e.strerror or e}); start "
                            "one there with rerun, or write a FILE.rrd") from None


class Tee:
    """Each call made on every one of several viewers (``--rerun`` and ``--foxglove`` together)."""

    def __init__(self, viewers: list[Any]) -> None:
        self.viewers = viewers

    def __getattr__(self, name: str) -> Any:
        calls = [getattr(v, name) for v in self.viewers]

        def each(*args: Any, **kw: Any) -> None:
            for c in calls:
                c(*args, **kw)

        return each


@contextlib.contextmanager
def open_viewer(target: ViewerTarget | None, name: str, foxglove: Any = None) -> Iterator[Viewer | None]:
    """A recording named ``name`` going to ``target`` (None: no recording), and to ``foxglove`` (a
    :class:`~placerec.evaluation.foxglove.FoxgloveTarget`) too where given. A file is written beside
    its name and renamed into place when the block ends without an error (never half a recording); a
    stream to a viewer is checked first (:func:`_check_stream`) and given at most
    :data:`STREAM_TIMEOUT_S` to drain at the end."""
    if foxglove is not None:
        from typing import cast

        from placerec.evaluation.foxglove import open_foxglove

        with open_foxglove(foxglove, name) as fox, open_viewer(target, name) as rec:
            yield cast(Viewer, fox if rec is None else Tee([rec, fox]))
        return
    if target is None:
        yield None
        return
    rr = _rerun()
    if target.file is None:
        _check_stream(target)
    rec = rr.RecordingStream(APP_ID)
    rec.send_recording_name(name)
    viewer = Viewer(rec, rr)
    if target.file is None:
        if target.spawn:
            rec.spawn()
        else:
            rec.connect_grpc(target.url)
        yield viewer
        try:
            viewer.finish(STREAM_TIMEOUT_S)
        except Exception as e:  # the viewer went away: the run's results stand, the recording is incomplete
            raise PlacerecError(f"--rerun {target.url or 'spawn'}: the viewer did not take the whole recording "
                                f"within {STREAM_TIMEOUT_S:g} s ({e}); write a FILE.rrd instead") from None
        return
    with atomic_path(target.file) as tmp:
        viewer.stream = rec.binary_stream()
        try:
            with tmp.open("wb") as viewer.out:
                try:
                    yield viewer
                finally:
                    viewer.finish()
        except OSError as e:  # a full disk: never half a recording
            raise PlacerecError(f"--rerun {target.file}: the recording could not be written ({e.strerror or e}); "
                                "free some disk space or name another file (nothing was written)") from None
        _check_complete(tmp, target.file)


def _check_complete(tmp: Path, file: Path) -> None:
    """Rerun's file writer reports a failed write (a full disk) only in its log and leaves the file cut short:
    a recording renamed into place must read to its footer."""
    import warnings

    from rerun.chunk import RrdReader

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # "RRD file has no footer": the writer did not finish it
            RrdReader(str(tmp)).recordings()
    except Exception as e:
        raise PlacerecError(f"--rerun {file}: the recording could not be written whole ({one_line(str(e))[:120]}); "
                            "free some disk space or name another file (nothing was written)") from None


def reference_files(loc: Any) -> list[Path | None] | None:
    """The image of each candidate id of ``loc`` (an index's references), None for a classifier."""
    index = getattr(loc, "index", None)
    if index is None or not getattr(index, "references", None):
        return None
    return [Path(r["path"]) if r.get("path") else None for r in index.references]


def record_frame(viewer: Viewer, image: Path | None, refs: list[Path | None] | None, ids: np.ndarray,
                 scores: np.ndarray, xy: np.ndarray) -> None:
    """One query's image, its valid candidates (id >= 0) and their thumbnails where ``refs`` has them."""
    ok = np.asarray(ids) >= 0
    files = [refs[int(c)] for c in np.asarray(ids)[ok]] if refs is not None else []
    viewer.query(image, [f for f in files if f is not None], np.asarray(scores)[ok], np.asarray(xy)[ok])


def record_queries(viewer: Viewer, loc: Any, manifest: Any, results: Sequence[Any], k: int,
                   correct: Any = None) -> None:
    """An evaluation's queries (``results``, one per row of ``manifest``): the map, then per query its
    image, top ``k`` candidates, voted answer, truth and whether the answer was right."""
    viewer.references(loc.place_xy, loc.place_labels(loc.label_kind))
    refs = reference_files(loc) if getattr(loc, "inputs", "images") == "images" else None
    truth = manifest.xy() if manifest.has_xy else None
    for j, r in enumerate(results):
        viewer.at(j)
        image = manifest.files[j] if getattr(loc, "inputs", "images") == "images" else None
        record_frame(viewer, image, refs, r.ids[:k], r.scores[:k], r.xy[:k])
        a = r.answer
        viewer.answer(a.x, a.y, a.confidence, None if truth is None else (float(truth[j, 0]), float(truth[j, 1])),
                      None if correct is None else bool(correct[j]))
