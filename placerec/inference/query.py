"""Stage: where is this image? Embed, search the index, vote (``placerec query``).

:class:`IndexLocalizer` is the index implementation of :class:`placerec.inference.localizer.Localizer`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from placerec.core.errors import PlacerecError
from placerec.data.manifest import place_labels
from placerec.data.omni import CameraGeometry
from placerec.index.store import (
    LOCAL_KEY,
    STAGE_META,
    PlaceIndex,
    meta_fields,
    recorded_label,
    recorded_shards,
    set_search_params,
)
from placerec.inference.backends import prepare_model, run_model
from placerec.inference.embed import cached_views, embed
from placerec.inference.localizer import (
    Candidates,
    ImageLocalizer,
    merge_candidates,
    outputs_of_files,
    usable_rotations,
    view_outputs,
)
from placerec.inference.options import EmbedOptions
from placerec.inference.rerank import descriptors_and_maps, local_bytes, local_maps, mutual_scores, reorder
from placerec.inference.views import embed_views, rotated_views
from placerec.inference.vote import Answer, check_vote_options, vote
from placerec.models.embedder import LoadedModel, load_recorded_model

KEPT_MAPS_BYTES = 256 << 20  # queries' local maps kept from their embedding pass, at most (beyond: decoded again)


class IndexLocalizer(ImageLocalizer):
    """An index with its embedder: embed, k-NN search, vote (:class:`~placerec.inference.localizer.Localizer`).

    Args:
        index_dir: an index directory; its ``meta.json`` names the embedder, geometry and labels.
        k: neighbours that vote.
        threshold: L2 distance above which the answer is "unknown place".
        rerank: candidates re-ranked by local matches; default the index's own record (``meta.json``'s
            ``rerank``; none where it keeps no local maps), 0: none.
    """

    mode = "retrieval"
    result_key = "neighbors"
    _kept: tuple[list[str], np.ndarray] | None = None  # (files, their local maps) of the last outputs_for_files

    def __init__(self, index_dir: str | Path, k: int = 5, weighting: str = "inverse",
                 threshold: float | None = None, options: EmbedOptions = EmbedOptions(),
                 geometry: CameraGeometry | None = None, search_params: str | None = None,
                 rotations: int | None = None, rerank: int | None = None) -> None:
        check_vote_options(k, threshold)
        self.index_dir = Path(index_dir)
        self.source = str(index_dir)
        # --engine ray on an index built in shards: its shards are searched in Ray actors, index.faiss unread
        in_shards = options.engine.is_ray and bool(recorded_shards(self.index_dir))
        self.index = PlaceIndex.load(self.index_dir, require=STAGE_META, vectors=not in_shards)
        if in_shards:
            from placerec.inference.distributed import ShardSearch

            self.index.searcher = ShardSearch(self.index_dir, self.index.meta, options.engine, search_params)
        elif search_params:
            set_search_params(self.index.index, search_params)
        if len(self.index) == 0:
            raise PlacerecError(f"{index_dir}: the index holds no references; add some with placerec index add")
        with meta_fields(self.index_dir):  # what the index recorded: a damaged field names meta.json
            self.model: LoadedModel = load_recorded_model(self.index.meta["model"], str(self.index_dir))
            self.geometry = geometry or CameraGeometry.from_dict(self.index.meta["geometry"])
            self.label_kind = recorded_label(self.index.meta, self.index_dir)
            recorded = self.index.meta.get("rotations", 1)  # a whole number 1..36: PlaceIndex.load checked it
        self.labels = place_labels(self.index.references, self.index.columns, self.label_kind, str(index_dir))
        self.xy = self.index.xy()
        self.k = k
        # yaw search: each query is matched at this many rotations (a robot passes a place facing any
        # way; its references may all face one); meta.json records the build's choice
        self.rotations = usable_rotations(int(rotations or recorded), self.geometry)
        with meta_fields(self.index_dir):
            record = self.index.meta.get(LOCAL_KEY) or {}
            self.local_stage = str(record["stage"]) if self.index.local is not None else ""
            self.shortlist = int(record["shortlist"]) if self.local_stage else 0
        if rerank is not None:
            if rerank and not self.local_stage:
                raise PlacerecError(f"{index_dir}: keeps no local maps to re-rank with; rebuild it with "
                                    "placerec index build --rerank 10")
            self.shortlist = rerank
        self.weighting = weighting
        self.threshold = threshold
        from placerec.inference.backends import effective_options
        from placerec.inference.options import index_options, refs_in_bf16

        prepare_model(self.model, options)
        with meta_fields(self.index_dir):
            options = index_options(self.index, options, str(index_dir))  # its int8 embedder, if it has one
        # auto: measured on this machine at the batch one frame's network call has, its yaw views (embed_views
        # sends them in one call; 1 for a camera that does not turn): ResNet18 224 px, 2-core Xeon with AMX:
        # bf16 is 2x faster than ONNX Runtime at batch 8, slower at batch 1
        per_frame = min(self.rotations, options.batch_size)
        self.options = replace(effective_options(self.model, replace(options, batch_size=per_frame),
                                                 allow_bf16=refs_in_bf16(self.index)),
                               batch_size=options.batch_size)

    @property
    def place_xy(self) -> np.ndarray:
        return self.xy

    def place_labels(self, kind: str) -> np.ndarray:
        if kind == self.label_kind:
            return self.labels
        return place_labels(self.index.references, self.index.columns, kind, str(self.index_dir))

    @contextmanager
    def single_view(self) -> Iterator[IndexLocalizer]:
        rotations, self.rotations = self.rotations, 1
        try:
            yield self
        finally:
            self.rotations = rotations

    def outputs(self, batch: torch.Tensor) -> np.ndarray:
        """``[B, D]`` embeddings, or with :attr:`rotations` R > 1 ``[B, R * D]``: the embeddings of the
        R yaw rotations of each image side by side (:meth:`search` splits them)."""
        return embed_views(lambda x: run_model(self.model, x, self.options), batch, self.rotations, self.geometry,
                           self.options.batch_size)

    def _file_options(self, skip_bad: bool, use_cache: bool) -> EmbedOptions:
        """:attr:`options` for embedding query files: no cache or features store unless ``use_cache``."""
        opts = replace(self.options, skip_bad=skip_bad)
        return opts if use_cache else replace(opts, cache_dir=None, features=None)

    def _outputs_for_files(self, files: list[Path], desc: str, skip_bad: bool, use_cache: bool,
                           where: Callable[[int], str] | None) -> tuple[np.ndarray, np.ndarray]:
        opts = self._file_options(skip_bad, use_cache)
        geometry = self.input_geometry(files)
        if self.rotations == 1:
            r = embed(self.model, files, geometry, opts, where=where, desc=desc)
            return r.vectors, r.ok
        # the hidden cache keeps the R views of each file side by side, in a store of their own
        return view_outputs(self.model, files, geometry, self.geometry, opts, self.rotations,
                            f"{desc} x {self.rotations} rotations", where)

    def view_outputs_for_files(self, files: list[Path], rotations: int, desc: str = "embedding frames",
                               skip_bad: bool = False, use_cache: bool = False) -> tuple[np.ndarray, np.ndarray]:
        saved, self.rotations = self.rotations, rotations  # this index's yaw search, at the caller's count
        try:  # the descriptors alone: a tracker's frames are never re-ranked
            return self._outputs_for_files(files, desc, skip_bad, use_cache, None)
        finally:
            self.rotations = saved

    def search(self, outputs: np.ndarray, n: int) -> Candidates:
        """The ``n`` nearest references; with rotations, each reference at its best rotation of the query."""
        if self.rotations == 1 or outputs.shape[1] == self.model.embedder.dim:
            dist, ids = self.index.search(outputs, n)
            return self._for_rerank(Candidates.of_references(ids, dist, self.labels, self.xy))
        per_view = outputs.reshape(len(outputs), self.rotations, -1).transpose(1, 0, 2)
        dist, ids = self.index.search(np.ascontiguousarray(per_view.reshape(-1, per_view.shape[2])), n)
        b = len(outputs)
        views = [Candidates.of_references(ids[r * b:(r + 1) * b], dist[r * b:(r + 1) * b], self.labels, self.xy)
                 for r in range(self.rotations)]
        return self._for_rerank(merge_candidates(views, n, lower_is_better=True)[0])

    def _for_rerank(self, c: Candidates) -> Candidates:
        """``c`` with room for the re-ranking's scores where this index re-ranks."""
        return replace(c, matches=np.full(c.ids.shape, np.nan)) if self.shortlist else c

    def timed_outputs(self, batch: torch.Tensor) -> tuple[np.ndarray, np.ndarray | None]:
        """A single query's outputs and, where it re-ranks, the local maps of its yaw views from the same pass
        of the network (``[1, R, positions, channels]``): a second pass would cost most of the first."""
        if not self.shortlist or self.options.backend not in ("auto", "onnx", "torch") or len(batch) != 1:
            return self.outputs(batch), None  # an int8 index's descriptors come from its int8 network
        return self._descriptors_and_maps(batch)

    def _descriptors_and_maps(self, batch: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """``[B, R * D]`` descriptors of a batch's R yaw views side by side (view 0 first, as
        :meth:`outputs`) and their local maps ``[B, R, positions, channels]``, from one pass."""
        return descriptors_and_maps(self.model, batch, self.local_stage, self.options, self.rotations, self.geometry)

    def outputs_for_files(self, files: list[Path], desc: str = "embedding queries", skip_bad: bool = False,
                          use_cache: bool = False, where: Callable[[int], str] | None = None
                          ) -> tuple[np.ndarray, np.ndarray]:
        """As the base class; where this index re-ranks and the queries' maps fit in :data:`KEPT_MAPS_BYTES`,
        the descriptors of the files the embedding cache lacks (with ``use_cache``; else of all) and their
        local maps come from one pass, the maps kept for :meth:`rerank_files` when that was every file. (A
        second evaluate reads the descriptors back and decodes the images again for their maps only.)"""
        self._kept = None
        opts = self._file_options(skip_bad, use_cache)
        if not (self.shortlist and self.index.local is not None and opts.features is None
                and opts.backend in ("auto", "onnx", "torch")
                and len(files) * self.rotations * local_bytes(self.model) <= KEPT_MAPS_BYTES):
            return self._outputs_for_files(files, desc, skip_bad, use_cache, where)
        geometry = self.input_geometry(files)
        runs = f"{desc} x {self.rotations} rotations" if self.rotations > 1 else desc
        maps, passed = np.zeros(0, np.float16), np.zeros(0, int)

        def compute(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # the files the cache lacks
            nonlocal passed
            passed = rows

            def keep(at: np.ndarray, part: np.ndarray) -> None:  # ``at``: positions in ``rows``
                nonlocal maps
                if not maps.size:
                    maps = np.zeros((len(files), *part.shape[1:]), np.float16)
                maps[rows[at]] = part

            named = (lambda j: where(int(rows[j]))) if where else None  # noqa: E731
            return outputs_of_files(self.model, geometry, [files[i] for i in rows], opts, runs,
                                    run=self._descriptors_and_maps, where=named, sink=keep)

        out, ok = cached_views(self.model, files, geometry, opts, self.rotations, compute)
        if maps.size and len(passed) == len(files):  # every file's maps came from this pass
            self._kept = ([str(f) for f, good in zip(files, ok) if good], maps if ok.all() else maps[ok])
        return out, ok

    def take_maps(self, files: list[str]) -> np.ndarray | None:
        kept, self._kept = self._kept, None
        return kept[1] if kept is not None and kept[0] == list(files) else None

    def rerank(self, cands: Candidates, images: torch.Tensor | None, maps: np.ndarray | None = None) -> None:
        """Each query's first :attr:`shortlist` candidates ordered by their mutual local matches with the
        query's yaw view they were found with (:mod:`placerec.inference.rerank`); in place."""
        if not self.shortlist or self.index.local is None:
            return
        n = min(self.shortlist, cands.ids.shape[1])
        views = cands.views if cands.views is not None else np.zeros_like(cands.ids)
        count = len(maps) if maps is not None else len(images) if images is not None else 0
        wanted = sorted({(int(v), i) for i in range(count) for v, r in zip(views[i, :n], cands.ids[i, :n])
                         if r >= 0})
        found: dict[tuple[int, int], np.ndarray] = {}
        if maps is not None:  # from the pass that embedded them (timed_outputs, outputs_for_files)
            found = {(v, i): maps[i, v] for v, i in wanted}
        else:
            assert images is not None, "rerank needs the query images or their maps"
            turned = rotated_views(images, self.rotations, self.geometry) if self.rotations > 1 else [images]
            for v in sorted({v for v, _ in wanted}):  # each yaw view's queries in one pass
                rows = [i for vv, i in wanted if vv == v]
                for i, m in zip(rows, local_maps(self.model, turned[v][rows], self.local_stage, self.options)):
                    found[(v, i)] = m
        for i in range(count):
            ids = cands.ids[i, :n]
            ok = np.flatnonzero(ids >= 0)
            scores = np.full(n, -np.inf)
            for v in np.unique(views[i, ok]):
                sel = ok[views[i, ok] == v]
                scores[sel] = mutual_scores(found[(int(v), i)], self.index.local[ids[sel]])
            if cands.matches is not None:
                cands.matches[i, :n] = np.where(np.isfinite(scores), scores, np.nan)
            cands.reorder(i, reorder(cands.ids[i], scores, n))

    def answer(self, cands: Candidates, i: int) -> tuple[Answer, list[dict[str, Any]]]:
        ids, dist = cands.ids[i, : self.k], cands.scores[i, : self.k]
        matches = None if cands.matches is None else cands.matches[i, : self.k]
        by_matches = matches is not None and bool(np.isfinite(matches[ids >= 0]).all())  # all k re-ranked
        return (vote(ids, dist, self.labels, self.xy, self.weighting, self.threshold,
                     weights=matches if by_matches else None),
                self.neighbors(ids, dist, matches))

    def reference_image(self, ref: int) -> tuple[str, float | None, CameraGeometry] | None:
        row = self.index.references[ref]
        try:
            h: float | None = float(row["heading"]) if str(row.get("heading", "")).strip() else None
        except ValueError:
            h = None
        if "_ref_geometry" not in self.__dict__:
            self._ref_geometry = CameraGeometry.from_dict(self.index.meta["geometry"])
        return str(row["path"]), h, self._ref_geometry

    def neighbors(self, ids: np.ndarray, dist: np.ndarray, matches: np.ndarray | None = None) -> list[dict[str, Any]]:
        """The candidates as dicts; ``matches``: their re-ranking scores (``local_matches``: the summed cosine
        of the query's and the reference's mutual local matches, the order's key within the shortlist)."""
        out = []
        for rank, (i, d) in enumerate(zip(ids, dist)):
            if i < 0:
                continue
            r = self.index.references[int(i)]
            x, y = self.xy[int(i)]
            out.append({"rank": rank + 1, "id": int(i), "path": r.get("path"),
                        "distance": float(np.sqrt(np.maximum(d, 0.0))),  # L2, what --threshold compares
                        "x": None if not np.isfinite(x) else float(x),
                        "y": None if not np.isfinite(y) else float(y),
                        "cell": r.get("cell") or (self.labels[int(i)] if self.label_kind != "section" else None),
                        "section": r.get("section")})
            if matches is not None:
                m = float(matches[rank])
                out[-1]["local_matches"] = None if not np.isfinite(m) else round(m, 3)
        return out
