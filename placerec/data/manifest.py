"""Manifests: CSV tables of images and where they were taken (docs/DESIGN.md §2).

``path`` is required: a path relative to the manifest's folder (not to the working directory),
or an absolute path. Two spellings of one file (``a.jpg``, ``./a.jpg``, ``sub/../a.jpg``, a
symlink) are one image. ``x,y`` (metres),
``heading`` (degrees), ``cell``, ``section``, ``sequence``, ``timestamp`` and ``split`` are
read by name; every other column is kept and carried to outputs. ``split`` values: ``train`` (or empty),
``val`` (validation), ``tune`` (held out to choose defaults and calibrate on) and ``test`` (held out to report).
"""

from __future__ import annotations

import csv
import logging
import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from placerec.core.errors import OptionError, PlacerecError
from placerec.data.grid import Grid, cell_id

log = logging.getLogger(__name__)

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
NUMERIC_COLUMNS = ("x", "y", "heading")
SKIP_HINT = "or pass --skip-bad to skip bad rows"
HELD_OUT = ("test", "tune")  # splits no training run reads
_EXTRA = "\0extra"  # marks a row with more fields than the header


@dataclass
class Manifest:
    """A validated manifest.

    Attributes:
        source: the CSV file (or image folder) it was read from.
        columns: column names in file order.
        rows: one dict per image with every column's raw string value.
        files: absolute image paths, one per row.
        line_numbers: the CSV line of each row (header is line 1), for error messages.
    """

    source: Path
    columns: list[str]
    rows: list[dict[str, str]]
    files: list[Path]
    line_numbers: list[int] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.rows)

    @property
    def has_xy(self) -> bool:
        return "x" in self.columns and "y" in self.columns

    def column(self, name: str) -> np.ndarray:
        if name not in self.columns:
            raise PlacerecError(f"{self.source}: no column {name!r} (columns: {', '.join(self.columns)})")
        return np.array([r[name] for r in self.rows], dtype=object)

    def xy(self) -> np.ndarray:
        """[N, 2] positions in metres (NaN when the manifest has no x,y columns)."""
        if not self.has_xy:
            return np.full((len(self), 2), np.nan)
        return np.array([[float(r["x"]), float(r["y"])] for r in self.rows], dtype=np.float64)

    def labels(self, kind: str, grid: Grid | None = None) -> np.ndarray:
        """Place labels as strings; see :func:`place_labels`."""
        return place_labels(self.rows, self.columns, kind, str(self.source), grid)

    def subset(self, keep: np.ndarray | list[int]) -> Manifest:
        idx = list(np.asarray(keep, dtype=np.int64))
        return Manifest(
            source=self.source,
            columns=list(self.columns),
            rows=[self.rows[i] for i in idx],
            files=[self.files[i] for i in idx],
            line_numbers=[self.line_numbers[i] for i in idx] if self.line_numbers else [],
        )

    def split(self, name: str | None) -> Manifest:
        """Only the rows whose ``split`` column equals ``name`` (all rows when None)."""
        if name is None:
            return self
        if "split" not in self.columns:
            raise PlacerecError(f"{self.source}: no 'split' column to select {name!r} from; add one or drop --split")
        keep = [i for i, r in enumerate(self.rows) if r["split"] == name]
        if not keep:
            found = sorted({r["split"] for r in self.rows})
            raise PlacerecError(f"{self.source}: no rows with split={name!r} (found: {', '.join(found)})")
        return self.subset(keep)

    def trainable(self) -> Manifest:
        """The rows a training run may read: all but the held-out ones, ``split=test`` (what is reported) and
        ``split=tune`` (what defaults and calibrations are chosen on): held-out images are never trained on,
        with or without their labels."""
        return self.subset([i for i, r in enumerate(self.rows) if (r.get("split") or "train") not in HELD_OUT])

    def where(self, index: int) -> str:
        """``'manifest.csv line 7 (img/a.jpg)'`` for error messages; the file alone for a folder
        (:func:`read_image_folder`), which has no lines."""
        if not self.line_numbers and Path(self.source).is_dir():
            return str(self.files[index])
        line = self.line_numbers[index] if self.line_numbers else index + 2
        return f"{self.source} line {line} ({self.rows[index].get('path', self.files[index])})"


