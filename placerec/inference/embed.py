"""Batch embedding of image files: the orchestration.

Images are decoded and preprocessed in DataLoader worker processes (:mod:`placerec.core.workers`); the
network runs through :mod:`placerec.inference.backends` (ONNX Runtime or torch, channels-last, optional bf16
autocast). Vectors already in an embeddings store (:mod:`placerec.inference.features`: an explicit
``--features`` folder, or the hidden cache, one store per embedder and preprocessing) are reused;
only new or changed files are embedded, and they are appended to the store.

Camera geometry lives in :mod:`placerec.data.camera`; the names below that moved there, to
:mod:`placerec.inference.backends` and to :mod:`placerec.inference.features` are importable from here as before.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from placerec.core import progress
from placerec.core.errors import OptionError, PlacerecError
from placerec.core.workers import make_loader
from placerec.data.camera import camera_json, resolve_geometry
from placerec.data.manifest import Manifest, sample_folders
from placerec.data.omni import CameraGeometry, load_and_preprocess, load_cropped, load_cropped_timed, normalise
from placerec.inference.backends import prepare_model, run_model, use_onnx
from placerec.inference.features import HEADER, FeatureStore, StoreSpec, default_cache_dir, file_key, open_cache_store
from placerec.inference.options import EmbedOptions
from placerec.models.embedder import EmbedderConfig, LoadedModel

__all__ = [
    "EmbedOptions", "EmbedResult", "ImageDataset", "cached_views", "camera_json", "default_cache_dir", "embed",
    "embed_manifest", "prepare_model", "resolve_geometry", "run_model", "scan_images", "timed_input", "use_onnx",
    "write_features",
]

log = logging.getLogger(__name__)

FLUSH_EVERY = 2048  # embedded vectors per appended shard in a long run


class ImageDataset(Dataset):
    """Preprocessed images: item i -> ``(i, [3, S, S] float32 array or None, error or None)``."""

    def __init__(self, files: Sequence[Path], geometry: CameraGeometry, cfg: EmbedderConfig) -> None:
        self.files = list(files)
        self.geometry = geometry
        self.size = cfg.input_size
        self.mean, self.std, self.photometric = cfg.mean, cfg.std, cfg.photometric

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, i: int) -> tuple[int, np.ndarray | None, str | None]:
        try:
            return i, load_and_preprocess(self.files[i], self.geometry, self.size, self.mean, self.std,
                                          self.photometric), None
        except PlacerecError as e:
            return i, None, str(e)


def collate_images(items: list[tuple[int, np.ndarray | None, str | None]]
             ) -> tuple[list[int], torch.Tensor | None, list[tuple[int, str]]]:
    ok = [(i, a) for i, a, e in items if a is not None]
    errors = [(i, e) for i, a, e in items if e is not None]
    batch = torch.from_numpy(np.stack([a for _, a in ok])) if ok else None
    return [i for i, _ in ok], batch, errors


class _CheckDataset(Dataset):
    """Item i -> ``(i, error message or None)``: decode and crop only, nothing sent back."""

    def __init__(self, files: Sequence[Path], geometry: CameraGeometry, size: int) -> None:
        self.files, self.geometry, self.size = list(files), geometry, size

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, i: int) -> tuple[int, str | None]:
        try:
            load_cropped(self.files[i], self.geometry, self.size)
            return i, None
        except PlacerecError as e:
            return i, str(e)


def scan_images(manifest: Manifest, geometry: CameraGeometry, size: int, workers: int = 2, skip_bad: bool = False,
                desc: str = "checking images") -> Manifest:
    """Decode every image of ``manifest`` once (in ``workers`` processes) before a long run.

    Returns the manifest without the bad images (only with ``skip_bad``; they are logged).

    Raises:
        PlacerecError: the first bad image, naming its manifest line, when ``skip_bad`` is off.
    """
    loader = make_loader(_CheckDataset(manifest.files, geometry, size), 16, workers if len(manifest) >= 64 else 0,
                         collate_fn=list)
    bad: list[int] = []
    for items in progress.track(loader, total=(len(manifest) + 15) // 16, desc=desc):
        for i, msg in items:
            if msg is None:
                continue
            loc = f"{manifest.where(i)}: {msg.split(': ', 1)[-1]}"
            if not skip_bad:
                raise PlacerecError(f"{loc}; or pass --skip-bad to skip it")
            log.warning("%s (skipped)", loc)
            bad.append(i)
    if not bad:
        return manifest
    log.warning("skipped %d bad image(s) of %d", len(bad), len(manifest))
    if len(bad) == len(manifest):
        raise PlacerecError(f"{manifest.source}: none of its {len(manifest)} image(s) is usable")
    return manifest.subset(np.setdiff1d(np.arange(len(manifest)), bad))


def timed_input(path: str | Path, geometry: CameraGeometry, cfg: EmbedderConfig
                ) -> tuple[torch.Tensor, float, float]:
    """One image as a network input ``[1, 3, S, S]``, with the seconds spent decoding and preprocessing
    (:func:`~placerec.data.omni.load_cropped_timed`: the same decode and crop as every other path)."""
    crop, t_load, t_crop = load_cropped_timed(path, geometry, cfg.input_size)
    t1 = time.perf_counter()
    x = torch.from_numpy(normalise(crop, cfg.mean, cfg.std, cfg.photometric))[None]
    return x, t_load, t_crop + time.perf_counter() - t1


@dataclass
class EmbedResult:
    """What :func:`embed` returns.

    Attributes:
        vectors: ``[N, D]`` float32; rows of bad images (only with ``skip_bad``) are zero.
        ok: ``[N]`` bool, False for those rows.
        reused: how many vectors came from the store (cache or ``--features``).
        embedded: how many were computed now.
        appended: how many new vectors were written to the store.
        store: the store used, or None.
    """

    vectors: np.ndarray
    ok: np.ndarray
    reused: int = 0
    embedded: int = 0
    appended: int = 0
    store: FeatureStore | None = None


def _open_store(model: LoadedModel, geometry: CameraGeometry, options: EmbedOptions) -> FeatureStore | None:
    if (options.features is None and options.cache_dir is None) or options.backend == "onnx-int8":
        return None
    spec = StoreSpec.of(model, geometry, options.bf16)
    if options.features is not None:
        return FeatureStore.create(options.features, spec)  # refuses another embedder's store
    return open_cache_store(options.cache_dir, spec) if options.cache_dir is not None else None


def embed(
    model: LoadedModel,
    files: Sequence[Path],
    geometry: CameraGeometry,
    options: EmbedOptions = EmbedOptions(),
    where: Callable[[int], str] | None = None,
    desc: str = "embedding",
) -> EmbedResult:
    """Embed image files, reusing and extending the store that ``options`` name (see the module docstring).

    Raises:
        PlacerecError: an image is unreadable and ``skip_bad`` is off, or ``options.features`` names a store
            made by another embedder (or geometry, or bf16 setting), or a damaged one.
    """
    from placerec.inference.backends import effective_options

    options = effective_options(model, options)  # auto: the backend measured fastest on this machine
    files = [Path(f) for f in files]
    n = len(files)
    out = np.zeros((n, model.embedder.dim), dtype=np.float32)
    ok = np.zeros(n, dtype=bool)

    made = options.features is not None and not (Path(options.features) / HEADER).is_file()
    made_folder = options.features is not None and not Path(options.features).exists()
    store = _open_store(model, geometry, options)
    keys = _reuse(store, files, out, ok, options)
    reused = int(ok.sum())
    todo = np.flatnonzero(~ok)
    writer = _StoreWriter(store, keys, out, files, options)
    if len(todo):
        try:
            _embed_rows(model, files, todo, geometry, options, out, ok, writer, where, desc)
        except BaseException:
            try:
                writer.flush()
            except Exception as e:  # the first error is the one to report
                log.warning("could not keep the vectors embedded so far (%s)", e)
            if made and store is not None:
                try:  # a store made here and left empty would refuse the next run's embedder
                    store.discard_if_empty(folder=made_folder)
                except Exception as e:
                    log.warning("could not remove the empty features folder %s (%s)", store.path, e)
            raise
    writer.flush()
    return EmbedResult(out, ok, reused=reused, embedded=int(ok.sum()) - reused, appended=writer.appended,
                       store=store)


def _reuse(store: FeatureStore | None, files: list[Path], out: np.ndarray, ok: np.ndarray, options: EmbedOptions
           ) -> list[str | None]:
    """Each file's content key; the vectors the store already has go into ``out`` (``ok`` set)."""
    keys: list[str | None] = [None] * len(files)
    if store is None:
        return keys
    for i, f in enumerate(files):
        try:
            keys[i] = key = file_key(f)
        except OSError:
            continue  # reported when it is decoded
        hit = store.get(key)
        if hit is not None:
            out[i] = hit
            ok[i] = True
    if ok.any():
        log.info("%s: %d of %d image(s) already embedded", "embedding cache" if options.features is None
                 else options.features, int(ok.sum()), len(files))
    return keys


