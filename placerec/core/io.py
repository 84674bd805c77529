"""Atomic file and directory writing, and strict JSON.

A file is written to a temp file in the same folder, flushed, then renamed onto its name; a
directory is built under a temp name and switched in whole. A crash or a full disk mid-write
never leaves a half-written artifact in place of a good one, and new files get the
permissions the user's umask gives (a replaced one keeps its own). What a command may write
over at all is :mod:`placerec.core.outputs`' rule.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import json
import math
import os
import shutil
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _fsync(path: Path, directory: bool = False) -> None:
    """Flush a file's (or a folder's entries') data to the disk; a no-op where unsupported."""
    try:
        fd = os.open(path, os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if directory else 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _kept_mode(path: Path, default: int) -> int:
    """The permission bits of ``path`` where it exists (a replaced file keeps them: a private
    index stays private), else ``default``."""
    try:
        return os.stat(path).st_mode & 0o7777
    except OSError:
        return default


def _named(e: OSError, path: Path, tmp: Path | None = None) -> OSError:
    """``e`` naming the file being written: ``path`` where it names none (torch and numpy raise a bare
    "No space left on device"), and the final name where it names one inside the temporary ``tmp``."""
    if e.filename is None:
        return OSError(e.errno, e.strerror or str(e), str(path))
    name = os.fsdecode(e.filename) if isinstance(e.filename, (str, bytes)) else str(e.filename)
    if tmp is not None and name.startswith(str(tmp)):
        return OSError(e.errno, e.strerror or str(e), str(path) + name[len(str(tmp)):])
    return e


@contextlib.contextmanager
def atomic_path(path: str | Path, durable: bool = True) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is flushed to disk and renamed onto
    ``path`` (one atomic step), with the permissions the umask gives a new file. ``durable=False``
    skips the two fsyncs (still atomic for a killed process, not across a power cut): for the many small
    files of a run that syncs once at its end (a rendered data set's images: 2 ms a file on the 2-core EPYC)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        os.chmod(tmp_path, 0o666 & ~_umask())
        yield tmp_path
        os.chmod(tmp_path, _kept_mode(path, 0o666 & ~_umask()))
        if durable:
            _fsync(tmp_path)
        os.replace(tmp_path, path)
        if durable:
            _fsync(path.parent, directory=True)
    except OSError as e:
        raise _named(e, path, tmp_path) from None
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_text(path: str | Path, text: str) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def write_json(path: str | Path, obj: Any) -> Path:
    """Strict JSON (NaN written as null), atomically."""
    return write_text(path, dumps(obj, indent=2, sort_keys=True) + "\n")


def name_part(name: str) -> str:
    """``name`` as a safe part of a file name or a path (letters, digits, - and _ kept; others _)."""
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in str(name)) or "0"


def with_article(noun: str) -> str:
    """``noun`` with its indefinite article ('a checkpoint', 'an odometry model')."""
    return ("an " if noun[:1].lower() in ("a", "e", "i", "o", "u") else "a ") + noun


def unloadable(path: Path, error: Exception, what: str, fix: str) -> str:
    """Why ``torch.load(path, weights_only=True)`` raised ``error``, as one line ending in ``fix``: an empty
    file, not a torch file at all (its first bytes), pickled Python objects (never unpickled), or damaged."""
    try:
        with path.open("rb") as fh:
            head = fh.read(4)
    except OSError as e:
        return f"{path}: cannot be read ({e.strerror or e}); {fix}"
    if not head.startswith((b"PK\x03\x04", b"\x80")):  # neither torch's zip format nor a legacy pickle
        kind = "an empty file" if not head else f"not a torch file at all: it starts with {head!r}"
        return f"{path}: not {with_article(what)} ({kind}); {fix}"
    if "Weights only load failed" in str(error):  # complete, but pickled Python objects (a whole nn.Module, say)
        return (f"{path}: not {with_article(what)}: it holds pickled Python objects (a whole module?), which "
                f"placerec never unpickles; {fix}")
    return f"{path}: not a readable {what} ({type(error).__name__}: truncated or corrupt?); {fix}"


def _torch_load(path: str | Path | Any, mmap: bool = False) -> Any:
    """``torch.load(weights_only=True)`` on the CPU, with torch's warnings (a legacy-pickle file, a
    deprecated storage) kept from the user's terminal: placerec reports what matters itself."""
    import warnings

    import torch

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)