def place_labels(rows: list[dict[str, str]], columns: list[str], kind: str, source: str,
                 grid: Grid | None = None) -> np.ndarray:
    """Place labels as strings: ``cell``, ``section`` or ``grid:SIZE`` (cells derived from x,y).

    ``cell`` falls back to cells of ``grid`` (default 1 ft) derived from x,y when there is no
    ``cell`` column. Cells from x,y always come from :func:`placerec.data.grid.cell_id`.
    """
    if kind in ("cell", "section") and kind in columns:
        labels = np.array([r.get(kind, "") for r in rows], dtype=object)
        blank = np.flatnonzero(labels == "")
        if blank.size:
            raise PlacerecError(f"{source}: column {kind!r} is empty in {blank.size} row(s) (first: "
                                f"{rows[int(blank[0])].get('path', '')}); fill it in, or drop the column to derive "
                                "cells from x,y")
        return labels
    if kind.startswith("grid:") or kind == "cell":
        if not ("x" in columns and "y" in columns):
            need = "a 'cell' column or x,y columns" if kind == "cell" else "x,y columns"
            other = "; or name places by its 'section' column: --label section" if "section" in columns else ""
            raise PlacerecError(f"{source}: labels {kind!r} need {need}; add them to the manifest{other}")
        try:
            g = Grid.parse(kind) if kind.startswith("grid:") else (grid or Grid())
        except ValueError as e:
            raise OptionError(f"bad --label/--positives: {e}") from None
        xy = np.array([[float(r["x"]), float(r["y"])] for r in rows], dtype=np.float64)
        return cell_id(xy[:, 0], xy[:, 1], g)
    if kind in columns:
        raise OptionError(f"--label {kind}: labels are cell, section or grid:SIZE; to name places by the {kind!r} "
                          f"column, copy it into a 'section' column and pass --label section")
    raise PlacerecError(f"{source}: no {kind!r} column to take labels from; add it to the manifest (the places' "
                        "label is index build's --label; index add and evaluate take the index's own, evaluate "
                        "--positives another)")


