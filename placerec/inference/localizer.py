"""One interface for "where was this taken?", whatever answers it.

A :class:`Localizer` turns queries into :class:`QueryResult` objects: ranked candidates (place
label, position, score) and one voted :class:`~placerec.inference.vote.Answer`. Every answerer
implements it:

- :class:`placerec.inference.query.IndexLocalizer`: an index directory of images (embed, k-NN search,
  vote);
- :class:`placerec.inference.predict.CheckpointLocalizer`: a ``classify`` checkpoint (its top-k places)
  or a ``regress`` checkpoint (x,y directly), no index;
- :class:`placerec.sensors.query.SensorLocalizer`: a sensor model or an index of sensor embeddings,
  whose queries are manifest rows of readings instead of images.

``query``, ``evaluate`` and the benchmarks use only :class:`Localizer` (:meth:`Localizer.query`,
:meth:`Localizer.locate`, :meth:`Localizer.locate_timed`); the two image localizers share
:class:`ImageLocalizer`, which does the batching and the per-stage timing (an implementation supplies
the network output of a batch, the ranked candidates and the answer of one query), and which tracking
and serving use. :func:`placerec.apps.targets.open_localizer` picks the implementation from the path.
"""

from __future__ import annotations

import logging
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from placerec.core.errors import OptionError, PlacerecError
from placerec.data.manifest import Manifest
from placerec.data.omni import CameraGeometry
from placerec.inference.embed import timed_input
from placerec.inference.options import EmbedOptions
from placerec.inference.views import rotated_views  # noqa: F401  (importable from here as before)
from placerec.inference.vote import Answer
from placerec.models.embedder import LoadedModel

log = logging.getLogger(__name__)

STAGES = ("load", "preprocess", "embed", "search", "rerank", "vote", "heading")


@dataclass(frozen=True)
class Candidates:
    """Ranked candidates of a batch of queries, ``K`` per query (padding: id -1, label "").

    Attributes:
        ids: ``[Q, K]`` reference ids (index) or class indices (classifier).
        scores: ``[Q, K]`` L2 distances (index: lower is better) or probabilities (classifier).
        labels: ``[Q, K]`` place labels (object array).
        xy: ``[Q, K, 2]`` positions, metres (NaN where unknown).
        views: ``[Q, K]`` the yaw view of the query each candidate was found with, or None (all view 0).
        matches: ``[Q, K]`` the re-ranking's score of each candidate (NaN where not re-ranked), or None.
    """

    ids: np.ndarray
    scores: np.ndarray
    labels: np.ndarray
    xy: np.ndarray
    views: np.ndarray | None = None
    matches: np.ndarray | None = None

    def reorder(self, i: int, order: np.ndarray) -> None:
        """Query ``i``'s candidates put in ``order`` (positions of its row), in place."""
        for a in (self.ids, self.scores, self.labels, self.xy, self.views, self.matches):
            if a is not None:
                a[i] = a[i][order]

    def rows(self, rows: slice, first: int | None = None) -> Candidates:
        """Queries ``rows``, their first ``first`` candidates (all: None), as views of these arrays."""
        cols = slice(0, first)
        return Candidates(*(None if a is None else a[rows, cols] for a in (
            self.ids, self.scores, self.labels, self.xy, self.views, self.matches)))  # type: ignore[arg-type]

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

    ``ids``, ``scores``, ``labels``, ``xy``: every candidate, best first; ``scores`` are what the search
    ranks by: squared L2 distances for an index (Faiss's), probabilities for a classifier. ``neighbors``
    holds the first ``k`` candidates as JSON-ready dicts (an index's ``distance`` there is the plain L2,
    what ``--threshold`` compares); ``key`` is their name in :meth:`to_dict` (``neighbors`` for an index,
    ``candidates`` for a classifier).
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
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"query": self.query, **self.extra, self.key: self.neighbors, "answer": self.answer.to_dict()}


def as_paths(paths: str | Path | Iterable[str | Path]) -> list[Path]:
    """A query's files: one path (``loc.query("a.jpg")``) is a list of one, never walked letter by letter."""
    return [Path(paths)] if isinstance(paths, (str, Path)) else [Path(p) for p in paths]


