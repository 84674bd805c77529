"""Stage: where is this image? Embed, search the index, vote (``placerec query``)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from placerec.embed import EmbedOptions, embed_files, prepare_model, run_model, timed_input
from placerec.errors import OptionError, PlacerecError
from placerec.index import PlaceIndex
from placerec.index.store import STAGE_META, set_search_params
from placerec.manifest import place_labels
from placerec.models.embedder import LoadedModel, load_recorded_model
from placerec.omni import CameraGeometry
from placerec.vote import Answer, vote

STAGES = ("load", "preprocess", "embed", "search", "vote")


@dataclass
class QueryResult:
    """One query's neighbours and voted answer; ``timings`` in seconds per stage when measured."""

    query: str
    ids: np.ndarray
    distances: np.ndarray
    answer: Answer
    neighbors: list[dict[str, Any]] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"query": self.query, "neighbors": self.neighbors, "answer": self.answer.to_dict()}


class Localizer:
    """An index with its embedder, ready to answer queries.

    Args:
        index_dir: an index directory; its ``meta.json`` names the embedder, geometry and labels.
        k: neighbours that vote.
        threshold: L2 distance above which the answer is "unknown place".
    """

    def __init__(self, index_dir: str | Path, k: int = 5, weighting: str = "inverse",
                 threshold: float | None = None, options: EmbedOptions = EmbedOptions(),
                 geometry: CameraGeometry | None = None, search_params: str | None = None) -> None:
        if k < 1:
            raise OptionError(f"--k must be >= 1, got {k}")
        if threshold is not None and not threshold > 0:
            raise OptionError(f"--threshold must be a positive distance, got {threshold}")
        self.index_dir = Path(index_dir)
        self.index = PlaceIndex.load(self.index_dir, require=STAGE_META)
        if len(self.index) == 0:
            raise PlacerecError(f"{index_dir}: the index holds no references; add some with placerec index add")
        if search_params:
            set_search_params(self.index.index, search_params)
        self.model: LoadedModel = load_recorded_model(self.index.meta["model"], str(self.index_dir))
        self.geometry = geometry or CameraGeometry.from_dict(self.index.meta["geometry"])
        self.label_kind = self.index.meta.get("label", "cell")
        self.labels = place_labels(self.index.references, self.index.columns, self.label_kind, str(index_dir))
        self.xy = self.index.xy()
        self.k = k
        self.weighting = weighting
        self.threshold = threshold
        self.options = options
        prepare_model(self.model, options)

    def neighbors(self, ids: np.ndarray, dist: np.ndarray) -> list[dict[str, Any]]:
        out = []
        for rank, (i, d) in enumerate(zip(ids, dist)):
            if i < 0:
                continue
            r = self.index.references[int(i)]
            x, y = self.xy[int(i)]
            out.append({"rank": rank + 1, "id": int(i), "path": r.get("path"), "distance": float(d),
                        "x": None if not np.isfinite(x) else float(x),
                        "y": None if not np.isfinite(y) else float(y),
                        "cell": r.get("cell") or (self.labels[int(i)] if self.label_kind != "section" else None),
                        "section": r.get("section")})
        return out

    def answer(self, ids: np.ndarray, dist: np.ndarray) -> Answer:
        return vote(ids[: self.k], dist[: self.k], self.labels, self.xy, self.weighting, self.threshold)

    def query_embeddings(self, emb: np.ndarray, names: list[str], k_search: int | None = None
                         ) -> list[QueryResult]:
        dist, ids = self.index.search(emb, max(self.k, k_search or self.k))
        return [QueryResult(n, ids[i], dist[i], self.answer(ids[i], dist[i]),
                            self.neighbors(ids[i, : self.k], dist[i, : self.k])) for i, n in enumerate(names)]

    def query(self, paths: list[str | Path]) -> list[QueryResult]:
        """Batch query of image files."""
        # queries never touch the embedding cache: a robot's query loop would grow it without bound
        opts = EmbedOptions(**{**self.options.__dict__, "skip_bad": False, "cache_dir": None})
        emb, _ = embed_files(self.model, [Path(p) for p in paths], self.geometry, opts, desc="embedding queries")
        return self.query_embeddings(emb, [str(p) for p in paths])

    def query_timed(self, path: str | Path) -> QueryResult:
        """One image end to end at batch 1, with the time of each stage."""
        x, t_load, t_pre = timed_input(path, self.geometry, self.model.config)
        t2 = time.perf_counter()
        emb = run_model(self.model, x, self.options)
        t3 = time.perf_counter()
        dist, ids = self.index.search(emb, self.k)
        t4 = time.perf_counter()
        ans = self.answer(ids[0], dist[0])
        t5 = time.perf_counter()
        timings = dict(zip(STAGES, (t_load, t_pre, t3 - t2, t4 - t3, t5 - t4)))
        return QueryResult(str(path), ids[0], dist[0], ans, self.neighbors(ids[0], dist[0]), timings)
