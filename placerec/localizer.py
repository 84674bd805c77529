"""One interface for "where was this image taken?", whatever answers it.

A :class:`Localizer` turns images into :class:`QueryResult` objects: ranked candidates (place
label, position, score) and one voted :class:`~placerec.vote.Answer`. Two implementations:

- :class:`placerec.query.IndexLocalizer`: an index directory (embed, k-NN search, vote);
- :class:`placerec.predict.CheckpointLocalizer`: a ``classify`` checkpoint (its top-k places)
  or a ``regress`` checkpoint (x,y directly), no index.

``query``, ``evaluate``, the benchmarks (and later tracking) use only this interface; the base
class does the batching and the per-stage timing, an implementation supplies the network
output of a batch (``outputs``), the ranked candidates (``search``) and the answer of one query
(``answer``). :func:`open_localizer` picks the implementation from the path.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from placerec.embed import EmbedOptions, timed_input
from placerec.errors import OptionError, PlacerecError
from placerec.models.embedder import LoadedModel
from placerec.omni import CameraGeometry
from placerec.vote import Answer

STAGES = ("load", "preprocess", "embed", "search", "vote")


@dataclass(frozen=True)
class Candidates:
    """Ranked candidates of a batch of queries, ``K`` per query (padding: id -1, label "").

    Attributes:
        ids: ``[Q, K]`` reference ids (index) or class indices (classifier).
        scores: ``[Q, K]`` L2 distances (index: lower is better) or probabilities (classifier).
        labels: ``[Q, K]`` place labels (object array).
        xy: ``[Q, K, 2]`` positions, metres (NaN where unknown).
    """

    ids: np.ndarray
    scores: np.ndarray
    labels: np.ndarray
    xy: np.ndarray

    @classmethod
    def of_references(cls, ids: np.ndarray, scores: np.ndarray, labels: np.ndarray, xy: np.ndarray) -> Candidates:
        """Candidates of reference ids ``[Q, K]`` (-1: padding) given every reference's label ``[N]``
        and position ``[N, 2]``."""
        ok = ids >= 0
        return cls(ids, scores, np.where(ok, labels[np.maximum(ids, 0)], ""),
                   np.where(ok[..., None], xy[np.maximum(ids, 0)], np.nan))


@dataclass
class QueryResult:
    """One query: its ranked candidates, the voted answer, and (when timed) seconds per stage.

    ``neighbors`` holds the first ``k`` candidates as JSON-ready dicts; ``key`` is their name in
    :meth:`to_dict` (``neighbors`` for an index, ``candidates`` for a classifier).
    """

    query: str
    answer: Answer
    ids: np.ndarray
    scores: np.ndarray
    labels: np.ndarray
    xy: np.ndarray
    neighbors: list[dict[str, Any]] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    key: str = "neighbors"

    def to_dict(self) -> dict[str, Any]:
        return {"query": self.query, self.key: self.neighbors, "answer": self.answer.to_dict()}


class Localizer(ABC):
    """Images in, :class:`QueryResult` out.

    Attributes:
        model: the embedder (and checkpoint) that sees the images.
        geometry: the camera geometry images are cropped with.
        options: batching, backend and precision.
        k: candidates shown per query (and, for an index, neighbours that vote).
        mode: ``retrieval``, ``classify`` or ``regress``.
        label_kind: what the answers name (``cell``, ``section``, ``grid:S``).
    """

    model: LoadedModel
    geometry: CameraGeometry
    options: EmbedOptions
    k: int
    mode: str
    label_kind: str

    # -- what an implementation supplies
    @abstractmethod
    def outputs(self, batch: torch.Tensor) -> np.ndarray:
        """Network output of a preprocessed batch ``[B, 3, S, S]`` (embeddings, probabilities or x,y)."""

    @abstractmethod
    def outputs_for_files(self, files: list[Path], desc: str = "embedding queries", skip_bad: bool = False,
                          use_cache: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(outputs ``[Q, ...]``, ``ok [Q]``) of image files; a bad file raises unless ``skip_bad``.
        ``use_cache``: read and extend the embedding cache / features file of ``options`` where the
        implementation has one (evaluation does; a robot's query loop must not grow it)."""

    @abstractmethod
    def search(self, outputs: np.ndarray, n: int) -> Candidates:
        """The ``n`` best candidates of each query (fewer where there are fewer places)."""

    @abstractmethod
    def answer(self, cands: Candidates, i: int) -> tuple[Answer, list[dict[str, Any]]]:
        """Query ``i``'s answer and its first ``k`` candidates as dicts."""

    @abstractmethod
    def place_labels(self, kind: str) -> np.ndarray:
        """The label of every place this localizer can name, as ``kind`` (raises if it cannot)."""

    @property
    @abstractmethod
    def place_xy(self) -> np.ndarray:
        """``[P, 2]`` positions of the places (references or class centres), metres."""

    result_key: str = "neighbors"

    # -- shared
    def results(self, outputs: np.ndarray, names: list[str], n: int | None = None) -> list[QueryResult]:
        """Results of outputs already computed, with ``max(k, n)`` candidates each."""
        c = self.search(outputs, max(self.k, n or self.k))
        res = []
        for i, name in enumerate(names):
            ans, nbs = self.answer(c, i)
            res.append(QueryResult(name, ans, c.ids[i], c.scores[i], c.labels[i], c.xy[i], nbs, key=self.result_key))
        return res

    def query(self, paths: list[str | Path], n: int | None = None, skip_bad: bool = False) -> list[QueryResult]:
        """Batch query of image files: a bad file (unreadable, or another frame size) raises, naming it,
        or with ``skip_bad`` is left out of the results with a warning."""
        files = [Path(p) for p in paths]
        out, ok = self.outputs_for_files(files, skip_bad=skip_bad)
        if not ok.all():
            if not ok.any():
                raise PlacerecError(f"none of the {len(files)} query image(s) could be used (see the warnings)")
            out, files = out[ok], [f for f, good in zip(files, ok) if good]
        return self.results(out, [str(p) for p in files], n)

    def input_geometry(self, files: list[Path]) -> CameraGeometry:
        """The geometry inputs are cut with; a model without numbers (``--geometry frame``) is first
        completed by detection on ``files`` (:func:`placerec.camera.complete`), once."""
        from placerec.camera import complete

        self.geometry = complete(self.geometry, files)
        return self.geometry

    def query_timed(self, path: str | Path) -> QueryResult:
        """One image end to end at batch 1, with the seconds of each of :data:`STAGES`."""
        x, t_load, t_pre = timed_input(path, self.input_geometry([Path(path)]), self.model.config)
        t2 = time.perf_counter()
        out = self.outputs(x)
        t3 = time.perf_counter()
        c = self.search(out, self.k)
        t4 = time.perf_counter()
        ans, nbs = self.answer(c, 0)
        t5 = time.perf_counter()
        return QueryResult(str(path), ans, c.ids[0], c.scores[0], c.labels[0], c.xy[0], nbs,
                           dict(zip(STAGES, (t_load, t_pre, t3 - t2, t4 - t3, t5 - t4))), key=self.result_key)


