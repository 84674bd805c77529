"""The folder layouts public VPR benchmarks ship, read without a manifest (issue #29).

- ``vpr-bench`` (VPR-Bench, Zaffar et al. 2021): ``ref/``, ``query/`` and ``ground_truth_new.npy``,
  an object array with one entry per query (queries in natural filename order), ``[query_index,
  [reference indices]]`` (a single index allowed; read so when every entry has two items whose first
  items name each query once) or just the reference indices; references count in natural filename
  order.
  Positives are the listed references; the images carry no positions.
- ``vpr-methods`` (VPR-methods-evaluation, deep-visual-geo-localization-benchmark): ``database/`` and
  ``queries/`` (subfolders allowed), files named ``@UTM_east@UTM_north@...@.jpg``; x = east, y =
  north (metres). Positives are the references within :data:`VPR_METHODS_RADIUS` metres.

Each reference row gets ``section`` = its own row number, so an index of a layout votes on single
references (``--label section``, chosen by ``index build``): neither layout has cells or sections.
"""

from __future__ import annotations

import logging
import math
import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from placerec.core.errors import PlacerecError
from placerec.data.manifest import IMAGE_EXTENSIONS, Manifest, natural_key

log = logging.getLogger(__name__)

VPR_BENCH_GT = "ground_truth_new.npy"
VPR_METHODS_RADIUS = 25.0  # metres, the benchmarks' positive_dist_threshold


@dataclass(frozen=True)
class Layout:
    """A benchmark folder as placerec manifests; ``positives`` (vpr-bench): per query, the row numbers
    of its positive references; ``radius`` (vpr-methods): positives lie within it (metres)."""

    references: Manifest
    queries: Manifest
    positives: list[np.ndarray] | None = None
    radius: float | None = None
    kind: str = ""


