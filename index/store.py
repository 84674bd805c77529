"""An index directory: ``index.faiss``, ``references.csv`` and ``meta.json``.

Row i of ``references.csv`` is Faiss id i and carries every manifest column (``path`` made
absolute). ``meta.json`` holds the format version, the embedder record (spec, digest,
config), dimension, metric, factory string, camera geometry, label kind, creation time and
placerec version, and the Faiss search parameters with their measured recall against exact search.

Concurrency contract:

- **Writers** (``index build`` onto an existing index, ``index add``) are serialised by a file
  lock ``.NAME.lock`` beside the directory (the ``filelock`` library; released by the OS if the
  process dies). ``index add`` holds it from reading the index to writing it back, so two adds
  never lose each other's references; the second waits for the first.
- **Readers** (``query``, ``evaluate``, ``index info``) take no lock. A writer builds the new
  directory under a temporary name, flushes it to disk and switches it in in one atomic step, and
  a reader reads all three files from one directory handle, so it sees the index before or after
  a write, never a mix.
- Leftovers of a killed writer (``.NAME.*.tmp``, ``.NAME.old-*``) are finished or removed by the
  next writer, or by a reader that finds the index missing.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import logging
import os
import sys
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import faiss
import numpy as np

from placerec import __version__
from placerec.core.cpus import cpu_count, one_blas_thread
from placerec.core.errors import OptionError, PlacerecError, one_line
from placerec.core.io import COMPLETE, atomic_dir, leftovers, recover_dir

log = logging.getLogger(__name__)

INDEX_FORMAT = "placerec.index"
INDEX_VERSION = 1
FILES = ("index.faiss", "references.csv", "meta.json")
STAGE_META = ("model", "geometry")  # meta.json fields that query, evaluate and add need
HALF_SHORTLIST = 256  # candidates of the bf16 pass re-scored in float32
HALF_CHUNK = 32  # queries per bf16 pass ([chunk, N] float32 scores)
SMALL_BATCH = 8  # queries at or below this search a small flat index on one BLAS thread
FLAT_CHUNK_FLOATS = 1 << 24  # distances per flat-search pass (64 MB): queries are chunked to this


MAX_ROTATIONS = 36  # yaw rotations an index may ask each query to be matched at (10 degrees apart)
AUTO_FLAT_LIMIT = 100_000
HNSW_EF_SEARCH = 128  # efSearch of indexes written before autotuning
LOCAL_KEY, LOCAL_FILE = "rerank", "local.npy"  # meta.json's re-ranking record and its references' local maps


def choose_factory(n: int) -> str:
    """``--factory auto``, after Faiss's guidelines: exact ``Flat`` below 100k references (fast enough
    and exact), ``HNSW32`` above (sub-millisecond queries at 1M, no training)."""
    return "Flat" if n < AUTO_FLAT_LIMIT else "HNSW32"


TARGET_RECALL = 0.95  # autotuning picks the cheapest search parameter reaching this recall@10 against Flat
TUNE_QUERIES = 500


def search_parameter_values(index: faiss.Index) -> dict[str, list[float]]:
    """The search parameters Faiss's ``ParameterSpace`` knows for this index type, with their ladders
    (``nprobe`` for IVF, ``efSearch`` for HNSW, ...); empty for exact indexes."""
    ps = faiss.ParameterSpace()
    ps.initialize(index)
    out = {}
    for i in range(ps.parameter_ranges.size()):
        pr = ps.parameter_ranges.at(i)
        out[pr.name] = [pr.values.at(j) for j in range(pr.values.size())]
    return out


def set_search_params(index: faiss.Index, params: str) -> None:
    """Apply ``"nprobe=16"`` / ``"efSearch=128"`` (comma-separated) through Faiss's ``ParameterSpace``.

    Raises:
        OptionError: a parameter this index type does not have, or a value that is not a whole
            number in its range (``nprobe`` 1..nlist, ``efSearch`` >= 1).
    """
    if not params:
        return
    known = search_parameter_values(index)
    ivf = faiss.try_extract_index_ivf(index)
    for item in params.split(","):
        name, _, value = item.partition("=")
        name = name.strip()
        if name not in known:
            names = ", ".join(known) or "none (an exact index)"
            raise OptionError(f"--search-params {params!r}: {name!r} does not apply to this index; its search "
                              f"parameters: {names}")
        try:
            v = int(value)
        except ValueError:
            v = 0
        top = int(ivf.nlist) if name == "nprobe" and ivf is not None else 1 << 20
        if not 1 <= v <= top or value.strip() != str(v):
            raise OptionError(f"--search-params {params!r}: {name} must be a whole number in [1, {top}]")
    faiss.ParameterSpace().set_index_parameters(index, params)  # type: ignore[arg-type]


def ensure_k_results(index: faiss.Index, k: int) -> None:
    """HNSW returns at most ``efSearch`` neighbours: raise efSearch to ``k`` where it is lower."""
    hnsw = getattr(faiss.try_extract_index_ivf(index), "hnsw", None) or getattr(index, "hnsw", None)
    if hnsw is not None and hnsw.efSearch < k:
        log.info("efSearch %d < k %d: raised to %d so that k neighbours come back", hnsw.efSearch, k, k)
        hnsw.efSearch = k


def recall_against_exact(index: faiss.Index, vectors: np.ndarray, k: int = 10, n_queries: int = TUNE_QUERIES,
                         seed: int = 0) -> tuple[float, np.ndarray, np.ndarray]:
    """recall@k of ``index`` against exact L2 search over ``vectors`` (its own contents), with up to
    ``n_queries`` stored vectors as stand-ins for held-out queries: the share of the exact top-k that the
    index also returns, each query's own vector masked out of both lists (a stored vector finds itself
    at distance 0, which no real query does, so counting it would make recall optimistic). Returns
    ``(recall, queries, exact ids)``, the query's own id as ``ref[:, 0]``."""
    n = len(vectors)
    k = min(k, n - 1)
    rng = np.random.default_rng(seed)
    qid = rng.choice(n, size=min(n_queries, n), replace=False)
    if k < 1:  # one vector: nothing but itself to find
        return 1.0, vectors[qid], np.zeros((len(qid), 1), np.int64)
    exact = faiss.IndexFlatL2(vectors.shape[1])
    exact.add(vectors)
    _, ids = exact.search(vectors[qid], k + 1)
    ref = np.column_stack([qid, drop_self(ids, qid, k)])
    return _overlap(index, vectors[qid], ref, k), vectors[qid], ref


def _recall(index: faiss.Index, vectors: np.ndarray | None, truth: tuple[np.ndarray, np.ndarray] | None) -> float:
    """recall@10 against exact search, from the vectors or from ``(queries, exact ids)``."""
    if truth is None:
        assert vectors is not None
        return recall_against_exact(index, vectors)[0]
    q, ref = truth
    return _overlap(index, q, ref, ref.shape[1] - 1) if ref.shape[1] > 1 else 1.0


def drop_self(ids: np.ndarray, qid: np.ndarray, k: int) -> np.ndarray:
    """The first ``k`` ids of each row other than the row's own ``qid`` (rows of ``k + 1``)."""
    return np.stack([[i for i in row if i != q][:k] for row, q in zip(ids.tolist(), qid.tolist())])