class Localizer(ABC):
    """Queries in, :class:`QueryResult` out.

    Attributes:
        k: candidates shown per query (and, for an index, neighbours that vote).
        mode: ``retrieval``, ``classify`` or ``regress``.
        label_kind: what the answers name (``cell``, ``section``, ``grid:S``).
        source: the path it was opened from (named in its errors).
        inputs: what a query is: ``images`` (image files) or ``readings`` (manifest rows of sensor
            readings; :meth:`query` then takes manifest files).
        result_key: the name of the candidates in :meth:`QueryResult.to_dict`.
    """

    k: int
    mode: str
    label_kind: str
    source: str
    inputs: str = "images"
    result_key: str = "neighbors"

    @abstractmethod
    def place_labels(self, kind: str) -> np.ndarray:
        """The label of every place this localizer can name, as ``kind`` (raises if it cannot)."""

    @property
    @abstractmethod
    def place_xy(self) -> np.ndarray:
        """``[P, 2]`` positions of the places (references or class centres), metres."""

    @abstractmethod
    def query(self, paths: str | Path | list[str | Path], n: int | None = None,
              skip_bad: bool = False) -> list[QueryResult]:
        """Results of the queries in ``paths`` (image files; manifest files for ``readings``)."""

    @abstractmethod
    def locate(self, manifest: Manifest, n: int | None = None, skip_bad: bool = False,
               use_cache: bool = False) -> tuple[list[QueryResult], np.ndarray]:
        """(results of the rows that could be used, ``ok [rows]``) for the queries of a manifest, with
        ``max(k, n)`` candidates each; a bad row raises unless ``skip_bad``. ``use_cache``: read and
        extend the embedding cache where the implementation has one (evaluation does; a robot's query
        loop must not grow it)."""

    @abstractmethod
    def locate_timed(self, manifest: Manifest, i: int) -> QueryResult:
        """Row ``i`` of a manifest end to end at batch 1, with the seconds of each stage."""


