"""Videos and live cameras where ``query``, ``track`` and ``serve`` take frames.

Two ways in, by what the source is:

- **a video file** has an end, so it is read first: :func:`video_frames` ingests it
  (:func:`placerec.data.ingest.ingest_video`: its frames thinned, with the container's times) into a
  temporary folder, and the frames are answered or tracked as any manifest is (worker processes,
  batches, the offline trackers). Answers name a frame ``VIDEO#t=SECONDS`` (a media-fragment time).
- **a camera** (a device index or a stream URL) has no end: :func:`stream` answers each frame as it
  is decoded, through :class:`~placerec.apps.serve.Server` (one request a frame; with ``track`` its
  causal tracker, ``dt`` from the frames' times), until the stream ends or Ctrl-C.
"""

from __future__ import annotations

import json
import logging
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import cv2

from placerec.apps.serve import Server
from placerec.data.video import frames

log = logging.getLogger(__name__)


def frame_name(source: str | Path, time: float) -> str:
    """``SOURCE#t=SECONDS``; a URL without its user, password and query string (a camera's token would
    otherwise be in every answer and log line)."""
    s = str(source)
    if "://" in s:
        from urllib.parse import urlsplit, urlunsplit

        u = urlsplit(s)
        host = u.hostname or ""
        netloc = f"[{host}]" if ":" in host else host
        s = urlunsplit((u.scheme, netloc + (f":{u.port}" if u.port else ""), u.path, "", ""))
    return f"{s}#t={time:.3f}"


@contextmanager
def video_frames(video: str | Path, every: int = 1, fps: float | None = None
                 ) -> Iterator[tuple[Path, dict[str, str], dict[str, Any]]]:
    """Within it: (the manifest of ``video``'s frames in a temporary folder, each frame's resolved path
    and manifest path -> its name ``VIDEO#t=SECONDS``, the ingest's summary); the folder is removed on
    exit. Ctrl-C while it decodes stops the decoding: the frames so far are answered (warned)."""
    from placerec.data.ingest import ingest_video
    from placerec.data.manifest import read_manifest

    with tempfile.TemporaryDirectory(prefix="placerec-video-") as tmp:
        out = Path(tmp) / "frames"
        summary = ingest_video(video, out, every=every, fps=fps, interruptible=True)
        m = read_manifest(out / "manifest.csv")
        names = {}
        for f, r in zip(m.files, m.rows):  # a result names a frame by its file, or its manifest row's path
            names[str(f)] = names[str(r["path"])] = frame_name(video, float(r["timestamp"]))
        yield out / "manifest.csv", names, summary


def stream(server: Server, source: str | Path, every: int = 1, fps: float | None = None) -> Iterator[dict[str, Any]]:
    """One answer per decoded frame of ``source`` (``serve``'s JSON object, ``query`` named
    ``SOURCE#t=SECONDS``, plus ``frame`` and ``time``); a frame that cannot be answered gives
    ``{"error": ...}`` and the stream goes on. Each frame passes through one file in a temporary
    folder (the localizer reads images from files), written as ``placerec ingest`` writes a video's
    (:data:`~placerec.data.ingest.JPEG_QUALITY`), so a frame is answered alike by every path."""
    from placerec.data.ingest import JPEG_QUALITY

    with tempfile.TemporaryDirectory(prefix="placerec-camera-") as tmp:
        path = Path(tmp) / "frame.jpg"
        last: float | None = None
        for f in frames(source, every, fps):
            if not cv2.imwrite(str(path), f.image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]):
                raise OSError(f"{path}: could not write the frame (disk full?)")
            req: dict[str, Any] = {"path": str(path)}
            if last is not None:
                req["dt"] = min(max(f.time - last, 0.0), 60.0)
            last = f.time
            res = server.handle(json.dumps(req)) or {}
            if "query" in res:
                res["query"] = frame_name(source, f.time)
            res["frame"], res["time"] = f.index, f.time
            yield res