def _overlap(index: faiss.Index, q: np.ndarray, ref: np.ndarray, k: int) -> float:
    """Recall of the index's top-k (own id masked) against ``ref[:, 1:]`` (``ref[:, 0]``: the query's id)."""
    _, got = index.search(q, k + 1)
    got = drop_self(got, ref[:, 0], k)
    return float(np.mean([len(set(a.tolist()) & set(b.tolist())) / k for a, b in zip(got, ref[:, 1:])]))


def autotune(index: faiss.Index, vectors: np.ndarray | None, target: float = TARGET_RECALL,
             truth: tuple[np.ndarray, np.ndarray] | None = None) -> dict[str, Any]:
    """Choose the cheapest value of the index's search parameter reaching ``target`` recall@10 against
    exact search (the largest value when none does), set it, and say what was measured. ``truth``
    ``(queries, exact ids)`` as :func:`recall_against_exact` returns them stands in for ``vectors`` (a map
    whose vectors are not in memory)."""
    ladders = search_parameter_values(index)
    ivf = faiss.try_extract_index_ivf(index)
    if ivf is not None and "nprobe" in ladders and ivf.nlist not in ladders["nprobe"]:
        ladders["nprobe"].append(float(ivf.nlist))  # probing every list: exact within the quantiser
    name = next((n for n in ("nprobe", "efSearch") if n in ladders), None)
    if name is None:
        r = _recall(index, vectors, truth)
        return {"search_params": "", "recall_at_10_vs_flat": r, "tried": {}}
    if truth is None:
        assert vectors is not None
        _, q, ref = recall_against_exact(index, vectors)  # with the defaults, only for the queries/truth
    else:
        q, ref = truth
    k = ref.shape[1] - 1
    tried: dict[str, float] = {}
    chosen = None
    for v in ladders[name]:
        params = f"{name}={int(v)}"
        faiss.ParameterSpace().set_index_parameters(index, params)  # type: ignore[arg-type]
        tried[params] = _overlap(index, q, ref, k)
        chosen = params
        if tried[params] >= target:
            break
    assert chosen is not None
    faiss.ParameterSpace().set_index_parameters(index, chosen)  # type: ignore[arg-type]
    return {"search_params": chosen, "recall_at_10_vs_flat": tried[chosen], "tried": tried}