def open_localizer(path: str | Path, k: int = 5, options: EmbedOptions = EmbedOptions(), **kw: Any) -> Localizer:
    """An :class:`IndexLocalizer` for an index directory, a :class:`CheckpointLocalizer` for a checkpoint.

    Keywords only one kind takes: ``weighting``, ``threshold``, ``search_params`` (index),
    ``rotations`` (checkpoint); ``geometry`` for both.
    """
    p = Path(path)
    if p.is_file() and p.suffix.lower() in (".csv", ".json", ".txt", ".jpg", ".jpeg", ".png", ".faiss", ".npz"):
        raise PlacerecError(f"{p}: neither an index directory nor a placerec checkpoint (.pt); pass an index "
                            "built by placerec index build or a checkpoint written by placerec train")
    if p.is_file():
        from placerec.predict import CheckpointLocalizer

        ck_kw = {n: v for n, v in kw.items() if n in ("geometry", "rotations")}
        if kw.get("threshold") is not None or kw.get("search_params"):
            raise OptionError(f"{p}: --threshold and --search-params apply to an index, not to a checkpoint")
        return CheckpointLocalizer(path, k=k, options=options, **ck_kw)
    from placerec.query import IndexLocalizer

    ix_kw = {n: v for n, v in kw.items() if n in ("geometry", "weighting", "threshold", "search_params")}
    if kw.get("rotations", 1) != 1:
        raise OptionError(f"{p}: --rotations applies to a classify or regress checkpoint, not to an index")
    return IndexLocalizer(path, k=k, options=options, **ix_kw)