class _StoreWriter:
    """Rows embedded now go to the store every :data:`FLUSH_EVERY` rows and at the end, so a long run
    that stops keeps what it did; a cache that cannot be written is a warning, a features folder an error."""

    def __init__(self, store: FeatureStore | None, keys: list[str | None], out: np.ndarray, files: list[Path],
                 options: EmbedOptions) -> None:
        self.store, self.keys, self.out, self.files, self.options = store, keys, out, files, options
        self.pending: list[int] = []
        self.appended = 0

    def add(self, rows: np.ndarray) -> None:
        self.pending.extend(rows.tolist())
        if len(self.pending) >= FLUSH_EVERY:
            self.flush()

    def flush(self) -> None:
        done = [(r, k) for r in self.pending if (k := self.keys[r]) is not None]
        self.pending.clear()
        if self.store is None or not done:
            return
        rows = [r for r, _ in done]
        try:
            self.appended += self.store.append([k for _, k in done], self.out[rows], [self.files[r] for r in rows])
        except OSError as e:
            if self.options.features is not None:
                raise
            log.warning("embedding cache %s not written (%s)", self.store.path, e)


def _embed_rows(model: LoadedModel, files: list[Path], todo: np.ndarray, geometry: CameraGeometry,
                options: EmbedOptions, out: np.ndarray, ok: np.ndarray, writer: _StoreWriter,
                where: Callable[[int], str] | None, desc: str) -> None:
    """Decode and embed the files of rows ``todo`` into ``out`` (``ok`` set), batch by batch, on this machine
    or on Ray (``options.engine``); either way the rows go to the store as they finish."""
    todo_files = [files[i] for i in todo]
    if options.engine.is_ray:
        from placerec.core.engine import ray_session
        from placerec.inference.distributed import ray_batches

        with ray_session(options.engine):
            _consume(ray_batches(model, todo_files, geometry, options), files, todo, options, out, ok, writer,
                     where, desc)
        return
    _consume(_local_batches(model, todo_files, geometry, options), files, todo, options, out, ok, writer, where, desc)