def torch_dict(path: Path) -> dict[str, Any] | None:
    """The dict a torch file at ``path`` holds (memory-mapped, tensors not loaded; the unpickler still walks
    every entry: 0.12-0.2 s for a 65 MB training state warm, 1.7 s cold, measured on the 2-core EPYC), None for
    anything else."""
    import zipfile

    try:
        if not zipfile.is_zipfile(path):
            return None
        obj = _torch_load(path, mmap=True)
    except Exception:
        return None
    return obj if isinstance(obj, dict) else None


def load_torch(path: str | Path, fmt: str | None, what: str, missing: str = "", unreadable: str = "",
               foreign: str = "", data: bytes | None = None) -> Any:
    """The one loader of torch files (``torch.load(weights_only=True)``: never unpickles code): a dict
    written by :func:`save_torch` whose ``format`` is ``fmt``, or with ``fmt`` None whatever the file
    holds (a user's state-dict file). ``data``: the file's bytes, already read (``path`` then only names
    it in errors).

    Raises:
        PlacerecError: ``f"{what} not found: {path}{missing}"``, ``f"{path}: not a readable {what} (...)
            {unreadable}"`` (truncated or corrupt) or ``f"{path}: not a placerec {what}{foreign}"``.
    """
    import io as _io

    from placerec.core.errors import PlacerecError

    path = Path(path)
    if data is None and path.is_dir():
        raise PlacerecError(f"{path}: is a folder; name the {what} file in it")
    if data is None and not path.is_file():
        raise PlacerecError(f"{what} not found: {path}{missing}")
    try:
        obj = _torch_load(path if data is None else _io.BytesIO(data))
    except Exception as e:
        if data is not None:
            raise PlacerecError(f"{path}: not a readable {what} ({type(e).__name__}); {unreadable}") from None
        raise PlacerecError(unloadable(path, e, what, unreadable)) from None
    if fmt is not None and (not isinstance(obj, dict) or obj.get("format") != fmt):
        other = OTHER_FILES.get(str(obj.get("format"))) if isinstance(obj, dict) else None
        if other:
            raise PlacerecError(f"{path}: not a placerec {what} but {other}")
        raise PlacerecError(f"{path}: not a placerec {what}{foreign}")
    return obj


# what each placerec .pt file is for, for the message when one is passed where another kind belongs
OTHER_FILES = {
    "placerec.checkpoint": "an image model (placerec train or pretrain): use it as --model of index build, or "
                           "with query, evaluate, track, serve or export",
    "placerec.sensor_model": "a sensor model (placerec train --sensors): it answers manifests of sensor readings "
                             "(placerec query/evaluate MODEL ROWS.csv; --task embed: index build ROWS.csv --model "
                             "MODEL)",
    "placerec.lidar_odometry": "a LiDAR odometry model (placerec odometry train): use it with placerec odometry "
                               "run --model",
}


def save_torch(path: str | Path, obj: Any) -> Path:
    import torch

    with atomic_path(path) as tmp:
        try:
            torch.save(obj, tmp)
        except RuntimeError as e:  # torch reports a failed write (disk full) as a RuntimeError
            raise OSError(errno.EIO, f"could not write the checkpoint ({str(e).splitlines()[0][:80]})",
                          str(path)) from None
    return Path(path)


def write_image(path: str | Path, image: Any) -> Path:
    """Write a figure (BGR uint8) atomically, tagged as placerec's (:func:`tag_figure`); the format
    follows the suffix of ``path``."""
    import cv2

    path = Path(path)
    ok, buf = cv2.imencode(path.suffix or ".png", image)
    if not ok:
        raise OSError(f"could not encode image for {path}")
    with atomic_path(path) as tmp:
        tmp.write_bytes(tag_figure(buf.tobytes()))
    return path


FIGURE_TAG = b"placerec"  # the Software tag of every PNG/JPEG figure placerec writes (write_image, plots)


def tag_figure(data: bytes) -> bytes:
    """PNG or JPEG bytes with placerec's ``Software`` tag (a PNG tEXt chunk after the header, a
    JPEG comment after its start marker): how :func:`placerec.core.outputs.is_figure` knows a figure
    placerec wrote, and may replace, from a user's image."""
    import zlib


    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        body = b"tEXt" + b"Software\x00" + FIGURE_TAG
        chunk = (len(body) - 4).to_bytes(4, "big") + body + zlib.crc32(body).to_bytes(4, "big")
        return data[:33] + chunk + data[33:]  # signature (8) + IHDR (25), then the tag
    if data.startswith(b"\xff\xd8"):
        return data[:2] + b"\xff\xfe" + (len(FIGURE_TAG) + 2).to_bytes(2, "big") + FIGURE_TAG + data[2:]
    return data