def _faiss_message(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    last = text[-1] if text else "error"
    return last.split("Error: ", 1)[-1].strip("' ")


def make_faiss(factory: str, dim: int) -> faiss.Index:
    """An empty L2 index of a factory string; a bad string is an :class:`OptionError` naming it."""
    try:
        return faiss.index_factory(dim, factory, faiss.METRIC_L2)
    except RuntimeError as e:
        raise OptionError(f"bad Faiss factory string {factory!r} ({_faiss_message(e)}); try 'Flat', 'SQbf16', "
                            "'HNSW32' or 'IVF1024,Flat'") from None


def check_trainable(factory: str, n: int, dim: int) -> None:
    """Refuse, before any embedding, a factory that ``n`` references cannot train (as :func:`trained_index`)."""
    index = make_faiss(factory, dim)
    if not index.is_trained and n < _training_size(index):
        raise OptionError(f"--factory {factory} needs at least {_training_size(index)} references to train, the "
                          f"manifest has {n}; use 'Flat' or a smaller IVF")


MIN_PER_LIST = 39  # training vectors per inverted list below which Faiss's k-means warns


def trained_index(factory: str, vectors: np.ndarray) -> faiss.Index:
    """An empty index of ``factory`` trained on ``vectors`` ``[N, D]`` float32 where it needs training.

    Raises:
        PlacerecError: fewer vectors than it needs to train, or Faiss failing on them.
    """
    index = make_faiss(factory, int(vectors.shape[1]))
    if index.is_trained:
        return index
    n_needed = _training_size(index)
    if len(vectors) < n_needed:
        raise PlacerecError(f"Faiss factory {factory!r} needs at least {n_needed} references to train, "
                            f"got {len(vectors)}; use 'Flat' or a smaller IVF")
    ivf = faiss.try_extract_index_ivf(index)
    if ivf is not None and len(vectors) < MIN_PER_LIST * ivf.nlist:
        log.info("%s: its %d lists trained on %d references (Faiss asks for %d a list); fewer lists would each "
                 "hold more", factory, ivf.nlist, len(vectors), MIN_PER_LIST)
    try:
        with silenced(2):  # k-means' own warning, said above
            index.train(vectors)
    except RuntimeError as e:
        raise PlacerecError(f"Faiss could not build {factory!r} from {len(vectors)} references of dimension "
                            f"{vectors.shape[1]} ({_faiss_message(e)}); use 'Flat', or more references") from None
    return index


ONDISK_KEY = "inverted_lists"  # meta.json: the file beside index.faiss holding its inverted lists (a streamed build)
ONDISK_FILE = "index.ivfdata"
SHARD_DIR = "shards"  # an index built in shards (--engine ray) keeps them here, listed in meta.json's engine


def shard_records(meta: dict[str, Any]) -> list[dict[str, Any]]:
    """The shards an index's ``meta.json`` lists (empty for an index built in one process)."""
    return list(((meta.get("engine") or {}).get("shards")) or [])


def search_exact(references: np.ndarray, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Brute-force numpy reference of an L2 kNN search (ties by id), same contract as Faiss."""
    d = (queries**2).sum(1)[:, None] - 2 * queries @ references.T + (references**2).sum(1)[None]
    d = np.maximum(d, 0)
    kk = min(k, references.shape[0])
    order = np.lexsort((np.broadcast_to(np.arange(references.shape[0]), d.shape), d), axis=1)[:, :kk]
    return pad_results(np.take_along_axis(d, order, 1).astype(np.float32), order.astype(np.int64), k)


def pad_results(dist: np.ndarray, ids: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """``[Q, kk]`` results padded to ``k`` columns as Faiss pads them: distance inf, id -1."""
    short = k - dist.shape[1]
    if short <= 0:
        return dist, ids
    return (np.hstack([dist, np.full((len(dist), short), np.inf, np.float32)]),
            np.hstack([ids, np.full((len(ids), short), -1, np.int64)]))


@dataclass
class PlaceIndex:
    """Reference embeddings in Faiss plus the table of where each was taken.

    Attributes:
        index: the Faiss index (L2).
        references: one dict per reference (Faiss id = list position), every manifest column.
        columns: column order of ``references``.
        meta: the ``meta.json`` content.
        attachments: further files that travel with the index (name -> bytes; the int8 embedder of an
            index built with ``--int8``), their SHA-256 in ``meta["attachments"]``.
        local: the references' local feature maps ``[N, positions, channels]`` float16 that a query's
            shortlist is re-ranked with (:mod:`placerec.inference.rerank`; ``local.npy``, memory-mapped when
            read), or None; ``meta["rerank"]`` describes them.
    """

    index: faiss.Index
    references: list[dict[str, str]]
    columns: list[str]
    meta: dict[str, Any] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    local: np.ndarray | None = field(default=None, repr=False, compare=False)
    local_file: Path | None = field(default=None, repr=False, compare=False)  # a .npy of exactly ``local``
    _xb: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)
    _norms: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)
    _half: Any = field(default=None, init=False, repr=False, compare=False)
    _half_path: str = field(default="", init=False, repr=False, compare=False)
    shard_files: dict[str, bytes | Path] = field(default_factory=dict, repr=False, compare=False)
    searcher: Any = field(default=None, repr=False, compare=False)  # shards held elsewhere (serve --engine ray)

    # ------------------------------------------------------------------ construction
    @classmethod
    def build(cls, embeddings: np.ndarray, references: list[dict[str, str]], columns: list[str],
              factory: str = "Flat", meta: dict[str, Any] | None = None, search_params: str | None = None
              ) -> PlaceIndex:
        """A new index of ``embeddings [N, D]`` (float32) with one reference row each.

        Approximate indexes get their search parameter (``nprobe``, ``efSearch``) autotuned to
        :data:`TARGET_RECALL` recall@10 against exact search, unless ``search_params`` sets it; the
        measured recall goes into ``meta["search"]``.
        """
        emb = np.ascontiguousarray(embeddings, dtype=np.float32)
        if emb.ndim != 2 or len(emb) != len(references):
            raise ValueError(f"embeddings {emb.shape} do not match {len(references)} references")
        if not np.isfinite(emb).all():
            bad = int(np.flatnonzero(~np.isfinite(emb).all(1))[0])
            raise PlacerecError(f"{references[bad].get('path', f'reference {bad}')}: its embedding is not finite "
                                "(NaN or inf); the model's weights are broken: check --model / --weights")
        if factory == "auto":
            factory = choose_factory(len(emb))
        faiss.omp_set_num_threads(cpu_count())
        index = trained_index(factory, emb)
        try:
            index.add(emb)
        except RuntimeError as e:
            raise PlacerecError(f"Faiss could not build {factory!r} from {len(emb)} references of dimension "
                                f"{emb.shape[1]} ({_faiss_message(e)}); use 'Flat', or more references") from None
        return cls.assemble(index, emb, references, columns, factory, meta, search_params)

    @classmethod
    def assemble(cls, index: faiss.Index, emb: np.ndarray | None, references: list[dict[str, str]],
                 columns: list[str], factory: str, meta: dict[str, Any] | None = None,
                 search_params: str | None = None, truth: tuple[np.ndarray, np.ndarray] | None = None
                 ) -> PlaceIndex:
        """An index of a Faiss index already holding ``emb`` (built here, or merged from shards): its search
        parameter set or autotuned against exact search on ``emb`` (or on ``truth``, :func:`autotune`), and
        its ``meta.json`` fields."""
        search: dict[str, Any] = {"search_params": "", "recall_at_10_vs_flat": 1.0}
        if search_params and _is_flat(index):
            set_search_params(index, search_params)  # raises: an exact index has no search parameter
        if not _is_flat(index):
            if search_params:
                set_search_params(index, search_params)
                search = {"search_params": search_params, "recall_at_10_vs_flat": _recall(index, emb, truth)}
            else:
                search = autotune(index, emb, truth=truth)
            log.info("%s: search %s, recall@10 against exact search %.3f", factory,
                     search["search_params"] or "(no parameter)", search["recall_at_10_vs_flat"])
        m = dict(meta or {})
        m.update({"format": INDEX_FORMAT, "version": INDEX_VERSION, "dimension": int(index.d),
                  "metric": "L2", "factory": factory, "count": int(index.ntotal), "search": search,
                  "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "placerec_version": __version__})
        return cls(index, [dict(r) for r in references], list(columns), m)

    def add(self, embeddings: np.ndarray, references: list[dict[str, str]], columns: list[str],
            local: np.ndarray | None = None, local_into: Path | None = None) -> None:
        """Append references (new columns are added; old rows get empty values there) and, for an index that
        re-ranks, their ``local`` maps: the old and new maps written into the ``.npy`` file ``local_into`` a
        block at a time (then memory-mapped, and linked by :meth:`save`), or without it joined in memory."""
        emb = np.ascontiguousarray(embeddings, dtype=np.float32)
        if (self.local is None) != (local is None) or (local is not None and len(local) != len(emb)):
            raise ValueError("local maps must come with the new references exactly when the index re-ranks")
        if emb.ndim != 2 or emb.shape[1] != self.dim:
            raise PlacerecError(f"new embeddings have dimension {emb.shape[-1]}, the index {self.dim}")
        if not np.isfinite(emb).all():
            bad = int(np.flatnonzero(~np.isfinite(emb).all(1))[0])
            raise PlacerecError(f"{references[bad].get('path', f'reference {bad}')}: its embedding is not finite "
                                "(NaN or inf); the index's model is broken")
        if self.meta.get(ONDISK_KEY):
            raise PlacerecError("this index keeps its inverted lists on disk (a streamed build, --engine ray): "
                                "references cannot be added to it; rebuild it with the new ones")
        self.faiss_index().add(emb)
        if local is not None and self.local is not None and local_into is not None:
            self.local, self.local_file = _join_maps([self.local, local], local_into), local_into
        elif local is not None and self.local is not None:
            self.local, self.local_file = np.concatenate([self.local, local.astype(np.float16)]), None
        self._xb = self._norms = None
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
        return int(self.meta["count"]) if self.searcher is not None else int(self.index.ntotal)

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

        A flat index is searched by one code path at every batch size (one BLAS pass over the stored
        vectors per chunk of queries, ``_search_flat``; small batches on one thread), and a bf16 store
        re-scores its shortlist exactly whichever pass made it (``_search_half``): a query's answer
        never depends on the batch it came in or on which path a timing picked. Other index types go
        to Faiss with all cores. Ties are broken by reference id.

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
        if self.searcher is not None:  # the shards, each searched where it is held, their top-k merged
            return self.searcher.search(q, k)  # type: ignore[no-any-return]
        if self._flat_view() is not None and len(self) > 0:
            step = max(1, FLAT_CHUNK_FLOATS // len(self))  # queries per pass: a [step, N] distance block
            parts = [self._search_flat(q[i:i + step], k) for i in range(0, len(q), step)]
            return np.vstack([p[0] for p in parts]), np.vstack([p[1] for p in parts])
        if _is_bf16_store(self.index) and len(self) > 0:
            fast = self._half_fast(q, k)
            parts = [self._search_half(q[i:i + HALF_CHUNK], k, fast) for i in range(0, len(q), HALF_CHUNK)]
            return np.vstack([p[0] for p in parts]), np.vstack([p[1] for p in parts])
        faiss.omp_set_num_threads(cpu_count())
        ensure_k_results(self.index, k)
        dist, ids = self.faiss_index().search(q, k)
        dist = np.where(ids < 0, np.inf, dist).astype(np.float32)
        return dist, ids.astype(np.int64)

    def _flat_view(self) -> np.ndarray | None:
        """The stored vectors of a flat L2 index as a zero-copy ``[N, D]`` view, else None."""
        if not _is_flat(self.index) or self.index.ntotal == 0:
            return None
        if self._xb is None or self._xb.shape[0] != self.index.ntotal:
            n, d = self.index.ntotal, self.index.d
            xb = faiss.rev_swig_ptr(self.index.get_xb(), n * d).reshape(n, d)  # type: ignore[attr-defined]
            self._xb, self._norms = xb, np.einsum("ij,ij->i", xb, xb)
        return self._xb

    def _search_flat(self, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        xb, norms = self._xb, self._norms
        assert xb is not None and norms is not None
        n = len(xb)
        # up to SINGLE_THREAD_FLOATS, one BLAS thread: a second saves a few ms of the pass alone but keeps
        # spinning after it, on the cores the next frame's network needs. A query's network and search in
        # turn, 8 views, 2 cores (benchmarks/query_latency.py): pass + next forward 31.2 against 63.9 ms at
        # 10M floats, 60.4 against 84.0 at 40M, 90.2 against 99.9 at 80M (where the pass alone is 1.8x slower
        # on one thread); larger passes keep all threads.
        small = len(q) <= SMALL_BATCH and xb.size <= SINGLE_THREAD_FLOATS
        lim = one_blas_thread() if small else contextlib.nullcontext()
        with lim, np.errstate(invalid="ignore", over="ignore"):  # a NaN/inf vector: distance NaN
            d = norms[None, :] - 2.0 * (q @ xb.T) + np.einsum("ij,ij->i", q, q)[:, None]
        # a shortlist from the BLAS pass, re-scored one query at a time as sum((x - q)^2): the same
        # arithmetic whatever the batch (a matrix product rounds differently from a matrix-vector one)
        kk = min(k, n)
        m = min(n, max(2 * k, k + 8))
        part = np.argpartition(d, m - 1, axis=1)[:, :m] if m < n else np.tile(np.arange(n), (len(q), 1))
        with np.errstate(invalid="ignore", over="ignore"):
            pd = np.stack([np.einsum("ij,ij->i", diff, diff) for diff in (xb[rows] - qi for rows, qi in zip(part, q))])
        pd = np.where(np.isnan(np.take_along_axis(d, part, 1)), np.nan, pd).astype(np.float32)
        order = np.lexsort((part, pd), axis=1)[:, :kk]
        ids = np.take_along_axis(part, order, 1).astype(np.int64)
        return pad_results(np.take_along_axis(pd, order, 1), ids, k)

    def _half_view(self) -> Any:
        """The codes of a bf16 store (``SQbf16``) as an ``[N, D]`` torch bfloat16 tensor.

        The codes move out of Faiss into a 64-byte-aligned tensor (Faiss's own buffer starts 16 bytes
        past a page, and torch's bf16 pass over it ran 4.8 instead of 3.3 ms at 100k x 512 on a 2-core
        Xeon with AMX), so memory stays at two bytes per value; :meth:`faiss_index` puts them back
        before anything else in Faiss reads them.
        """
        import torch

        n, d = self.index.ntotal, self.index.d
        if self._half is None or self._half.shape[0] != n:
            self.faiss_index()
            raw = faiss.rev_swig_ptr(self.index.codes.data(), n * self.index.code_size)  # type: ignore[attr-defined]
            half = torch.empty((n, d), dtype=torch.int16)
            half.numpy()[:] = np.frombuffer(raw, dtype=np.int16).reshape(n, d)
            empty = faiss.MaybeOwnedVectorUInt8()  # type: ignore[attr-defined]
            self.index.codes.swap(empty)  # type: ignore[attr-defined]
            del empty  # frees Faiss's copy
            self._half = half.view(torch.bfloat16)
        return self._half

    def faiss_index(self) -> faiss.Index:
        """The Faiss index, whole: a bf16 store's codes go back into it if :meth:`_half_view` took them."""
        if self._half is not None:
            import torch

            raw = self._half.view(torch.int16).numpy().view(np.uint8).reshape(-1)
            v = faiss.MaybeOwnedVectorUInt8()  # type: ignore[attr-defined]
            v.resize(raw.size)
            faiss.rev_swig_ptr(v.data(), raw.size)[:] = raw  # type: ignore[attr-defined]
            self.index.codes.swap(v)  # type: ignore[attr-defined]
            self._half = None
        return self.index

    def _search_half(self, q: np.ndarray, k: int, fast: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Search a bf16 store (any batch size, so that a batch answers as its queries one by one): a
        shortlist of :data:`HALF_SHORTLIST`, then its exact L2 distances in float32 to the decoded bf16
        vectors, ranked by (distance, id). The shortlist comes from one bf16 matrix-vector pass by
        inner product where that is ``fast`` (AVX-512 BF16/AMX; it reads half the bytes of float32),
        else from Faiss's own ``SQbf16`` search (which rounds the query too); either way the answer
        is the same unless the true k-th neighbour is missing from a shortlist of 256."""
        import torch

        n = self.index.ntotal
        m = min(n, max(HALF_SHORTLIST, 4 * k))
        if not fast:  # Faiss's shortlist, decoded by Faiss (the codes stay inside it)
            faiss.omp_set_num_threads(cpu_count())
            index = self.faiss_index()
            _, short = index.search(q, m)
            short = np.where(short < 0, 0, short)

            def decoded(rows: np.ndarray) -> np.ndarray:
                return index.reconstruct_batch(rows.astype(np.int64))
        else:
            xb = self._half_view()

            def decoded(rows: np.ndarray) -> np.ndarray:
                return xb[torch.from_numpy(rows)].float().numpy()

            if self._norms is None or len(self._norms) != n:
                self._norms = np.concatenate([np.einsum("ij,ij->i", c, c) for c in
                                              (xb[i:i + 65536].float().numpy() for i in range(0, n, 65536))])
            tq = torch.from_numpy(q).to(torch.bfloat16)
            with torch.inference_mode():  # mv for one query: 4.6 vs 6.9 ms for mm at 100k x 512 (2-core Xeon, AMX)
                ip = torch.mv(xb, tq[0])[None] if len(q) == 1 else (xb @ tq.T).T
            approx = self._norms[None, :] - 2.0 * ip.float().numpy()  # [Q, N]
            short = np.argpartition(approx, m - 1, axis=1)[:, :m] if m < n else np.tile(np.arange(n), (len(q), 1))
        dist = np.empty((len(q), m), np.float32)
        for i, rows in enumerate(short):
            diff = decoded(rows) - q[i]
            dist[i] = np.einsum("ij,ij->i", diff, diff)
        kk = min(k, n)
        order = np.lexsort((short, dist), axis=1)[:, :kk]
        ids = np.take_along_axis(short, order, 1).astype(np.int64)
        return pad_results(np.take_along_axis(dist, order, 1), ids, k)

    def _half_fast(self, q: np.ndarray, k: int) -> bool:
        """Whether the bf16 pass beats Faiss's own ``SQbf16`` search on this machine: timed once per index
        on the first query (bf16 matrix products are fast only on CPUs with bf16 units). Both give the
        same answer (:meth:`_search_half` re-scores either shortlist exactly)."""
        if not self._half_path:
            def best(fn: Any) -> float:
                ts = []
                for _ in range(3):
                    t = time.perf_counter()
                    fn()
                    ts.append(time.perf_counter() - t)
                return min(ts)

            faiss.omp_set_num_threads(cpu_count())
            ours = best(lambda: self._search_half(q[:1], k, True))
            theirs = best(lambda: self._search_half(q[:1], k, False))
            self._half_path = "bf16-pass" if ours < theirs else "faiss"
            log.debug("bf16 store search: %s (%.2f vs faiss %.2f ms)", self._half_path, ours * 1e3, theirs * 1e3)
        return self._half_path == "bf16-pass"

    # ------------------------------------------------------------------ files
    def save(self, directory: str | Path) -> Path:
        """Write the index directory: build it beside ``directory``, then switch it in atomically,
        holding the writers' lock (see the module docstring)."""
        directory = Path(directory)
        if directory.is_symlink():  # write where the link points, keep the link
            directory = directory.resolve()
        with index_lock(directory):
            recover_dir(directory)
            with atomic_dir(directory) as tmp:
                if self.meta.get(ONDISK_KEY):  # the lists index.faiss names: beside it in the new directory
                    lists = _ondisk_lists(self.faiss_index())
                    _place(Path(lists.filename), tmp / ONDISK_FILE)
                    lists.filename = str(directory.resolve() / ONDISK_FILE)  # where plain Faiss finds them after
                try:
                    faiss.write_index(self.faiss_index(), str(tmp / "index.faiss"))
                except RuntimeError as e:
                    raise OSError(28 if "space" in str(e).lower() else 5,
                                  f"could not write the Faiss index ({_faiss_message(e)})",
                                  str(directory / "index.faiss")) from None
                with (tmp / "references.csv").open("w", newline="", encoding="utf-8") as fh:
                    w = csv.DictWriter(fh, fieldnames=self.columns, extrasaction="ignore", lineterminator="\n")
                    w.writeheader()
                    w.writerows(self.references)
                import hashlib

                if self.local is not None:
                    if self.local_file is not None:  # written as they came (a build): linked, not copied
                        _place(self.local_file, tmp / LOCAL_FILE)
                    else:
                        np.save(tmp / LOCAL_FILE, np.ascontiguousarray(self.local, dtype=np.float16))
                    self.meta[LOCAL_KEY] = {**self.meta.get(LOCAL_KEY, {}), "file": LOCAL_FILE,
                                            "shape": [int(v) for v in self.local.shape], "dtype": "float16"}
                else:
                    self.meta.pop(LOCAL_KEY, None)
                for name, data in self.attachments.items():
                    (tmp / name).write_bytes(data)
                self.meta["attachments"] = {n: hashlib.sha256(d).hexdigest() for n, d in self.attachments.items()}
                if not self.attachments:
                    self.meta.pop("attachments")
                self._write_shards(directory, tmp)
                (tmp / "meta.json").write_text(json.dumps(self.meta, indent=2, sort_keys=True) + "\n")
        return directory

    def _write_shards(self, directory: Path, tmp: Path) -> None:
        """The shard files ``meta.json`` lists (an index built with ``--engine ray``): new ones from memory,
        the others carried over from the index being replaced."""
        import shutil

        for rec in shard_records(self.meta):
            name = str(rec["file"])
            dst = tmp / name
            dst.parent.mkdir(exist_ok=True)
            data = self.shard_files.get(name)
            if isinstance(data, Path):  # filled on disk by a worker (a streamed build)
                _place(data, dst)
            elif data is not None:
                dst.write_bytes(data)
            else:
                shutil.copyfile(directory / name, dst)
        self.shard_files = {}

    @classmethod
    def load(cls, directory: str | Path, expect_digest: str | None = None, require: tuple[str, ...] = (),
             vectors: bool = True) -> PlaceIndex:
        """Read an index directory and check it is whole and consistent.

        All three files are read through one directory handle, so a concurrent writer's switch
        cannot mix two versions (see the module docstring).

        ``vectors=False`` leaves ``index.faiss`` unread (an empty flat index of the dimension stands in): for a
        caller that searches the index's shards elsewhere and sets :attr:`searcher`.

        Raises:
            PlacerecError: a file is missing or damaged, the format version is unknown, a field of
                meta.json is malformed, the dimension or count disagree, or ``expect_digest``
                differs from the embedder that built the index.
        """
        directory = Path(directory)
        if not directory.exists() and any(leftovers(directory)):
            with index_lock(directory):  # a writer died mid-switch: finish it
                if recover_dir(directory):
                    log.warning("%s: finished an interrupted write", directory)
        if directory.exists() and not directory.is_dir():
            raise PlacerecError(f"{directory}: is a file, not an index directory; name the folder placerec index "
                                "build wrote")
        if not directory.is_dir():
            raise PlacerecError(f"index directory not found: {directory}; build one with placerec index build")
        index: faiss.Index | None = None
        for attempt in range(5):
            try:
                meta_text, refs_text, index, attached, local = _read_files(directory, vectors)
                break
            except FileNotFoundError:
                # switched by a writer while we read it: read the new one
                if attempt < 4 and directory.is_dir() and all((directory / f).is_file() for f in FILES):
                    continue
                if not directory.is_dir():
                    raise PlacerecError(f"index directory not found: {directory}; build one with placerec "
                                        "index build") from None
                missing = [f for f in FILES if not (directory / f).is_file()]
                what = None if any((directory / f).exists() for f in FILES) else _not_an_index(directory)
                if what:  # a data set or a report, not an index at all: say what it is
                    raise PlacerecError(f"{directory}: {what}") from None
                raise PlacerecError(f"{directory}: not a complete index directory (missing "
                                    f"{', '.join(missing)}); rebuild it with placerec index build") from None
        meta = check_meta(_parse_meta(meta_text, directory), directory, require)
        try:
            reader = csv.DictReader(io.StringIO(refs_text.decode("utf-8"), newline=""))
            columns = list(reader.fieldnames or [])
            refs = [dict(r) for r in reader]
        except (UnicodeDecodeError, csv.Error) as e:
            raise PlacerecError(f"{directory / 'references.csv'}: unreadable ({type(e).__name__}: "
                                f"{str(e).splitlines()[0][:80]}); restore it or rebuild the index") from None
        if index is None:  # not read: its shards are searched elsewhere
            index = faiss.IndexFlatL2(int(meta["dimension"]))
        _check_contents(directory, meta, index, columns, refs, vectors, local)
        if expect_digest is not None and (meta.get("model") or {}).get("digest") != expect_digest:
            raise PlacerecError(
                f"{directory}: built by embedder {str((meta.get('model') or {}).get('digest'))[:12]}, not by this one "
                f"({expect_digest[:12]}); query with the index's own model or rebuild the index"
            )
        params = (meta.get("search") or {}).get("search_params") or ""
        if not vectors:
            pass  # the shards are searched elsewhere, with these parameters
        elif params:
            try:
                set_search_params(index, str(params))
            except OptionError as e:  # the index's own record, not an option the user gave
                why = str(e).split(": ", 1)[-1]
                raise PlacerecError(f"{directory / 'meta.json'}: search_params {params!r} is wrong ({why}); restore "
                                    "it or rebuild the index") from None
        elif not _is_flat(index):
            _legacy_defaults(index)
        return cls(index, refs, columns, meta, attached, local)


def _check_contents(directory: Path, meta: dict[str, Any], index: faiss.Index, columns: list[str],
                    refs: list[dict[str, str]], vectors: bool = True, local: np.ndarray | None = None) -> None:
    """The files of an index directory agree with each other and hold what later stages use."""
    if None in columns or any(None in r for r in refs):
        raise PlacerecError(f"{directory / 'references.csv'}: rows do not match its header; rebuild the index")
    if int(index.d) != meta["dimension"]:
        raise PlacerecError(f"{directory}: index.faiss has dimension {index.d} but meta.json says "
                            f"{meta['dimension']}; rebuild the index")
    stored = int(index.ntotal) if vectors else int(meta["count"])  # shards elsewhere: what meta.json counts
    if meta["count"] != stored:
        raise PlacerecError(f"{directory}: meta.json says {meta['count']} references but index.faiss holds "
                            f"{index.ntotal}; rebuild the index")
    if meta.get("metric", "L2") != "L2" or index.metric_type != faiss.METRIC_L2:
        raise PlacerecError(f"{directory}: not an L2 index (meta.json metric {meta.get('metric')!r}); placerec "
                            "indexes are L2: rebuild the index")
    if "path" not in columns:
        raise PlacerecError(f"{directory / 'references.csv'}: no 'path' column; rebuild the index")
    _check_positions(refs, columns, directory / "references.csv")
    if stored != len(refs):
        raise PlacerecError(f"{directory}: index.faiss holds {stored} vectors but references.csv "
                            f"{len(refs)} rows; rebuild the index")
    if local is not None and len(local) != len(refs):
        raise PlacerecError(f"{directory / LOCAL_FILE}: holds the local maps of {len(local)} references, not of "
                            f"its {len(refs)}; rebuild the index")


def _check_positions(refs: list[dict[str, str]], columns: list[str], where: Path) -> None:
    """x and y are finite numbers, or blank (a reference without a position)."""
    for c in ("x", "y"):
        if c not in columns:
            continue
        for i, r in enumerate(refs):
            v = r.get(c) or ""
            if not v:
                continue
            try:
                ok = np.isfinite(float(v))
            except ValueError:
                ok = False
            if not ok:
                raise PlacerecError(f"{where} line {i + 2}: {c} = {v!r} is not a finite number; restore the file or "
                                    "rebuild the index")


SINGLE_THREAD_FLOATS = 64_000_000  # stored floats (256 MB) up to which a small-batch pass uses one BLAS thread


def _is_flat(index: faiss.Index) -> bool:
    """Exact L2 search over stored float32 vectors (``IndexFlat``/``IndexFlatL2``, any factory spelling)."""
    return isinstance(index, faiss.IndexFlat) and index.metric_type == faiss.METRIC_L2


def _is_bf16_store(index: faiss.Index) -> bool:
    """A half-precision flat store: ``SQbf16`` (each vector as bf16, exact search over those)."""
    return (isinstance(index, faiss.IndexScalarQuantizer) and index.metric_type == faiss.METRIC_L2
            and index.sq.qtype == faiss.ScalarQuantizer.QT_bf16)


def _legacy_defaults(index: faiss.Index) -> None:
    """Indexes written before autotuning: the efSearch they were built with."""
    hnsw = search_parameter_values(index).get("efSearch")
    if hnsw:
        faiss.ParameterSpace().set_index_parameters(index, f"efSearch={HNSW_EF_SEARCH}")  # type: ignore[arg-type]


def _read_files(directory: Path, vectors: bool = True
                ) -> tuple[bytes, bytes, faiss.Index | None, dict[str, bytes], np.ndarray | None]:
    """meta.json, references.csv (bytes), the Faiss index, the attachments meta.json names (checked
    against their SHA-256) and the local maps (memory-mapped), all read from one directory handle."""
    if os.open in os.supports_dir_fd and hasattr(os, "O_DIRECTORY"):
        dfd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
        opener = lambda name: os.fdopen(os.open(name, os.O_RDONLY, dir_fd=dfd), "rb")  # noqa: E731
    else:  # pragma: no cover - platforms without dir_fd
        dfd = -1
        opener = lambda name: open(directory / name, "rb")  # noqa: E731, SIM115
    try:
        handles = {}
        try:
            for name in FILES:
                try:
                    handles[name] = opener(name)
                except FileNotFoundError:
                    raise FileNotFoundError(2, "No such file", name) from None
                except IsADirectoryError:
                    raise PlacerecError(f"{directory / name}: is a folder, not a file; rebuild the index") from None
            meta_text = handles["meta.json"].read()
            refs_text = handles["references.csv"].read()
            attached = _read_attachments(directory, meta_text, opener)
            local = _read_local(directory, meta_text, opener)
            try:
                if not vectors:
                    index = None
                elif json.loads(meta_text).get(ONDISK_KEY):  # its lists in index.ivfdata beside it, mapped by Faiss
                    index = _read_ondisk(directory)
                else:
                    index = faiss.read_index(faiss.PyCallbackIOReader(handles["index.faiss"].read))  # type: ignore[attr-defined]
            except (RuntimeError, ValueError, AttributeError):
                raise PlacerecError(f"{directory / 'index.faiss'}: unreadable Faiss index (truncated or corrupt); "
                                    "rebuild it with placerec index build") from None
        finally:
            for h in handles.values():
                h.close()
    finally:
        if dfd >= 0:
            os.close(dfd)
    return meta_text, refs_text, index, attached, local


def _read_local(directory: Path, meta_text: bytes, opener: Any) -> np.ndarray | None:
    """``local.npy`` memory-mapped (read-only), or None where meta.json records no re-ranking."""
    try:
        meta = json.loads(meta_text)
        named, count = meta.get(LOCAL_KEY), int(meta.get("count"))
    except (ValueError, AttributeError, TypeError):
        return None  # meta.json itself is reported by _parse_meta
    if not named or not count:  # an empty index has nothing to re-rank (and says so where it is searched)
        return None
    try:
        with opener(LOCAL_FILE) as fh:
            version = np.lib.format.read_magic(fh)
            header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, fortran, dtype = header(fh)
            if fortran or dtype != np.float16 or len(shape) != 3:
                raise ValueError(f"{dtype} {shape}")
            return np.memmap(fh, dtype=np.float16, mode="r", offset=fh.tell(), shape=shape)
    except FileNotFoundError:
        raise PlacerecError(f"{directory / LOCAL_FILE}: missing (meta.json names it); rebuild the index") from None
    except (ValueError, OSError) as e:
        raise PlacerecError(f"{directory / LOCAL_FILE}: unreadable local maps ({one_line(str(e))[:80]}); rebuild the "
                            "index") from None


def _ondisk_lists(index: faiss.Index) -> Any:
    """The ``OnDiskInvertedLists`` of an IVF index whose lists live in a file."""
    return faiss.downcast_InvertedLists(faiss.extract_index_ivf(index).invlists)  # type: ignore[arg-type]


ONDISK_FLAGS = faiss.IO_FLAG_ONDISK_SAME_DIR | faiss.IO_FLAG_READ_ONLY  # how to open such an index from Python


def _read_ondisk(directory: Path) -> faiss.Index:
    """``index.faiss`` whose inverted lists are ``index.ivfdata`` in the same directory (Faiss maps that file;
    read by path with :data:`ONDISK_FLAGS`: ``IO_FLAG_ONDISK_SAME_DIR``, since the lists name the folder they
    were written in, and read-only, since Faiss otherwise opens them ``r+``, which a read-only mount refuses)."""
    lists = directory / ONDISK_FILE
    if not lists.is_file():
        raise PlacerecError(f"{lists}: missing (index.faiss keeps its inverted lists there); rebuild the index")
    if not os.access(lists, os.R_OK):
        raise PlacerecError(f"{lists}: not readable; check its permissions")
    with silenced(1):  # Faiss prints the folder it found the lists in
        index = faiss.read_index(str(directory / "index.faiss"), ONDISK_FLAGS)
    need = int(_ondisk_lists(index).totsize)
    if lists.stat().st_size < need:
        raise PlacerecError(f"{lists}: truncated ({lists.stat().st_size} bytes, its lists need {need}); rebuild "
                            "the index")
    return index


@contextlib.contextmanager
def silenced(fd: int = 1) -> Iterator[None]:
    """File descriptor ``fd`` (1: stdout, 2: stderr) sent to /dev/null for the block: what Faiss's C++ prints
    there (``merge_ondisk``'s "resizing", the on-disk reader's "updating ondisk filename", k-means' "WARNING
    clustering") is not placerec's output, which may be JSON; placerec says what matters in its own words."""
    (sys.stdout if fd == 1 else sys.stderr).flush()
    saved = os.dup(fd)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), fd)
        yield
    finally:
        os.dup2(saved, fd)
        os.close(saved)


def _join_maps(parts: list[np.ndarray], into: Path, block: int = 1024) -> np.ndarray:
    """``parts`` (``[N_i, positions, C]``, one shape but their lengths) one after the other in the float16
    ``.npy`` file ``into``, copied ``block`` references at a time (a memory-mapped old part is never all
    read in); returned memory-mapped, read-only."""
    shapes = {tuple(p.shape[1:]) for p in parts}
    if len(shapes) != 1:
        raise PlacerecError(f"the new references' local maps are {' and '.join(map(str, sorted(shapes)))}: not the "
                            "index's shape; rebuild the index with the old and new references")
    shape = (sum(len(p) for p in parts), *shapes.pop())
    with open(into, "wb") as fh:  # plain writes: a full disk is an OSError, not a fault in a memory map
        np.lib.format.write_array_header_1_0(fh, {"descr": np.lib.format.dtype_to_descr(np.dtype(np.float16)),
                                                  "fortran_order": False, "shape": shape})
        for part in parts:
            for i in range(0, len(part), block):
                fh.write(np.ascontiguousarray(part[i:i + block], dtype=np.float16).tobytes())
    return np.load(into, mmap_mode="r")


def _place(src: Path, dst: Path) -> None:
    """``src`` at ``dst``: a hard link where both lie on one file system (no copy of a large file), else a copy."""
    import shutil

    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)