class ImageLocalizer(Localizer):
    """Images in, :class:`QueryResult` out: an embedder (and index or head) behind a camera geometry.

    Attributes:
        model: the embedder (and checkpoint) that sees the images.
        geometry: the camera geometry images are cropped with.
        options: batching, backend and precision.
        k: candidates shown per query (and, for an index, neighbours that vote).
        mode: ``retrieval``, ``classify`` or ``regress``.
        label_kind: what the answers name (``cell``, ``section``, ``grid:S``).
        rotations: yaw turns each query is matched at (an index's best view; a checkpoint's average).
    """

    model: LoadedModel
    geometry: CameraGeometry
    options: EmbedOptions
    rotations: int
    shortlist: int = 0  # candidates of each query re-ranked by local matches (an index that keeps them)

    # -- what an implementation supplies
    @abstractmethod
    def outputs(self, batch: torch.Tensor) -> np.ndarray:
        """Network output of a preprocessed batch ``[B, 3, S, S]`` (embeddings, probabilities or x,y)."""

    @abstractmethod
    def outputs_for_files(self, files: list[Path], desc: str = "embedding queries", skip_bad: bool = False,
                          use_cache: bool = False, where: Callable[[int], str] | None = None
                          ) -> tuple[np.ndarray, np.ndarray]:
        """(outputs ``[Q, ...]``, ``ok [Q]``) of image files; a bad file raises unless ``skip_bad``.
        ``use_cache``: read and extend the embedding cache / features file of ``options`` where the
        implementation has one (evaluation does; a robot's query loop must not grow it). ``where(i)``:
        how errors name file ``i`` (a manifest's line), else its path."""

    @abstractmethod
    def search(self, outputs: np.ndarray, n: int) -> Candidates:
        """The ``n`` best candidates of each query (fewer where there are fewer places)."""

    @abstractmethod
    def answer(self, cands: Candidates, i: int) -> tuple[Answer, list[dict[str, Any]]]:
        """Query ``i``'s answer and its first ``k`` candidates as dicts."""

    def rerank(self, cands: Candidates, images: torch.Tensor | None, maps: np.ndarray | None = None) -> None:
        """Re-order each query's first :attr:`shortlist` candidates in place, ``images`` the preprocessed
        queries (``[B, 3, S, S]``, the rows of ``cands``) or ``maps`` their local maps per yaw view
        (``[B, views, positions, channels]``, from the pass that embedded them); nothing for a localizer
        without a re-ranking."""

    def timed_outputs(self, batch: torch.Tensor) -> tuple[np.ndarray, np.ndarray | None]:
        """:meth:`outputs` of a single query, and whatever its :meth:`rerank` needs from the same pass."""
        return self.outputs(batch), None

    def rerank_files(self, cands: Candidates, files: list[str], chunk: int = 32) -> None:
        """:meth:`rerank` of the queries in image ``files``: with the local maps :meth:`outputs_for_files` kept
        from its pass where it kept them for exactly these files, else decoded again, ``chunk`` at a time."""
        if not self.shortlist:
            return
        kept = self.take_maps(files)
        if kept is not None:
            for start in range(0, len(files), chunk):
                rows = slice(start, start + chunk)
                self.rerank(cands.rows(rows), None, kept[rows])
            return
        from placerec.data.omni import load_and_preprocess

        cfg = self.model.config
        geo = self.input_geometry([Path(f) for f in files[:1]])
        for start in range(0, len(files), chunk):
            part = files[start:start + chunk]
            x = torch.from_numpy(np.stack([load_and_preprocess(f, geo, cfg.input_size, cfg.mean, cfg.std,
                                                               cfg.photometric) for f in part]))
            self.rerank(cands.rows(slice(start, start + len(part))), x)  # in place: views of cands' arrays

    def take_maps(self, files: list[str]) -> np.ndarray | None:
        """The local maps ``[Q, views, positions, channels]`` of ``files`` kept from the pass that embedded
        them (handed over once), or None (none kept, or kept for other files)."""
        return None

    @contextmanager
    def single_view(self) -> Iterator[ImageLocalizer]:
        """Within it, each image is matched as it is, with no yaw search of the localizer's own: for a
        caller that turns the images itself and needs to know which turn matched (the tracker)."""
        yield self

    def view_outputs_for_files(self, files: list[Path], rotations: int, desc: str = "embedding frames",
                               skip_bad: bool = False, use_cache: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(``[Q, R * D]``: the :meth:`single_view` outputs of each file's ``rotations`` R yaw-turned views
        side by side, view 0 first; ``ok [Q]``), decoded in the worker processes of :attr:`options`.
        ``use_cache`` as in :meth:`outputs_for_files` (an index's embeddings are cached; class scores are not)."""
        from placerec.inference.views import embed_views

        with self.single_view():
            return outputs_of_files(self.model, self.input_geometry(files), files,
                                    replace(self.options, skip_bad=skip_bad), f"{desc} x {rotations} rotations",
                                    run=lambda b: embed_views(self.outputs, b, rotations, self.geometry,
                                                              self.options.batch_size))

    # -- shared
    def results(self, outputs: np.ndarray, names: list[str], n: int | None = None) -> list[QueryResult]:
        """Results of outputs already computed, with ``max(k, n)`` candidates each."""
        want = max(self.k, n or self.k)
        c = self.search(outputs, max(want, self.shortlist))
        self.rerank_files(c, names)
        c = c.rows(slice(None), want)
        res = []
        for i, name in enumerate(names):
            ans, nbs = self.answer(c, i)
            res.append(QueryResult(name, ans, c.ids[i], c.scores[i], c.labels[i], c.xy[i], nbs, key=self.result_key))
        return res

    def query(self, paths: str | Path | list[str | Path], n: int | None = None,
              skip_bad: bool = False) -> list[QueryResult]:
        """Batch query of image files: a bad file (unreadable, or another frame size) raises, naming it,
        or with ``skip_bad`` is left out of the results with a warning."""
        files = as_paths(paths)
        tables = [p for p in files if p.suffix.lower() in (".csv", ".txt", ".json")]
        if tables:
            raise OptionError(f"{tables[0]}: {self.source} takes query images, not a manifest; score a labelled "
                              "manifest with placerec evaluate (sensor readings go to a sensor model or index)")
        out, ok = self.outputs_for_files(files, skip_bad=skip_bad)
        if not ok.all():
            if not ok.any():
                raise PlacerecError(f"none of the {len(files)} query image(s) could be used (see the warnings)")
            out, files = out[ok], [f for f, good in zip(files, ok) if good]
        return self.with_headings(self.results(out, [str(p) for p in files], n))

    def locate(self, manifest: Manifest, n: int | None = None, skip_bad: bool = False,
               use_cache: bool = False) -> tuple[list[QueryResult], np.ndarray]:
        files = list(manifest.files)
        out, ok = self.outputs_for_files(files, desc="embedding queries", skip_bad=skip_bad, use_cache=use_cache,
                                         where=manifest.where)
        return self.with_headings(self.results(out[ok], [str(f) for f, good in zip(files, ok) if good], n)), ok

    def reference_image(self, ref: int) -> tuple[str, float | None, CameraGeometry] | None:
        """(image file, heading or None, geometry) of reference ``ref``, or None where there are no
        reference images (a classifier)."""
        return None

    def heading_reference(self, result: QueryResult) -> int | None:
        """The reference the heading of ``result`` is measured against (:func:`best_of_place`)."""
        return best_of_place(result.ids[: self.k], result.labels[: self.k], result.answer.label)

    def measure_heading(self, query: str | Path, ref: int) -> Any:
        """The :class:`~placerec.inference.heading.Heading` of the image ``query`` against reference ``ref``,
        or None where it cannot be measured (no yaw symmetry, no reference images, an unreadable one:
        warned once)."""
        from placerec.inference import heading as compass

        src = self.reference_image(ref) if self.geometry.yaw != "none" else None
        if src is None:
            return None
        try:
            q = compass.read_polar(str(query), self.input_geometry([Path(query)]))
            r = self._reference_polar(src[0], src[2])
        except PlacerecError as e:
            if not getattr(self, "_heading_warned", False):
                log.warning("no heading: %s", e)
                self._heading_warned = True
            return None
        return None if q is None or r is None else compass.heading_of(src[1], *compass.relative_yaw(q, r))

    def with_headings(self, results: list[QueryResult]) -> list[QueryResult]:
        """``results`` with the heading of each answer measured against its reference
        (:meth:`heading_reference`, :mod:`placerec.inference.heading`); left None where it cannot be."""
        for res in results:
            res.answer = self.headed(res.answer, res.query, self.heading_reference(res))
        return results

    def headed(self, answer: Answer, query: str | Path, ref: int | None) -> Answer:
        """``answer`` with the heading of the image ``query`` against reference ``ref`` (as it is where
        there is none)."""
        h = self.measure_heading(query, ref) if ref is not None else None
        if h is None:
            return answer
        return replace(answer, heading=h.heading, heading_confidence=h.confidence, heading_relative=h.relative)

    def _reference_polar(self, path: str, geometry: CameraGeometry) -> np.ndarray | None:
        """:func:`~placerec.inference.heading.read_polar` of a reference, the last 512 kept."""
        from placerec.inference import heading as compass

        cache: dict[str, np.ndarray | None] = self.__dict__.setdefault("_polar_cache", {})
        if path not in cache:
            if len(cache) >= 512:
                cache.pop(next(iter(cache)))
            cache[path] = compass.read_polar(path, geometry)
        return cache[path]

    def locate_timed(self, manifest: Manifest, i: int) -> QueryResult:
        return self.query_timed(manifest.files[i])

    def input_geometry(self, files: list[Path]) -> CameraGeometry:
        """The geometry inputs are cut with; a model without numbers (``--geometry frame``) is first
        completed by detection on ``files`` (:func:`placerec.data.camera.complete`), once."""
        from placerec.data.camera import complete

        self.geometry = complete(self.geometry, files)
        return self.geometry

    def query_timed(self, path: str | Path) -> QueryResult:
        """One image end to end at batch 1, with the seconds of each of :data:`STAGES`."""
        x, t_load, t_pre = timed_input(path, self.input_geometry([Path(path)]), self.model.config)
        t2 = time.perf_counter()
        out, maps = self.timed_outputs(x)
        t3 = time.perf_counter()
        c = self.search(out, max(self.k, self.shortlist))
        t4 = time.perf_counter()
        self.rerank(c, x, maps)
        t5 = time.perf_counter()
        ans, nbs = self.answer(c, 0)
        t6 = time.perf_counter()
        k = self.k
        res = QueryResult(str(path), ans, c.ids[0, :k], c.scores[0, :k], c.labels[0, :k], c.xy[0, :k], nbs,
                          dict(zip(STAGES, (t_load, t_pre, t3 - t2, t4 - t3, t5 - t4, t6 - t5))), key=self.result_key)
        self.with_headings([res])
        res.timings["heading"] = time.perf_counter() - t6
        return res


def merge_candidates(per_view: list[Candidates], n: int, lower_is_better: bool) -> tuple[Candidates, np.ndarray]:
    """One ranked list per query from the candidates of several views (rotations) of it: each
    place id keeps its best score over the views, then the best ``n``; and ``[Q, n]`` the view
    each kept candidate came from (-1: padding)."""
    ids = np.concatenate([c.ids for c in per_view], 1)
    sc = np.concatenate([c.scores for c in per_view], 1).astype(np.float64)
    labels = np.concatenate([c.labels for c in per_view], 1)
    xy = np.concatenate([c.xy for c in per_view], 1)
    key = np.where(ids >= 0, sc if lower_is_better else -sc, np.inf)
    order = np.argsort(key, axis=1, kind="stable")
    q = len(ids)
    out_ids = np.full((q, n), -1, dtype=np.int64)
    out_sc = np.full((q, n), np.nan)
    out_lab = np.full((q, n), "", dtype=object)
    out_xy = np.full((q, n, 2), np.nan)
    out_view = np.full((q, n), -1, dtype=np.int64)
    k = per_view[0].ids.shape[1]
    for i in range(q):
        seen: set[int] = set()
        j = 0
        for c in order[i]:
            r = int(ids[i, c])
            if r < 0 or r in seen:
                continue
            seen.add(r)
            out_ids[i, j], out_sc[i, j], out_lab[i, j], out_xy[i, j] = r, sc[i, c], labels[i, c], xy[i, c]
            out_view[i, j] = c // k
            j += 1
            if j == n:
                break
    return Candidates(out_ids, out_sc, out_lab, out_xy, out_view), out_view


def usable_rotations(rotations: int, geometry: CameraGeometry) -> int:
    """``rotations``, or 1 (said in the log) for a camera that does not turn (yaw ``none``: a perspective
    camera, a lens looking forward)."""
    if rotations > 1 and geometry.yaw == "none":
        log.info("the %s camera does not turn with the robot (%s): each frame is matched as it is (1 rotation)",
                 geometry.model, geometry.yaw_reason())
        return 1
    return rotations


def best_of_place(ids: np.ndarray, labels: np.ndarray, label: str | None) -> int | None:
    """The best-ranked candidate id of place ``label`` (the first where none names it); None without any."""
    ok = [(int(i), lab) for i, lab in zip(ids, labels) if i >= 0]
    if not ok:
        return None
    return next((i for i, lab in ok if lab == label), ok[0][0])


def view_outputs(model: LoadedModel, files: list[Path], geometry: CameraGeometry, view_geometry: CameraGeometry,
                 options: EmbedOptions, rotations: int, desc: str, where: Callable[[int], str] | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(``[Q, rotations * D]``: each file's embeddings at ``rotations`` yaw turns (about ``view_geometry``'s
    centre) side by side, ``ok [Q]``): the rows the hidden cache holds are read back, the others embedded
    (decoded in workers, or in Ray actors with ``--engine ray``) and added to it."""
    from placerec.inference.backends import run_model
    from placerec.inference.embed import cached_views
    from placerec.inference.views import embed_views

    def compute(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        todo = [files[i] for i in rows]
        named = (lambda j: where(int(rows[j]))) if where else None  # noqa: E731  (rows of files, not of todo)
        if options.engine.is_ray:  # the views are turned and embedded in the Ray actors
            from placerec.inference.distributed import ray_outputs

            return ray_outputs(model, todo, geometry, options, rotations, view_geometry, desc, where=named)
        return outputs_of_files(model, geometry, todo, options, desc,
                                lambda b: embed_views(lambda x: run_model(model, x, options), b, rotations,
                                                      view_geometry, options.batch_size), where=named)

    return cached_views(model, files, geometry, options, rotations, compute)


def outputs_of_files(model: LoadedModel, geometry: CameraGeometry, files: list[Path], options: EmbedOptions,
                     desc: str, run: Callable[[torch.Tensor], Any], where: Callable[[int], str] | None = None,
                     sink: Callable[[np.ndarray, Any], None] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(``run`` of each image file's batch ``[Q, ...]``, ``ok [Q]``), cut with ``geometry`` and preprocessed
    as ``model``'s inputs, decoded in ``options.workers`` worker processes where there is more than one batch,
    with no cache: the path of outputs that are not one embedding per file (class scores, yaw-searched
    embeddings). A bad file raises unless ``options.skip_bad``. With ``sink``, ``run`` returns ``(outputs,
    extra)`` and ``sink(rows, extra)`` receives the rest of each batch's pass (a re-ranking's local maps)."""
    from placerec.core import progress
    from placerec.core.workers import make_loader
    from placerec.inference.embed import ImageDataset, collate_images, warn_skipped

    cfg = model.config
    ds = ImageDataset(files, geometry, cfg)
    workers = options.workers if len(files) > options.batch_size else 0  # one batch: not worth starting them
    dl = make_loader(ds, options.batch_size, workers, collate_images)
    out: np.ndarray | None = None
    ok = np.zeros(len(files), dtype=bool)
    bad = 0
    for idx, batch, errors in progress.track(dl, desc=desc):
        for j, msg in errors:  # as embed() reports them
            name = where(j) if where else str(files[j])
            if not options.skip_bad:
                raise PlacerecError(f"{name}: {msg.split(': ', 1)[-1]}")
            log.warning("%s: %s (skipped)", name, msg.split(": ", 1)[-1])
            bad += 1
        if len(idx):
            vals = run(batch)
            if sink is not None:
                vals, extra = vals
                sink(np.asarray(idx), extra)
            if out is None:
                out = np.full((len(files), *vals.shape[1:]), np.nan, dtype=vals.dtype)
            out[idx] = vals
            ok[idx] = True
    warn_skipped(bad, len(files))
    return (out if out is not None else np.zeros((len(files), 0))), ok
