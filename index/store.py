"""An index directory: ``index.faiss``, ``references.csv`` and ``meta.json``.

Row i of ``references.csv`` is Faiss id i and carries every manifest column (``path`` made
absolute). ``meta.json`` holds the format version, the embedder record (spec, digest,
config), dimension, metric, factory string, camera geometry, label kind, creation time and
placerec version. The directory is written under a temporary name and swapped in whole.
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import faiss
import numpy as np

from placerec import __version__
from placerec.errors import PlacerecError
from placerec.io import atomic_dir

INDEX_FORMAT = "placerec.index"
INDEX_VERSION = 1
FILES = ("index.faiss", "references.csv", "meta.json")
SMALL_BATCH = 8  # queries at or below this go through the BLAS path on flat indexes


def _cores() -> int:
    import os

    return len(os.sched_getaffinity(0))


AUTO_FLAT_LIMIT = 100_000
HNSW_EF_SEARCH = 128


def choose_factory(n: int, dim: int) -> str:
    """``--factory auto``, after Faiss's guidelines: exact ``Flat`` below 100k references (fast enough
    and exact), ``HNSW32`` above (sub-millisecond queries at 1M, no training)."""
    return "Flat" if n < AUTO_FLAT_LIMIT else "HNSW32"


def _tune(index: faiss.Index) -> None:
    hnsw = getattr(index, "hnsw", None)
    if hnsw is not None:
        hnsw.efSearch = max(hnsw.efSearch, HNSW_EF_SEARCH)


def _make_faiss(factory: str, dim: int) -> faiss.Index:
    try:
        return faiss.index_factory(dim, factory, faiss.METRIC_L2)
    except RuntimeError as e:
        first = str(e).strip().splitlines()[-1] if str(e).strip() else "invalid"
        raise PlacerecError(f"bad Faiss factory string {factory!r} ({first}); try 'Flat', 'HNSW32' or "
                            "'IVF1024,Flat'") from None


def search_exact(references: np.ndarray, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Brute-force numpy reference of an L2 kNN search (ties by id), same contract as Faiss."""
    d = (queries**2).sum(1)[:, None] - 2 * queries @ references.T + (references**2).sum(1)[None]
    d = np.maximum(d, 0)
    kk = min(k, references.shape[0])
    order = np.lexsort((np.broadcast_to(np.arange(references.shape[0]), d.shape), d), axis=1)[:, :kk]
    dist = np.take_along_axis(d, order, 1).astype(np.float32)
    ids = order.astype(np.int64)
    if kk < k:
        pad = k - kk
        dist = np.hstack([dist, np.full((len(queries), pad), np.inf, np.float32)])
        ids = np.hstack([ids, np.full((len(queries), pad), -1, np.int64)])
    return dist, ids