def _read_attachments(directory: Path, meta_text: bytes, opener: Any) -> dict[str, bytes]:
    import hashlib

    try:
        named = json.loads(meta_text).get("attachments") or {}
    except (ValueError, AttributeError):
        return {}  # meta.json itself is reported by _parse_meta
    out = {}
    for name, sha in named.items() if isinstance(named, dict) else []:
        if not isinstance(name, str) or "/" in name or name.startswith(".") or name in FILES:
            raise PlacerecError(f"{directory / 'meta.json'}: bad attachment name {name!r}; rebuild the index")
        try:
            with opener(name) as fh:
                data = fh.read()
        except FileNotFoundError:
            raise PlacerecError(f"{directory / name}: missing (meta.json names it); rebuild the index") from None
        if hashlib.sha256(data).hexdigest() != sha:
            raise PlacerecError(f"{directory / name}: damaged (its SHA-256 is not the one in meta.json); "
                                "rebuild the index") from None
        out[name] = data
    return out


@contextlib.contextmanager
def index_lock(directory: str | Path, what: str = "index") -> Iterator[None]:
    """The writers' lock of an index directory (or of another folder written the same way, such as a
    features folder: ``what`` names it in the message): ``.NAME.lock`` beside it (re-entrant in a process)."""
    from filelock import FileLock, Timeout

    directory = Path(directory)
    directory = directory.resolve() if directory.is_symlink() else directory.absolute()
    directory.parent.mkdir(parents=True, exist_ok=True)
    lock = FileLock(str(directory.parent / f".{directory.name}.lock"), is_singleton=True)
    try:
        lock.acquire(timeout=2)
    except Timeout:
        log.warning("%s: another placerec process is writing this %s; waiting for it", directory, what)
        lock.acquire()
    try:
        yield
    finally:
        lock.release()


