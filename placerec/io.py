"""Atomic file and directory writing, and strict JSON.

A file is written to a temp file in the same folder, flushed, then renamed onto its name; a
directory is built under a temp name and switched in whole. A crash or a full disk mid-write
never leaves a half-written artifact in place of a good one, and new files get the
permissions the user's umask gives.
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
from collections.abc import Iterable, Iterator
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


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is flushed to disk and renamed onto
    ``path`` (one atomic step), with the permissions the umask gives a new file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        os.chmod(tmp_path, 0o666 & ~_umask())
        yield tmp_path
        _fsync(tmp_path)
        os.replace(tmp_path, path)
        _fsync(path.parent, directory=True)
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


def load_torch(path: str | Path, fmt: str, what: str, missing: str, unreadable: str, foreign: str
               ) -> dict[str, Any]:
    """A dict written by :func:`save_torch` whose ``format`` is ``fmt`` (``torch.load(weights_only=True)``).

    Raises:
        PlacerecError: ``f"{what} not found: {path}{missing}"``, ``f"{path}: not a readable {what} (...)
            {unreadable}"`` (truncated or corrupt) or ``f"{path}: not a placerec {what}{foreign}"``.
    """
    import torch

    from placerec.errors import PlacerecError

    path = Path(path)
    if path.is_dir():
        raise PlacerecError(f"{path}: is a folder; name the {what} file in it")
    if not path.is_file():
        raise PlacerecError(f"{what} not found: {path}{missing}")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise PlacerecError(unloadable(path, e, what, unreadable)) from None
    if not isinstance(obj, dict) or obj.get("format") != fmt:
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


def is_torch_file(path: Path) -> bool:
    import zipfile

    try:
        return zipfile.is_zipfile(path) and any(n.endswith("data.pkl") for n in zipfile.ZipFile(path).namelist())
    except (OSError, zipfile.BadZipFile):
        return False


def check_checkpoint_out(out: str | Path, inputs: Iterable[str | Path] = ()) -> Path:
    """Refuse a checkpoint ``--out`` that would overwrite something else: a folder, one of the run's
    inputs, or an existing file (``OUT`` or ``OUT.last.pt``) that is not a torch checkpoint.

    Raises:
        OptionError: naming the file and what to do.
    """
    from placerec.errors import OptionError

    out = Path(out)
    if out.is_dir():
        beside = out.parent / f"{out.name.rstrip('/') or 'model'}.pt"  # not inside: it may be the data
        raise OptionError(f"--out {out}: is a folder; name the checkpoint file to write (e.g. {beside})")
    full = out.resolve()
    for f in inputs:
        if Path(f).resolve() == full:
            raise OptionError(f"--out {out}: is an input of this run; name a new checkpoint file")
        if Path(f).is_dir() and full.is_relative_to(Path(f).resolve()):
            beside = Path(f).resolve().parent / f"{Path(f).resolve().name}.pt"
            raise OptionError(f"--out {out}: is inside the input folder {f}, where its plot (a PNG) would be read as "
                              f"an image by the next run over that folder; write it beside, e.g. {beside}")
    if out.name.endswith(".last.pt"):
        raise OptionError(f"--out {out}: ends in .last.pt, the name of a run's resumable checkpoint; name the model "
                          f"file, e.g. {out.name[:-len('.last.pt')]}.pt")
    for f in (out, out.with_suffix(".last.pt")):
        if f.exists() and not is_torch_file(f):
            raise OptionError(f"--out {out}: {f} exists and is not a checkpoint; placerec overwrites only its own "
                              "checkpoints: name a new file")
    # the run's log, plot and config beside OUT (RunFiles): never an input, and only an earlier run's
    sides = [out.with_suffix(s) for s in (".log.csv", ".png", ".config.json")]
    for f in sides:
        if any(Path(i).resolve() == f.resolve() for i in inputs):
            raise OptionError(f"--out {out}: the run would write its log, plot or config to {f}, an input of this "
                              "run; name another --out")
    if not (out.exists() or out.with_suffix(".last.pt").exists()):
        clash = next((f for f in sides if f.exists()), None)
        if clash is not None:
            raise OptionError(f"--out {out}: {clash} exists and no run into {out} wrote it (a run writes its log, plot "
                              "and config beside the model); name a new --out, or move that file")
    return out


def _text_head(path: Path) -> str | None:
    """The first 4 KB of a text file (UTF-8 without NUL bytes: a CSV), None for anything else (a
    model, a sweep, an image)."""
    try:
        with path.open("rb") as f:
            head = f.read(4096)
    except OSError:
        return None
    if b"\0" in head:
        return None
    try:
        return head.decode("utf-8")
    except UnicodeDecodeError as e:  # a multi-byte character cut at 4 KB is still text
        return head[:e.start].decode("utf-8") if e.start >= len(head) - 3 else None


def check_table_out(out: str | Path, inputs: Iterable[str | Path] = (), overwrite: bool = False,
                    own: tuple[str, ...] = ()) -> Path:
    """Refuse a CSV ``--out`` that would destroy something: a folder, one of the command's ``inputs``
    (its manifest, model, sweeps or images), an existing file unless ``overwrite``, and even with it
    a file that is not text (a model, a sweep, an image: placerec overwrites only tables) or, with
    ``own`` (columns), a table whose header lacks them (not one this command wrote: a data set's
    manifest).

    Raises:
        OptionError: naming the file and what to do.
    """
    from placerec.errors import OptionError

    out = Path(out)
    if out.is_dir():
        raise OptionError(f"--out {out}: is a folder; name the CSV file to write (e.g. {out / 'odometry.csv'})")
    full = out.resolve()
    if any(Path(f).resolve() == full for f in inputs):
        raise OptionError(f"--out {out}: is an input of this command; write to a new file")
    if out.exists():
        if not overwrite:
            raise OptionError(f"--out {out}: exists; pass --overwrite to replace it, or name a new file")
        head = _text_head(out)
        if head is None:
            raise OptionError(f"--out {out}: exists and is not a CSV (a model, sweep or image?); --overwrite "
                              "replaces only tables: name a new file")
        header = head.splitlines()[0].strip().split(",") if head else []
        if own and not set(own) <= set(header):
            raise OptionError(f"--out {out}: exists and was not written by this command (no {', '.join(own)} "
                              "column: a data set's manifest?); --overwrite replaces only its own tables: name a "
                              "new file")
    return out


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def check_image_out(out: str | Path, inputs: tuple[str | Path, ...] = (), overwrite: bool = False) -> Path:
    """Refuse an ``--out`` image that cannot be written or would destroy something: another format
    than PNG/JPEG, one of the ``inputs``, or (unless ``overwrite``) any existing file: a preview's
    name is easily a data set's image."""
    from placerec.errors import OptionError

    out = Path(out)
    if out.suffix.lower() not in IMAGE_SUFFIXES:
        raise OptionError(f"--out {out}: name a .png or .jpg file")
    if out.is_dir():
        raise OptionError(f"--out {out}: is a folder; name a .png or .jpg file")
    res = out.resolve()
    if any(res == Path(p).resolve() for p in inputs):
        raise OptionError(f"--out {out}: is an input of this command; choose another name")
    if out.exists() and not overwrite:
        raise OptionError(f"--out {out}: exists (it may be one of your images); choose a new name or pass "
                          "--overwrite")
    return out


def write_image(path: str | Path, image: Any) -> Path:
    """Write an image (BGR uint8) atomically; the format follows the suffix of ``path``."""
    import cv2

    path = Path(path)
    ok, buf = cv2.imencode(path.suffix or ".png", image)
    if not ok:
        raise OSError(f"could not encode image for {path}")
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.tobytes())
    return path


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
    :func:`recover_dir` finishes the switch if a kill fell between them. Folders get the
    permissions the umask gives (not ``mkdtemp``'s 0700). Serialise writers of one ``path``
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
        for f in tmp.iterdir():
            _fsync(f)
        (tmp / COMPLETE).write_bytes(b"")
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