class _ArraysOnly(pickle.Unpickler):
    """Unpickles numpy arrays, dtypes and plain Python values only: a ground-truth file from the web
    cannot run code (``np.load(allow_pickle=True)`` would run whatever it names)."""

    ALLOWED = {("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
               ("numpy", "ndarray"), ("numpy", "dtype"), ("numpy.core.multiarray", "scalar"),
               ("numpy._core.multiarray", "scalar")}

    def find_class(self, module: str, name: str) -> object:
        if (module, name) not in self.ALLOWED:
            raise pickle.UnpicklingError(f"it names {module}.{name}, which a ground-truth array never holds")
        return super().find_class(module, name)


def load_npy(file: Path) -> np.ndarray:
    """A ``.npy`` file; an object array (VPR-Bench's ground truth) through :class:`_ArraysOnly`."""
    from numpy.lib import format as npy

    with open(file, "rb") as fh:
        version = npy.read_magic(fh)
        header = npy.read_array_header_1_0(fh) if version == (1, 0) else npy.read_array_header_2_0(fh)
        if not header[2].hasobject:
            return np.load(file, allow_pickle=False)
        arr = _ArraysOnly(fh).load()
    if not isinstance(arr, np.ndarray):
        raise ValueError("it does not hold an array")
    return arr


def detect_layout(path: str | Path) -> str | None:
    """``"vpr-bench"`` (``ref/`` and ``query/``), ``"vpr-methods"`` (``database/`` and ``queries/``) or None."""
    p = Path(path)
    if not p.is_dir():
        return None
    if (p / "ref").is_dir() and (p / "query").is_dir():
        return "vpr-bench"
    if (p / "database").is_dir() and (p / "queries").is_dir():
        return "vpr-methods"
    return None


def read_layout(path: str | Path) -> Layout:
    """Read a benchmark folder (see the module docstring); bad input raises :class:`PlacerecError`."""
    root = Path(path)
    kind = detect_layout(root)
    if kind == "vpr-bench":
        refs, queries = _images(root, "ref"), _images(root, "query")
        return Layout(_manifest(root, refs, True), _manifest(root, queries, False),
                      positives=_ground_truth(root / VPR_BENCH_GT, len(queries), len(refs)), kind=kind)
    if kind == "vpr-methods":
        refs, queries = _images(root, "database"), _images(root, "queries")
        return Layout(_manifest(root, refs, True, utm=True), _manifest(root, queries, False, utm=True),
                      radius=VPR_METHODS_RADIUS, kind=kind)
    raise PlacerecError(f"{root}: not a benchmark layout (ref/ and query/ with {VPR_BENCH_GT}, or database/ and "
                        "queries/); pass such a folder or a manifest CSV")


def listed_ids(layout: Layout, reference_paths: list[str], index: str) -> list[np.ndarray]:
    """The positives of each query as ids of an index whose references have ``reference_paths``
    (its ``references.csv`` column ``path``); references the index lacks are left out."""
    assert layout.positives is not None
    id_of = {p: i for i, p in enumerate(reference_paths)}
    ids = np.array([id_of.get(str(f), -1) for f in layout.references.files], dtype=np.int64)
    if not (ids >= 0).any():
        raise PlacerecError(f"{index}: holds none of the reference images of {layout.references.source}; "
                            f"build it from that folder: placerec index build {layout.references.source} --out INDEX")
    if (ids < 0).any():
        log.warning("%s: %d of %d references of %s are not in the index; their listings are ignored", index,
                    int((ids < 0).sum()), len(ids), layout.references.source)
    return [ids[p][ids[p] >= 0] for p in layout.positives]


def _images(root: Path, sub: str) -> list[Path]:
    folder = root / sub
    files = [p for p in folder.rglob("*") if p.suffix.lower() in IMAGE_EXTENSIONS and p.is_file()]
    if not files:
        raise PlacerecError(f"{folder}: no images found ({', '.join(IMAGE_EXTENSIONS)}); put the benchmark's "
                            f"images there")
    return sorted(files, key=lambda p: natural_key(p.relative_to(folder).as_posix()))


def _manifest(root: Path, files: list[Path], references: bool, utm: bool = False) -> Manifest:
    rows: list[dict[str, str]] = []
    for i, f in enumerate(files):
        row = {"path": f.relative_to(root).as_posix()}
        if utm:
            row["x"], row["y"] = _utm(f)
        if references:
            row["section"] = str(i)
        rows.append(row)
    columns = ["path"] + (["x", "y"] if utm else []) + (["section"] if references else [])
    return Manifest(source=root, columns=columns, rows=rows, files=[f.resolve() for f in files], line_numbers=[])


def _utm(file: Path) -> tuple[str, str]:
    """(east, north) from ``@UTM_east@UTM_north@...@.jpg``, as written in the name."""
    fields = file.name.split("@")
    try:
        east, north = fields[1], fields[2]
        if not (math.isfinite(float(east)) and math.isfinite(float(north))):
            raise ValueError
    except (IndexError, ValueError):
        raise PlacerecError(f"{file}: not a VPR-methods image name (@UTM_east@UTM_north@...@.jpg, metres); rename "
                            "it or move it out of the folder") from None
    return east, north


def _pair_query(entry: object) -> int | None:
    """The query index of an entry that reads as VPR-Bench's ``[query_index, refs]`` (two items, the first
    a whole number; refs a list or a single index), else None."""
    if not isinstance(entry, (list, tuple, np.ndarray)) or len(entry) != 2 or np.ndim(entry[0]) != 0:
        return None
    try:
        q = float(entry[0])  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    return int(q) if q.is_integer() else None


def _ground_truth(file: Path, n_queries: int, n_refs: int) -> list[np.ndarray]:
    """Per query (natural order), the positive reference row numbers of ``ground_truth_new.npy``."""
    fix = f"it needs one entry per query image ({n_queries}): [query_index, [reference indices]]"
    if not file.is_file():
        raise PlacerecError(f"{file}: ground truth not found; a VPR-Bench folder ships it beside ref/ and query/ "
                            f"({fix})")
    try:
        gt = load_npy(file)
    except (OSError, ValueError, EOFError, pickle.UnpicklingError) as e:
        raise PlacerecError(f"{file}: not a readable .npy file ({str(e).splitlines()[0] if str(e) else e}); "
                            f"{fix}") from None
    if gt.ndim == 0 or len(gt) != n_queries:
        raise PlacerecError(f"{file}: {1 if gt.ndim == 0 else len(gt)} entries for {n_queries} query images; {fix}")
    out: list[np.ndarray | None] = [None] * n_queries
    # [query_index, refs] rows when every entry is one and they name each query once; else bare lists of refs
    firsts = [_pair_query(e) for e in gt]
    pairs = None not in firsts and sorted(firsts) == list(range(n_queries))  # type: ignore[type-var]
    for i, entry in enumerate(gt):
        q, listed = (entry[0], entry[1]) if pairs else (i, entry)
        try:
            q = int(q)
            refs = np.atleast_1d(np.asarray(listed, dtype=np.int64)).ravel()
        except (TypeError, ValueError, OverflowError):
            raise PlacerecError(f"{file}: entry {i} is not [query_index, [reference indices]] of whole "
                                f"numbers; {fix}") from None
        if not 0 <= q < n_queries or out[q] is not None:
            what = "out of range" if not 0 <= q < n_queries else "listed twice"
            raise PlacerecError(f"{file}: entry {i} names query {q}, {what} ({n_queries} query images); {fix}")
        bad = refs[(refs < 0) | (refs >= n_refs)]
        if bad.size:
            raise PlacerecError(f"{file}: entry {i} lists reference {int(bad[0])}, out of range ({n_refs} images "
                                f"in ref/); list indices 0..{n_refs - 1} of ref/ in natural filename order")
        out[q] = np.unique(refs)
    return out  # type: ignore[return-value]