def is_index_dir(path: Path) -> bool:
    """True when ``path`` is a folder holding a placerec index: all of :data:`FILES`, and a meta.json
    that says so."""
    try:
        return all((path / f).is_file() for f in FILES) and \
            json.loads((path / "meta.json").read_text()).get("format") == INDEX_FORMAT
    except (OSError, ValueError, AttributeError):
        return False


def foreign_entries(path: Path) -> list[str]:
    """Names in an index directory that placerec did not write there (they would be lost when the
    directory is replaced): anything but :data:`FILES`, the attachments its meta.json names and the shard files
    it lists."""
    meta: Any = None
    try:
        meta = json.loads((path / "meta.json").read_text())
        named, shards = meta.get("attachments") or {}, shard_records(meta)
    except (OSError, ValueError, AttributeError):
        named, shards = {}, []
    own = {*FILES, COMPLETE, *(n for n in named if isinstance(n, str))}
    if isinstance(meta, dict) and meta.get(ONDISK_KEY):
        own.add(ONDISK_FILE)
    if isinstance(meta, dict) and meta.get(LOCAL_KEY):
        own.add(LOCAL_FILE)
    if not shards:
        return sorted(p.name for p in path.iterdir() if p.name not in own)
    # the shard files its meta.json lists, and nothing else, in shards/
    listed = {str(r.get("file")) for r in shards}
    folder = path / SHARD_DIR
    extra = [f"{SHARD_DIR}/{p.name}" for p in folder.iterdir()
             if f"{SHARD_DIR}/{p.name}" not in listed] if folder.is_dir() else []
    return sorted([p.name for p in path.iterdir() if p.name not in own and p.name != SHARD_DIR] + extra)