def _local_batches(model: LoadedModel, files: list[Path], geometry: CameraGeometry, options: EmbedOptions
                   ) -> Iterator[tuple[np.ndarray, np.ndarray, list[tuple[int, str]]]]:
    """``(positions into files, vectors, [(position, error)])`` per batch, decoded in DataLoader workers."""
    ds = ImageDataset(files, geometry, model.config)
    workers = options.workers if len(files) >= 4 * options.batch_size else 0
    loader = make_loader(ds, options.batch_size, workers, collate_fn=collate_images)
    prepare_model(model, options)
    for idx, batch, errors in loader:
        vecs = run_model(model, batch, options) if batch is not None else np.zeros((0, model.embedder.dim))
        yield np.asarray(idx, dtype=np.int64), vecs, errors


def _consume(batches: Iterator[tuple[np.ndarray, np.ndarray, list[tuple[int, str]]]], files: list[Path],
             todo: np.ndarray, options: EmbedOptions, out: np.ndarray, ok: np.ndarray, writer: _StoreWriter,
             where: Callable[[int], str] | None, desc: str) -> None:
    bad = 0
    n_batches = (len(todo) + options.batch_size - 1) // options.batch_size
    for idx, vecs, errors in progress.track(batches, total=n_batches, desc=desc):
        for j, msg in errors:
            i = int(todo[j])
            loc = where(i) if where else str(files[i])
            if not options.skip_bad:
                raise PlacerecError(f"{loc}: {msg.split(': ', 1)[-1]}")
            log.warning("%s: %s (skipped)", loc, msg.split(": ", 1)[-1])
            bad += 1
        if not len(idx):
            continue
        rows = todo[idx]
        out[rows] = vecs
        ok[rows] = True
        writer.add(rows)
    warn_skipped(bad, len(files))


def warn_skipped(bad: int, total: int) -> None:
    """The closing count of a run that skipped bad images (``--skip-bad``), each already warned about."""
    if bad:
        log.warning("skipped %d image(s) of %d that could not be used (unreadable, or another frame size)", bad,
                    total)


