"""Frames of a video file or a live camera, in order, with their times (OpenCV's ``VideoCapture``).

A *source* is a video file (:data:`VIDEO_SUFFIXES`), a camera's device index (``0``) or a stream URL
(``rtsp://``, ``http://``, ...). :func:`frames` decodes it in order and thins it (``every`` N-th frame,
or ``fps`` frames a second of the source's own clock on average: a frame whenever one is due, never two
within half a period). Times: a file's are the container's
(``CAP_PROP_POS_MSEC``, seconds from its start), a camera's the seconds since it opened. A file
that stops decoding before the frame count its header gives is warned about once, naming it: the
frames before are kept. Decoding is OpenCV's (its FFmpeg back end in the opencv-python-headless
wheels: H.264, H.265, VP8/9, MJPEG and the common containers).
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from placerec.core.errors import OptionError, PlacerecError

log = logging.getLogger(__name__)

VIDEO_SUFFIXES = (".mp4", ".mkv", ".avi", ".mov", ".webm", ".m4v", ".mpg", ".mpeg", ".ts")
STREAM_SCHEMES = ("rtsp://", "rtsps://", "rtmp://", "http://", "https://", "udp://", "tcp://", "srt://")


def is_video(path: str | Path) -> bool:
    return Path(str(path)).suffix.lower() in VIDEO_SUFFIXES


def is_camera(source: str | Path) -> bool:
    """A device index (``0``) or a stream URL: a source without an end (a file of that name is a file)."""
    s = str(source)
    return s.lower().startswith(STREAM_SCHEMES) or (s.isdigit() and not Path(s).exists())


def is_source(source: str | Path) -> bool:
    return is_video(source) or is_camera(source)


@dataclass(frozen=True)
class Frame:
    """One decoded frame: its index in the source (before thinning), time in seconds, BGR pixels."""

    index: int
    time: float
    image: np.ndarray


def check_thinning(every: int, fps: float | None) -> None:
    if every < 1:
        raise OptionError(f"--every must be >= 1, got {every}")
    if fps is not None and not fps > 0:
        raise OptionError(f"--fps must be > 0, got {fps}")
    if fps is not None and every != 1:
        raise OptionError("--every and --fps both thin the frames: give one")


def open_capture(source: str | Path) -> cv2.VideoCapture:
    # FFmpeg's own complaints (``moov atom not found``) would print beside placerec's one line: quiet them
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    s = str(source)
    if not is_camera(s):
        p = Path(s)
        if p.is_dir():
            raise PlacerecError(f"{s}: a folder, not a video file; pass the video itself (a folder of frames: "
                                "track takes it as it is, query takes its images)")
        if not p.is_file():
            raise PlacerecError(f"{s}: no such video file")
    with contextlib.suppress(AttributeError):  # OpenCV's own warnings (a missing /dev/video7) beside placerec's line
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    cap = cv2.VideoCapture(int(s) if is_camera(s) and s.isdigit() else s)
    if not cap.isOpened():
        cap.release()
        if is_camera(s):
            raise PlacerecError(f"{s}: the camera or stream cannot be opened; check the device index "
                                "(ls /dev/video*) or the URL")
        raise PlacerecError(f"{s}: OpenCV cannot open this video (corrupt or cut short, or a codec its FFmpeg "
                            "lacks); convert it with ffmpeg -i IN -c:v libx264 OUT.mp4")
    return cap


def frame_count(source: str | Path) -> int | None:
    """The frames a file's header gives (None for a camera, or where the container does not say)."""
    if is_camera(source):
        return None
    cap = open_capture(source)
    try:
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    finally:
        cap.release()
    return n if n > 0 else None


def frames(source: str | Path, every: int = 1, fps: float | None = None) -> Iterator[Frame]:
    """The frames of ``source`` in order, every ``every``-th or at most ``fps`` a second (see the module).
    Raises naming the source when it opens but yields no frame."""
    check_thinning(every, fps)
    cap = open_capture(source)
    live = is_camera(source)
    expected = None if live else (int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) or None)
    rate = cap.get(cv2.CAP_PROP_FPS) or 0.0
    t0 = time.monotonic()
    n, kept, due = 0, 0, -np.inf
    try:
        while True:
            ok, image = cap.read()
            if not ok or image is None:
                break
            if live:
                t = time.monotonic() - t0
            else:
                ms = cap.get(cv2.CAP_PROP_POS_MSEC)  # after a read: this frame's time in the container
                t = ms / 1000.0 if ms == ms and ms >= 0 else (n / rate if rate > 0 else float(n))
            i, n = n, n + 1
            if fps is not None:  # a frame when one is due: F a second on average, never two within a period
                if t < due - 1e-6:
                    continue
                due = t + 1.0 / fps if due == -np.inf else max(due + 1.0 / fps, t + 0.5 / fps)
            elif i % every:
                continue
            kept += 1
            yield Frame(i, round(float(t), 6), image)
    finally:
        cap.release()
    if n == 0:
        raise PlacerecError(f"{source}: no frame could be decoded (empty, truncated at its start, or a codec OpenCV's "
                            "FFmpeg lacks); convert it with ffmpeg -i IN -c:v libx264 OUT.mp4")
    if expected is not None and n < expected - 1:  # headers round the count; one short is no truncation
        log.warning("%s: decoding stopped at frame %d of the %d its header gives (truncated?); the %d frames before "
                    "are used", source, n, expected, kept)