def check_writable_index(path: Path) -> None:
    """Refuse to replace an index directory that holds anything besides the index's own files.

    Raises:
        PlacerecError: naming the first foreign entries and what to do.
    """
    extra = foreign_entries(path)
    if extra:
        shown = ", ".join(extra[:3]) + (" ..." if len(extra) > 3 else "")
        what = "1 entry that is" if len(extra) == 1 else f"{len(extra)} entries that are"
        raise PlacerecError(f"{path}: holds {what} not part of the index ({shown}), which rewriting it would "
                            "delete; move them out first")


def _not_an_index(directory: Path) -> str | None:
    """What a folder that holds no index file is (a data set, a report), and what to do with it instead."""
    if (directory / "manifest.csv").is_file():
        return (f"a data set, not an index; build one from it: placerec index build {directory / 'manifest.csv'} "
                "--out INDEX")
    if (directory / "report.json").is_file():
        return "an evaluation report, not an index; pass the index it was made with"
    return None


def check_out_dir(path: str | Path, inputs: Iterable[str | Path | None] = (), overwrite: bool = False) -> Path:
    """The write-safety rule (:func:`placerec.core.outputs.claim`) for an index ``--out``: a new or empty
    folder, or (with ``overwrite``) an earlier placerec index holding nothing else; never one of the
    command's ``inputs``, never inside another index.

    Raises:
        OptionError: naming the folder and what to do.
    """
    from placerec.core.outputs import Kind, claim

    path = Path(path)
    for parent in path.resolve().parents:
        if is_index_dir(parent):
            raise OptionError(f"--out {path}: lies inside the index {parent}; choose a folder outside it")
    kind = Kind("index", True, lambda p: None if is_index_dir(p) else "no placerec meta.json with its index files",
                entries=foreign_entries)
    claim(path, kind, inputs, overwrite)
    return path