def cached_views(model: LoadedModel, files: Sequence[Path], geometry: CameraGeometry, options: EmbedOptions,
                 views: int, compute: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
                 ) -> tuple[np.ndarray, np.ndarray]:
    """``(outputs [Q, views * D], ok [Q])`` of yaw-searched files: the rows the hidden cache
    (``options.cache_dir``) holds for this embedder, geometry and number of views are read back, the
    others come from ``compute(rows)`` (positions into ``files``) and are appended to it. No cache (or
    int8): ``compute`` does all."""
    files = [Path(f) for f in files]
    store = None
    if options.cache_dir is not None and options.backend != "onnx-int8":
        store = open_cache_store(options.cache_dir, StoreSpec.of(model, geometry, options.bf16, views))
    if store is None:
        return compute(np.arange(len(files)))
    out = np.zeros((len(files), views * model.embedder.dim), dtype=np.float32)
    ok = np.zeros(len(files), dtype=bool)
    keys = _reuse(store, files, out, ok, options)
    todo = np.flatnonzero(~ok)
    if len(todo):
        vals, done = compute(todo)
        if done.any():
            out[todo[done]] = vals[done]
        ok[todo[done]] = True
        writer = _StoreWriter(store, keys, out, files, options)
        writer.add(todo[done])
        writer.flush()
    return out, ok


def embed_manifest(model: LoadedModel, manifest: Manifest, geometry: CameraGeometry,
                   options: EmbedOptions = EmbedOptions(), desc: str = "embedding"
                   ) -> tuple[np.ndarray, np.ndarray]:
    """``(vectors, ok)`` of :func:`embed` over a manifest's images, with errors naming the manifest line."""
    r = embed(model, manifest.files, geometry, options, where=manifest.where, desc=desc)
    return r.vectors, r.ok


def write_features(
    manifest_path: str | Path,
    out: str | Path,
    model: str = "efficientnet_lite0",
    options: EmbedOptions = EmbedOptions(),
    geometry: CameraGeometry | None = None,
    weights: str | None = None,
    input_size: int | None = None,
    pooling: str = "gem",
    split: str | None = None,
    photometric: str | None = None,
    descriptor: str | None = None,
) -> EmbedResult:
    """``placerec embed``: embed a manifest into the features folder ``out`` (created, or appended to).

    Args:
        model: a registry name, a placerec checkpoint, or an index directory (its own embedder and,
            unless the manifest has a ``camera.json`` or ``geometry`` is given, its geometry: the
            vectors ``placerec evaluate INDEX --features OUT`` can reuse).

    Raises:
        PlacerecError: ``out`` holds another embedder's vectors, or any input is bad.
    """
    from placerec.core.outputs import claim, path_inputs
    from placerec.inference.features import FEATURES

    claim(out, FEATURES, [manifest_path, *sample_folders(manifest_path), *path_inputs(model), *path_inputs(weights)],
          continues=True)
    from placerec.core.engine import session

    with session(options.engine):  # Ray reached (or refused) before anything is written
        return _write_features(manifest_path, out, model, options, geometry, weights, input_size, pooling, split,
                               photometric, descriptor)


def _write_features(manifest_path: str | Path, out: str | Path, model: str, options: EmbedOptions,
                    geometry: CameraGeometry | None, weights: str | None, input_size: int | None, pooling: str,
                    split: str | None, photometric: str | None, descriptor: str | None = None) -> EmbedResult:
    from placerec.data.manifest import read_manifest
    from placerec.data.omni import MAX_SIZE
    from placerec.index.store import STAGE_META, is_index_dir
    from placerec.models.embedder import load_model, load_recorded_model

    if input_size is not None and not 32 <= input_size <= MAX_SIZE:
        raise OptionError(f"--size must lie in [32, {MAX_SIZE}] pixels, got {input_size}")
    manifest = read_manifest(manifest_path, skip_bad=options.skip_bad).split(split)
    if is_index_dir(Path(model)):
        from placerec.index.store import PlaceIndex

        index = PlaceIndex.load(model, require=STAGE_META)
        loaded = load_recorded_model(index.meta["model"], str(model))
        if geometry is None and not camera_json(manifest).is_file():
            geo = CameraGeometry.from_dict(index.meta["geometry"])
        else:
            geo = resolve_geometry(manifest, geometry, skip_bad=options.skip_bad)
    else:
        loaded = load_model(model, weights=weights, pooling=pooling, input_size=input_size, photometric=photometric,
                            descriptor=descriptor)
        geo = resolve_geometry(manifest, geometry, skip_bad=options.skip_bad)
    return embed(loaded, manifest.files, geo, replace(options, features=Path(out)), where=manifest.where,
                 desc="embedding")