# ----------------------------------------------------------------------------- directories


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one atomic step (Linux ``renameat2(RENAME_EXCHANGE)``); False where unsupported."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    at_fdcwd, rename_exchange = -100, 2
    if fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP, errno.EPERM):
        return False  # file system without exchange: fall back to two renames
    raise OSError(err, os.strerror(err), str(b))


COMPLETE = ".complete"  # written last into a new directory: it is whole


def leftovers(path: Path) -> tuple[list[Path], list[Path]]:
    """``(complete new directories, old directories)`` that an interrupted :func:`atomic_dir` left
    beside ``path`` (newest first)."""
    parent, name = path.parent, path.name
    if not parent.is_dir():
        return [], []
    key = lambda p: p.stat().st_mtime  # noqa: E731
    tmps = [p for p in parent.glob(f".{name}.*.tmp") if p.is_dir()]
    olds = [p for p in parent.glob(f".{name}.old-*") if p.is_dir()]
    try:
        return (sorted([p for p in tmps if (p / COMPLETE).is_file()], key=key, reverse=True),
                sorted(olds, key=key, reverse=True))
    except FileNotFoundError:  # removed while we looked: another process cleaned up
        return [], []


def recover_dir(path: Path) -> bool:
    """Finish or undo an :func:`atomic_dir` swap that was killed between its two renames (only on
    file systems without an atomic exchange), and delete stale temporary directories. Call it
    holding the writers' lock. Returns True when ``path`` was restored."""
    path = Path(path)
    restored = False
    complete, olds = leftovers(path)
    if not path.exists():
        src = complete[0] if complete else (olds[0] if olds else None)
        if src is not None:
            os.replace(src, path)
            (path / COMPLETE).unlink(missing_ok=True)
            _fsync(path.parent, directory=True)
            restored = True
    for p in [*path.parent.glob(f".{path.name}.*.tmp"), *path.parent.glob(f".{path.name}.old-*")]:
        if p.is_symlink():
            p.unlink()
        elif p.is_dir() and p != path:
            shutil.rmtree(p, ignore_errors=True)
    return restored


@contextlib.contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """Build a directory under a temporary name and switch it in when complete.

    The new directory's files are flushed to disk, then it replaces ``path`` in one atomic step
    (``renameat2(RENAME_EXCHANGE)`` on Linux): a reader sees the old directory or the new one, never
    a mix and never nothing. Where the file system cannot exchange, it takes two renames, and
    :func:`recover_dir` finishes the switch if a kill fell between them. A new folder gets the
    permissions the umask gives (not ``mkdtemp``'s 0700); a replaced one keeps its own and its
    files'. Serialise writers of one ``path``
    yourself (``placerec.index`` holds a file lock).
    """
    path = Path(path)
    if path.is_symlink():  # replace what the link points to, and keep the link
        path = path.resolve()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        os.chmod(tmp, 0o777 & ~_umask())
        yield tmp
        dir_mode = _kept_mode(path, 0o777 & ~_umask())
        for f in tmp.iterdir():
            if path.is_dir() and f.is_file() and not f.is_symlink():  # a replaced folder keeps its files' modes
                os.chmod(f, _kept_mode(path / f.name, dir_mode & 0o666))
            _fsync(f)
        (tmp / COMPLETE).write_bytes(b"")
        os.chmod(tmp, dir_mode)
        _fsync(tmp, directory=True)
        if path.exists() and _exchange(tmp, path):
            pass  # tmp now holds the old directory
        elif path.exists():
            old = path.with_name(f".{path.name}.old-{os.getpid()}")
            os.replace(path, old)
            os.replace(tmp, path)
            tmp = old
        else:
            os.replace(tmp, path)
        (path / COMPLETE).unlink(missing_ok=True)
        _fsync(path.parent, directory=True)
    except OSError as e:
        raise _named(e, path, tmp) from None
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


# ----------------------------------------------------------------------------- JSON


def json_safe(obj: Any) -> Any:
    """``obj`` with NaN and infinities as None, numpy scalars and arrays as Python values, paths as
    strings: what strict JSON (RFC 8259) can hold."""
    import numpy as np

    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def dumps(obj: Any, **kw: Any) -> str:
    """Strict JSON text (null for NaN, never the invalid ``NaN`` token)."""
    return json.dumps(json_safe(obj), allow_nan=False, **kw)