def _parse_meta(text: bytes, directory: Path) -> dict[str, Any]:
    try:
        meta = json.loads(text.decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        raise PlacerecError(f"{directory / 'meta.json'}: unreadable (truncated?); rebuild the index") from None
    if not isinstance(meta, dict) or meta.get("format") != INDEX_FORMAT:
        raise PlacerecError(f"{directory}: meta.json is not a placerec index; rebuild the index")
    return meta


@contextlib.contextmanager
def meta_fields(directory: str | Path) -> Iterator[None]:
    """Within it, an error that a damaged meta.json field causes (a wrong type or value read back) is
    one line naming meta.json, never a traceback and never an option the user did not give."""
    directory = Path(directory)
    try:
        yield
    except PlacerecError as e:
        if "meta.json" in str(e):
            raise
        raise PlacerecError(f"{directory / 'meta.json'}: {one_line(str(e))}") from None
    except (TypeError, ValueError, AttributeError, KeyError, IndexError, RuntimeError) as e:
        raise PlacerecError(f"{directory / 'meta.json'}: a field is not what placerec wrote ({type(e).__name__}: "
                            f"{one_line(str(e))[:120]}); restore it or rebuild the index") from None


def recorded_shards(directory: str | Path) -> list[dict[str, Any]]:
    """The shards an index directory's ``meta.json`` lists (built with ``--engine ray``); empty when it has
    none or its meta.json cannot be read (loading it reports that)."""
    try:
        meta = json.loads((Path(directory) / "meta.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return []
    return shard_records(meta) if isinstance(meta, dict) else []


def recorded_label(meta: dict[str, Any], directory: str | Path) -> str:
    """What an index's queries vote on, as its meta.json records it (every index placerec builds has
    one): ``cell``, ``section`` or ``grid:SIZE``.

    Raises:
        PlacerecError: naming meta.json, when the field is missing or not one of those (never read
            as cell, never reported as an option the user gave).
    """
    directory = Path(directory)
    label = meta.get("label")
    if label is None:
        raise PlacerecError(f"{directory / 'meta.json'}: no 'label' field (what queries vote on: cell, section or "
                            "grid:SIZE); restore it or rebuild the index")
    if not isinstance(label, str) or not (label in ("cell", "section") or _is_grid(label)):
        raise PlacerecError(f"{directory / 'meta.json'}: label {label!r} is not cell, section or grid:SIZE (a positive "
                            "size in metres); restore it or rebuild the index")
    return label


def _is_grid(label: str) -> bool:
    from placerec.data.grid import Grid

    try:
        return label.startswith("grid:") and Grid.parse(label) is not None
    except ValueError:
        return False


def is_sensor_index(meta: dict[str, Any]) -> bool:
    """Does ``meta.json`` describe an index of sensor embeddings (:mod:`placerec.sensors.query`), whose
    embedder is a sensor model (``sensor_model``) instead of an image model (``model``, ``geometry``)?"""
    return isinstance(meta.get("sensor_model"), dict)


def check_meta(meta: dict[str, Any], directory: Path, require: tuple[str, ...] = ()) -> dict[str, Any]:
    """Validate the fields later stages use; each problem is one line naming the field.

    ``model`` and ``geometry`` are checked where present, and must be present when named in
    ``require`` (a bare :class:`PlaceIndex` has neither; query and add need both).
    """
    where = directory / "meta.json"
    if require and is_sensor_index(meta):  # placerec.sensors.query's index: no image embedder
        raise PlacerecError(f"{directory}: an index of {'+'.join(meta['sensor_model'].get('sensors', []))} embeddings, "
                            "not of images: it answers manifests of sensor readings (placerec query/evaluate "
                            f"{directory} ROWS.csv)")
    for key in require:
        if key not in meta:
            raise PlacerecError(f"{where}: no {key!r} field; it was not written by placerec index build: "
                                "rebuild the index")

    def bad(field_: str, what: str) -> PlacerecError:
        return PlacerecError(f"{where}: field {field_!r} {what}; rebuild the index (placerec index build)")

    for key in ("version", "dimension", "count"):
        v = meta.get(key)
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise bad(key, f"must be a whole number >= 0, got {json.dumps(v)}")
    if meta["version"] > INDEX_VERSION:
        raise PlacerecError(f"{directory}: index format {meta['version']} is newer than this placerec "
                            f"({INDEX_VERSION}); upgrade placerec")
    if "model" in meta:
        model = meta["model"]
        need = {"spec": str, "digest": str, "config": dict} if "model" in require else {"digest": str}
        if not isinstance(model, dict) or not all(isinstance(model.get(k), t) for k, t in need.items()):
            raise bad("model", f"must record the embedder ({', '.join(need)})")
    if "geometry" in meta:
        geo = meta["geometry"]
        if not isinstance(geo, dict):
            raise bad("geometry", "must hold the camera geometry (cx, cy, r_outer, ...)")
        from placerec.data.omni import CameraGeometry

        try:
            CameraGeometry.from_dict(geo)
        except (TypeError, ValueError, PlacerecError) as e:
            raise bad("geometry", f"is not a valid camera geometry ({one_line(str(e))[:100]})") from None
    if not isinstance(meta.get("label", "cell"), str):
        raise bad("label", "must be cell, section or grid:SIZE")
    rotations = meta.get("rotations", 1)  # checked here so that index add never extends an index query refuses
    if isinstance(rotations, bool) or not isinstance(rotations, int) or not 1 <= rotations <= MAX_ROTATIONS:
        raise bad("rotations", f"must be a whole number 1..{MAX_ROTATIONS}, got {json.dumps(rotations)}")
    if not isinstance(meta.get("backend", {}), dict):
        raise bad("backend", "must be the record of an embedder")
    search = meta.get("search", {})
    if not isinstance(search, dict) or not isinstance(search.get("search_params", ""), str):
        raise bad("search", "must hold the search parameters as text")
    return meta


def _training_size(index: faiss.Index) -> int:
    ivf = faiss.try_extract_index_ivf(index)
    if ivf is not None:
        return int(ivf.nlist)
    return 256