def natural_key(text: str) -> tuple[list[str | int], str]:
    """Sort key that puts ``img2`` before ``img10`` and cell ``0_3`` before ``0_12``: digit runs compare as
    numbers, the rest case-blind, the text itself last, so any two labels have one order (never one that
    depends on the order a set happened to hold them in)."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", text)], text


def resolver() -> Callable[[Path], Path]:
    """``Path.resolve`` for many files in few folders: each folder is resolved once (a resolve walks every
    component: 28,000 rows' three resolves were 8 s of the suite), a file that is itself a link in full."""
    folders: dict[Path, Path] = {}

    def resolve(p: Path) -> Path:
        if p.name in ("", ".", ".."):
            return p.resolve()
        parent = folders.get(p.parent)
        if parent is None:
            parent = folders[p.parent] = p.parent.resolve()
        out = parent / p.name
        return out.resolve() if out.is_symlink() else out

    return resolve


def read_manifest(
    path: str | Path,
    require: tuple[str, ...] = (),
    skip_bad: bool = False,
    images: bool = True,
    can_skip: bool = True,
    keys: tuple[str, ...] = ("path",),
) -> Manifest:
    """Read and validate a manifest CSV.

    ``images=False`` (sensor models without the camera): ``path`` names the sample and need not be an
    existing file. ``can_skip=False``: the caller has no ``--skip-bad`` (a sequence cannot lose a row),
    so a bad row's error does not offer it. ``keys``: the columns that may name each row's sample,
    the first of them in the header counts (odometry: ``path``, else ``lidar``); its values must be
    present and unique, and they are what ``files`` resolves.

    Checks: the file exists and has a header with ``path`` (and every column in ``require``);
    each image file exists; ``x``, ``y``, ``heading`` are finite numbers where present; no
    path appears twice. A bad row raises :class:`PlacerecError` naming the line and file, or
    with ``skip_bad`` is logged as a warning and dropped (with a count at the end).
    """
    path = Path(path)
    if path.is_dir():
        if require:
            raise PlacerecError(f"{path} is a folder; labelled data needs a manifest CSV with {', '.join(require)}")
        return read_image_folder(path)
    if not path.exists():
        raise PlacerecError(f"manifest not found: {path}; check the path")
    columns, raw_rows = _read_csv(path)
    key = _check_header(path, columns, require, keys)
    root = path.parent
    rows: list[dict[str, str]] = []
    files: list[Path] = []
    lines: list[int] = []
    seen: dict[str, int] = {}
    bad = 0
    resolve = resolver()
    for i, row in enumerate(raw_rows):
        line = i + 2
        n_fields = row.pop(_EXTRA, None)
        file = resolve(root / row[key]) if row.get(key) else None
        problem = (f"has {n_fields} fields but the header {len(columns)} (a stray comma, or a column without a "
                   "name?)") if n_fields else _row_problem(row, columns, root, seen, file, images, key)
        if problem is not None:
            msg = f"{path} line {line} ({row.get(key, '')}): {problem}"
            if not skip_bad:
                raise PlacerecError(f"{msg}; fix the row" + (f" {SKIP_HINT}" if can_skip else ""))
            log.warning(msg)
            bad += 1
            continue
        assert file is not None  # a row without its key has a problem
        seen[str(file)] = line
        rows.append(row)
        files.append(file)
        lines.append(line)
    if bad:
        log.warning("%s: skipped %d bad row(s) of %d", path, bad, len(raw_rows))
    if not rows:
        raise PlacerecError(f"{path}: no usable rows; the manifest needs at least one "
                            + ("image" if key == "path" and images else "row"))
    return Manifest(source=path, columns=columns, rows=rows, files=files, line_numbers=lines)


def sample_folders(path: str | Path | None, keys: tuple[str, ...] = ("path", "lidar")) -> list[Path]:
    """The folders that hold a manifest's samples (its images, or its LiDAR sweeps), for the write rule: a
    command writes nothing inside them (a plot or a model written among the images would be read as one
    by the next run over that folder). Only files that exist count; the manifest's own folder does not
    (a flat folder of images and its manifest is where a user works); an image folder is its own; a manifest
    that cannot be read yields none here (reading it for real says what is wrong)."""
    if path is None:
        return []
    path = Path(path)
    if path.is_dir():
        return [path]
    try:
        columns, rows = _read_csv(path)
    except (OSError, PlacerecError):
        return []
    files = {path.parent / r[k] for k in keys if k in columns for r in rows if r.get(k)}
    folders = {d.resolve() for d in {f.parent for f in files if f.is_file()}}  # a sensor row's path may name no file
    # the manifest's own folder is the user's working folder: images listed beside it are named one by one, and
    # a run's outputs beside them are never read as images (only an image folder given as input is listed)
    folders.discard(path.parent.resolve())
    return sorted(folders)


def _read_csv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    """(header, rows) of a CSV file, every value stripped; a row with more fields than the header is
    marked (:data:`_EXTRA`) for the row check to name."""
    try:
        with path.open(newline="", encoding="utf-8-sig") as fh:
            reader = csv.DictReader(fh)
            columns = [c.strip() for c in (reader.fieldnames or [])]
            raw_rows = []
            for r in reader:
                extra = r.pop(None, None)  # type: ignore[call-overload]
                row = {(k or "").strip(): (v if isinstance(v, str) else "").strip() for k, v in r.items()}
                if extra:  # more fields than the header: a stray comma, or a column without a name
                    row[_EXTRA] = str(len(columns) + len(extra))
                raw_rows.append(row)
    except (UnicodeDecodeError, csv.Error) as e:
        raise PlacerecError(f"{path}: not a readable CSV file ({e}); save it as UTF-8 CSV with a header") from None
    return columns, raw_rows


def _check_header(path: Path, columns: list[str], require: tuple[str, ...], keys: tuple[str, ...]) -> str:
    """The column that names each row's sample, after the header's checks (no column twice, a key column,
    every required column, x and y together)."""
    twice = sorted({c for c in columns if columns.count(c) > 1})
    if twice:
        raise PlacerecError(f"{path}: column {twice[0]!r} appears more than once in the header; give each column "
                            "its own name")
    key = next((k for k in keys if k in columns), None)
    if key is None:
        raise PlacerecError(
            f"{path}: no {' or '.join(repr(k) for k in keys)} column (found: {', '.join(columns) or 'nothing'}); "
            + ("the header must name the image column 'path'" if keys == ("path",) else
               "the header must name one of them")
        )
    missing = [c for c in require if c not in columns]
    if missing:
        raise PlacerecError(f"{path}: missing column(s) {', '.join(missing)}; add them to the manifest header")
    if ("x" in columns) != ("y" in columns):
        raise PlacerecError(f"{path}: has only one of the columns x, y; positions need both (metres)")
    return key


def _row_problem(row: dict[str, str], columns: list[str], root: Path, seen: dict[str, int], resolved: Path | None,
                 images: bool = True, key: str = "path") -> str | None:
    p = row.get(key, "")
    if not p or resolved is None:
        return f"empty {key}"
    first = seen.get(str(resolved))
    if first is not None:
        return f"duplicate {key} (first on line {first}; another spelling of the same file counts too)"
    for c in NUMERIC_COLUMNS:
        if c in columns:
            v = row.get(c, "")
            try:
                f = float(v)
            except ValueError:
                return f"column {c!r} is not a number: {v!r}"
            if not math.isfinite(f):
                return f"column {c!r} is not finite: {v!r}"
    file = root / p
    if images and not file.is_file():
        if file.exists():
            return f"not a regular file (a folder or a device?): {file}"
        return f"image file not found: {file}"
    return None


def read_image_folder(folder: str | Path) -> Manifest:
    """All images under ``folder`` (recursive, common extensions), sorted, as a path-only manifest."""
    folder = Path(folder)
    files = sorted(p for p in folder.rglob("*") if p.suffix.lower() in IMAGE_EXTENSIONS and p.is_file())
    if not files:
        raise PlacerecError(f"{folder}: no images found ({', '.join(IMAGE_EXTENSIONS)}); check the folder")
    rows = [{"path": str(p.relative_to(folder))} for p in files]
    return Manifest(source=folder, columns=["path"], rows=rows, files=[p.resolve() for p in files],
                    line_numbers=[])


def write_manifest(path: str | Path, rows: list[dict[str, object]], columns: list[str]) -> Path:
    """Write rows as a manifest CSV atomically."""
    import io

    from placerec.core.io import write_text

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow(r)
    return write_text(path, buf.getvalue())


KIDNAP_YES, KIDNAP_NO = ("1", "true", "yes"), ("0", "false", "no", "")


def kidnap_flags(manifest: Manifest) -> np.ndarray:
    """The ``kidnap`` column as booleans: 1/true/yes or 0/false/no/empty; anything else (2, nan, -1)
    is an error naming its line, never read as "no kidnap"."""
    flags = []
    for i, v in enumerate(manifest.column("kidnap")):
        v = str(v).strip().lower()
        if v not in KIDNAP_YES + KIDNAP_NO:
            raise PlacerecError(f"{manifest.where(i)}: kidnap {v!r} is not 1 or 0 (yes/no, true/false, or empty); "
                                "mark the frames where the robot was carried with 1")
        flags.append(v in KIDNAP_YES)
    return np.array(flags, dtype=bool)


def is_number(v: object) -> bool:
    """Does ``float(v)`` read ``v`` (a manifest cell) as a number?"""
    try:
        float(v)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return False
    return True


def check_time_order(manifest: Manifest, sequence: np.ndarray, t: np.ndarray) -> None:
    """Each sequence's ``timestamp`` (``t``, one per row) never goes backwards in file order: frames
    are never re-sorted silently (a frame whose time is wrong would move). Raises a
    :class:`PlacerecError` naming the first line that does."""
    for s in dict.fromkeys(sequence.tolist()):
        idx = np.flatnonzero(sequence == s)
        back = np.flatnonzero(np.diff(t[idx]) < 0)
        if len(back):
            j = int(idx[back[0] + 1])
            hint = "" if "sequence" in manifest.columns else " (several drives? add a 'sequence' column naming each)"
            raise PlacerecError(f"{manifest.where(j)}: timestamp {t[j]:g} is earlier than the sequence's frame before "
                                f"it ({t[idx[back[0]]]:g}); list each sequence's frames in time order{hint}")