@dataclass
class PlaceIndex:
    """Reference embeddings in Faiss plus the table of where each was taken.

    Attributes:
        index: the Faiss index (L2).
        references: one dict per reference (Faiss id = list position), every manifest column.
        columns: column order of ``references``.
        meta: the ``meta.json`` content.
    """

    index: faiss.Index
    references: list[dict[str, str]]
    columns: list[str]
    meta: dict[str, Any] = field(default_factory=dict)
    _xb: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)
    _norms: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)

    # ------------------------------------------------------------------ construction
    @classmethod
    def build(cls, embeddings: np.ndarray, references: list[dict[str, str]], columns: list[str],
              factory: str = "Flat", meta: dict[str, Any] | None = None) -> PlaceIndex:
        """A new index of ``embeddings [N, D]`` (float32) with one reference row each."""
        emb = np.ascontiguousarray(embeddings, dtype=np.float32)
        if emb.ndim != 2 or len(emb) != len(references):
            raise ValueError(f"embeddings {emb.shape} do not match {len(references)} references")
        if factory == "auto":
            factory = choose_factory(len(emb), emb.shape[1])
        faiss.omp_set_num_threads(_cores())
        index = _make_faiss(factory, emb.shape[1])
        _tune(index)
        if not index.is_trained:
            n_needed = _training_size(index)
            if len(emb) < n_needed:
                raise PlacerecError(f"Faiss factory {factory!r} needs at least {n_needed} references to train, "
                                    f"got {len(emb)}; use 'Flat' or a smaller IVF")
            index.train(emb)
        index.add(emb)
        m = dict(meta or {})
        m.update({"format": INDEX_FORMAT, "version": INDEX_VERSION, "dimension": int(emb.shape[1]),
                  "metric": "L2", "factory": factory, "count": int(index.ntotal),
                  "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "placerec_version": __version__})
        return cls(index, [dict(r) for r in references], list(columns), m)

    def add(self, embeddings: np.ndarray, references: list[dict[str, str]], columns: list[str]) -> None:
        """Append references (new columns are added; old rows get empty values there)."""
        emb = np.ascontiguousarray(embeddings, dtype=np.float32)
        if emb.ndim != 2 or emb.shape[1] != self.dim:
            raise PlacerecError(f"new embeddings have dimension {emb.shape[-1]}, the index {self.dim}")
        self.index.add(emb)
        self._xb = None
        for c in columns:
            if c not in self.columns:
                self.columns.append(c)
        self.references.extend(dict(r) for r in references)
        self.meta["count"] = int(self.index.ntotal)
        self.meta["updated"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")

    # ------------------------------------------------------------------ access
    @property
    def dim(self) -> int:
        return int(self.index.d)

    def __len__(self) -> int:
        return int(self.index.ntotal)

    def column(self, name: str) -> np.ndarray:
        return np.array([r.get(name, "") for r in self.references], dtype=object)

    def xy(self) -> np.ndarray:
        """[N, 2] reference positions in metres (NaN where unknown)."""
        out = np.full((len(self.references), 2), np.nan)
        if "x" in self.columns and "y" in self.columns:
            for i, r in enumerate(self.references):
                try:
                    out[i] = float(r["x"]), float(r["y"])
                except (KeyError, ValueError):
                    pass
        return out

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """kNN search.

        Small batches on a flat index run as one BLAS matrix-vector pass over the stored vectors
        (memory-bound, all cores); larger batches and other index types go to Faiss with all
        cores.

        Args:
            queries: ``[Q, D]`` float32.
        Returns:
            ``(distances [Q, k] float32 squared L2, ids [Q, k] int64)``; id -1 (distance inf)
            pads rows when the index holds fewer than k references.
        """
        q = np.ascontiguousarray(queries, dtype=np.float32)
        if q.ndim != 2 or q.shape[1] != self.dim:
            raise PlacerecError(f"query embeddings have dimension {q.shape[-1]}, the index {self.dim}; "
                                "embed queries with the index's own model")
        if len(q) <= SMALL_BATCH and self._flat_view() is not None and len(self) > 0:
            return self._search_flat_small(q, k)
        faiss.omp_set_num_threads(_cores())
        dist, ids = self.index.search(q, k)
        dist = np.where(ids < 0, np.inf, dist).astype(np.float32)
        return dist, ids.astype(np.int64)

    def _flat_view(self) -> np.ndarray | None:
        """The stored vectors of a flat L2 index as a zero-copy ``[N, D]`` view, else None."""
        if type(self.index) is not faiss.IndexFlatL2 or self.index.ntotal == 0:
            return None
        if self._xb is None or self._xb.shape[0] != self.index.ntotal:
            n, d = self.index.ntotal, self.index.d
            xb = faiss.rev_swig_ptr(self.index.get_xb(), n * d).reshape(n, d)
            self._xb, self._norms = xb, np.einsum("ij,ij->i", xb, xb)
        return self._xb

    def _search_flat_small(self, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        xb, norms = self._xb, self._norms
        assert xb is not None and norms is not None
        n = len(xb)
        d = norms[None, :] - 2.0 * (q @ xb.T) + np.einsum("ij,ij->i", q, q)[:, None]
        np.maximum(d, 0, out=d)
        kk = min(k, n)
        part = np.argpartition(d, kk - 1, axis=1)[:, :kk] if kk < n else np.tile(np.arange(n), (len(q), 1))
        pd = np.take_along_axis(d, part, 1)
        order = np.lexsort((part, pd), axis=1)
        ids = np.take_along_axis(part, order, 1).astype(np.int64)
        dist = np.take_along_axis(pd, order, 1).astype(np.float32)
        if kk < k:
            dist = np.hstack([dist, np.full((len(q), k - kk), np.inf, np.float32)])
            ids = np.hstack([ids, np.full((len(q), k - kk), -1, np.int64)])
        return dist, ids

    # ------------------------------------------------------------------ files
    def save(self, directory: str | Path) -> Path:
        """Write the index directory atomically (replacing an existing one only when complete)."""
        directory = Path(directory)
        with atomic_dir(directory) as tmp:
            faiss.write_index(self.index, str(tmp / "index.faiss"))
            with (tmp / "references.csv").open("w", newline="", encoding="utf-8") as fh:
                w = csv.DictWriter(fh, fieldnames=self.columns, extrasaction="ignore", lineterminator="\n")
                w.writeheader()
                w.writerows(self.references)
            (tmp / "meta.json").write_text(json.dumps(self.meta, indent=2, sort_keys=True) + "\n")
        return directory

    @classmethod
    def load(cls, directory: str | Path, expect_digest: str | None = None) -> PlaceIndex:
        """Read an index directory and check it is whole and consistent.

        Raises:
            PlacerecError: a file is missing or damaged, the format version is unknown, the
                dimension or count disagree, or ``expect_digest`` differs from the embedder
                that built the index.
        """
        directory = Path(directory)
        if not directory.is_dir():
            raise PlacerecError(f"index directory not found: {directory}; build one with placerec index build")
        missing = [f for f in FILES if not (directory / f).is_file()]
        if missing:
            raise PlacerecError(f"{directory}: not a complete index directory (missing {', '.join(missing)}); "
                                "rebuild it with placerec index build")
        meta = read_meta(directory)
        try:
            index = faiss.read_index(str(directory / "index.faiss"))
        except RuntimeError:
            raise PlacerecError(f"{directory / 'index.faiss'}: unreadable Faiss index (truncated or corrupt); "
                                "rebuild it with placerec index build") from None
        with (directory / "references.csv").open(newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            columns = list(reader.fieldnames or [])
            refs = [dict(r) for r in reader]
        _tune(index)
        if int(index.d) != int(meta.get("dimension", -1)):
            raise PlacerecError(f"{directory}: index.faiss has dimension {index.d} but meta.json says "
                                f"{meta.get('dimension')}; rebuild the index")
        if int(index.ntotal) != len(refs):
            raise PlacerecError(f"{directory}: index.faiss holds {index.ntotal} vectors but references.csv "
                                f"{len(refs)} rows; rebuild the index")
        if expect_digest is not None and meta.get("model", {}).get("digest") != expect_digest:
            raise PlacerecError(
                f"{directory}: built by embedder {str(meta.get('model', {}).get('digest'))[:12]}, not by this one "
                f"({expect_digest[:12]}); query with the index's own model or rebuild the index"
            )
        return cls(index, refs, columns, meta)


def read_meta(directory: Path) -> dict[str, Any]:
    try:
        meta = json.loads((directory / "meta.json").read_text())
    except (OSError, ValueError):
        raise PlacerecError(f"{directory / 'meta.json'}: unreadable (truncated?); rebuild the index") from None
    if meta.get("format") != INDEX_FORMAT:
        raise PlacerecError(f"{directory}: meta.json is not a placerec index; rebuild the index")
    if int(meta.get("version", 0)) > INDEX_VERSION:
        raise PlacerecError(f"{directory}: index format {meta.get('version')} is newer than this placerec "
                            f"({INDEX_VERSION}); upgrade placerec")
    return meta


def _training_size(index: faiss.Index) -> int:
    ivf = faiss.try_extract_index_ivf(index)
    if ivf is not None:
        return int(ivf.nlist)
    return 256
