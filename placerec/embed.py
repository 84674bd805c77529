"""Batch embedding of image files, with an on-disk cache.

Images are decoded and preprocessed in DataLoader worker processes; the network runs under
``torch.inference_mode`` in channels-last layout, optionally with bf16 autocast. Embeddings
are cached by (embedder digest, preprocessing, file content), so a re-run only embeds new or
changed files.
"""

from __future__ import annotations

import hashlib
import logging
import os
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from placerec import progress
from placerec.errors import OptionError, PlacerecError
from placerec.io import atomic_path
from placerec.manifest import Manifest
from placerec.models.embedder import EmbedderConfig, LoadedModel
from placerec.omni import (
    CameraGeometry,
    crop_circle,
    detect_geometry,
    load_and_preprocess,
    load_camera_json,
    load_cropped,
    normalise,
    read_frame,
    read_image,
)
from placerec.workers import make_loader

log = logging.getLogger(__name__)


def default_cache_dir() -> Path:
    """``$PLACEREC_CACHE`` or ``~/.cache/placerec``."""
    env = os.environ.get("PLACEREC_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "placerec"


@dataclass(frozen=True)
class EmbedOptions:
    """How to run the embedder.

    Attributes:
        batch_size: images per forward pass.
        workers: DataLoader worker processes decoding images (0: decode in this process).
        bf16: bf16 autocast on CPU (about twice the throughput where the CPU supports it).
        channels_last: NHWC memory layout (faster convolutions on CPU).
        cache_dir: embedding cache folder, or None to disable caching.
        skip_bad: warn about and skip unreadable images instead of stopping.
        backend: ``onnx`` (ONNX Runtime), ``torch``, or ``auto``: ONNX Runtime when installed and
            bf16 is off, torch otherwise.
    """

    batch_size: int = 32
    workers: int = 2
    bf16: bool = False
    channels_last: bool = True
    cache_dir: Path | None = None
    skip_bad: bool = False
    backend: str = "auto"

    def __post_init__(self) -> None:
        if self.batch_size < 1:
            raise OptionError(f"--batch must be >= 1, got {self.batch_size}")
        if self.workers < 0:
            raise OptionError(f"--workers must be >= 0, got {self.workers}")
        if self.backend not in ("auto", "onnx", "torch"):
            raise OptionError(f"--backend must be auto, onnx or torch, got {self.backend!r}")


def camera_json(manifest: Manifest) -> Path:
    """Where a data set's ``camera.json`` belongs: beside the manifest CSV, or in the image folder."""
    folder = manifest.source if manifest.source.is_dir() else manifest.source.parent
    return folder / "camera.json"


def resolve_geometry(manifest: Manifest, explicit: CameraGeometry | None = None, n_probe: int = 5,
                     skip_bad: bool = False) -> CameraGeometry:
    """The camera geometry of a data set: explicit, else ``camera.json`` beside the manifest
    (in the folder, for an image folder), else detected.

    Detection reads images spread over the manifest until ``n_probe`` are readable, keeps those
    of the most common frame size (one odd image cannot redefine the camera) and takes the median
    circle. An unreadable image, or one whose circle cannot be found, stops with an error naming it,
    or with ``skip_bad`` is skipped with a warning.
    """
    if explicit is not None:
        return _fit_to_frame(explicit, manifest)
    cam = camera_json(manifest)
    if cam.is_file():
        return load_camera_json(cam)
    n = len(manifest)
    order = list(dict.fromkeys(np.linspace(0, n - 1, min(n, 4 * n_probe)).round().astype(int).tolist()))
    order = order[::4] + [i for i in order if i not in order[::4]]  # spread first, then fill in
    found: list[CameraGeometry] = []
    for i in order:
        if len(found) >= n_probe:
            break
        try:
            found.append(detect_geometry(read_image(manifest.files[i])))
        except PlacerecError as e:
            msg = f"{manifest.where(i)}: {str(e).split(': ', 1)[-1].split(';')[0]}"
            if not skip_bad:
                raise PlacerecError(f"{msg} (while detecting the camera geometry); fix or remove the image, pass "
                                    "--geometry, add a camera.json beside the manifest, or --skip-bad") from None
            log.warning("%s (skipped for geometry detection)", msg)
    if not found:
        raise PlacerecError(f"{manifest.source}: no readable image to detect the camera geometry from; "
                            "check the images or pass --geometry")
    sizes = Counter((g.width, g.height) for g in found)
    (w, h), _ = sizes.most_common(1)[0]
    geos = [g for g in found if (g.width, g.height) == (w, h)]
    if len(sizes) > 1:
        log.warning("probed images have %d frame sizes; using the most common, %dx%d", len(sizes), w, h)
    med = np.median([[g.cx, g.cy, g.r_outer, g.r_inner] for g in geos], axis=0)
    geo = CameraGeometry(cx=float(med[0]), cy=float(med[1]), r_outer=float(med[2]), r_inner=float(med[3]),
                         width=w, height=h)
    log.info("detected camera geometry on %d image(s): %s", len(geos), geo)
    return geo


def _fit_to_frame(geo: CameraGeometry, manifest: Manifest) -> CameraGeometry:
    """An explicit geometry checked against the first readable image: its centre must lie in the frame
    and the circle must overlap it. Frame size is filled in where the geometry has none."""
    for i in range(min(len(manifest), 5)):
        try:
            img = read_image(manifest.files[i])
        except PlacerecError:
            continue
        h, w = img.shape[:2]
        if not (0 <= geo.cx < w and 0 <= geo.cy < h) or geo.r_outer < 4:
            raise OptionError(f"--geometry {geo.cx:g},{geo.cy:g},{geo.r_outer:g}: the circle's centre must lie inside "
                              f"the {w}x{h} frame of {manifest.files[i].name} and its radius be >= 4 pixels")
        if not geo.width or not geo.height:
            geo = replace(geo, width=w, height=h)
        return geo
    return geo


class ImageDataset(Dataset):
    """Preprocessed images: item i -> ``(i, [3, S, S] float32 array or None, error or None)``."""

    def __init__(self, files: Sequence[Path], geometry: CameraGeometry, size: int,
                 mean: tuple[float, ...], std: tuple[float, ...]) -> None:
        self.files = list(files)
        self.geometry = geometry
        self.size = size
        self.mean = mean
        self.std = std

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, i: int) -> tuple[int, np.ndarray | None, str | None]:
        try:
            return i, load_and_preprocess(self.files[i], self.geometry, self.size, self.mean, self.std), None
        except PlacerecError as e:
            return i, None, str(e)


def _collate(items: list[tuple[int, np.ndarray | None, str | None]]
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


_ONNX_FAILED: set[str] = set()  # digests whose ONNX export or session failed in this process


def use_onnx(options: EmbedOptions, digest: str = "") -> bool:
    if options.backend == "torch" or (options.backend == "auto" and options.bf16) or digest in _ONNX_FAILED:
        return False
    from placerec import onnx_backend

    if not onnx_backend.available():
        if options.backend == "onnx":
            raise PlacerecError("--backend onnx needs onnxruntime; pip install onnxruntime or use --backend torch")
        return False
    return True


def run_model(model: LoadedModel, batch: torch.Tensor, options: EmbedOptions) -> np.ndarray:
    """``[B, 3, S, S]`` -> ``[B, D]`` float32 descriptors (ONNX Runtime or torch, see :class:`EmbedOptions`)."""
    if use_onnx(options, model.digest):
        from placerec import onnx_backend

        try:
            sess = onnx_backend.ort_session(model, options.cache_dir)
            return onnx_backend.run_ort(sess, batch)
        except PlacerecError:
            raise
        except Exception as e:  # export or runtime problem: torch still works
            log.warning("ONNX Runtime backend failed (%s: %s); falling back to torch", type(e).__name__, e)
            _ONNX_FAILED.add(model.digest)
    net = model.embedder
    if options.channels_last:
        batch = batch.contiguous(memory_format=torch.channels_last)
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=options.bf16):
        out = net(batch)
    return out.float().numpy()


def prepare_model(model: LoadedModel, options: EmbedOptions) -> None:
    model.embedder.eval()
    if options.channels_last:
        model.embedder.to(memory_format=torch.channels_last)  # type: ignore[call-overload]


def timed_input(path: str | Path, geometry: CameraGeometry, cfg: EmbedderConfig
                ) -> tuple[torch.Tensor, float, float]:
    """One image as a network input ``[1, 3, S, S]``, with the seconds spent decoding and preprocessing
    (the same :func:`~placerec.omni.read_frame` checks as every other path)."""
    t0 = time.perf_counter()
    img, geo = read_frame(path, geometry, cfg.input_size)
    t1 = time.perf_counter()
    x = torch.from_numpy(normalise(crop_circle(img, geo, cfg.input_size), cfg.mean, cfg.std))[None]
    return x, t1 - t0, time.perf_counter() - t1


def _file_key(path: Path) -> str:
    h = hashlib.blake2b(digest_size=16)
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _cache_file(cache_dir: Path, model: LoadedModel, geometry: CameraGeometry, options: EmbedOptions) -> Path:
    cfg = model.config
    key = f"{model.digest}|{cfg.input_size}|{cfg.mean}|{cfg.std}|{geometry}|bf16={options.bf16}"
    return cache_dir / "embeddings" / (hashlib.sha256(key.encode()).hexdigest()[:24] + ".npz")


def _read_cache(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        return {}
    try:
        with np.load(path, allow_pickle=False) as z:
            return dict(zip(z["keys"].tolist(), z["vecs"]))
    except Exception:  # a damaged cache is only a lost speed-up
        log.warning("embedding cache %s is unreadable; recomputing", path)
        return {}


def _write_cache(path: Path, cache: dict[str, np.ndarray]) -> None:
    if not cache:
        return
    keys = np.array(list(cache.keys()))
    vecs = np.stack(list(cache.values())).astype(np.float32)
    with atomic_path(path) as tmp:
        with tmp.open("wb") as fh:
            np.savez(fh, keys=keys, vecs=vecs)


def embed_files(
    model: LoadedModel,
    files: Sequence[Path],
    geometry: CameraGeometry,
    options: EmbedOptions = EmbedOptions(),
    where: Callable[[int], str] | None = None,
    desc: str = "embedding",
) -> tuple[np.ndarray, np.ndarray]:
    """Embed image files.

    Returns:
        ``(embeddings [N, D] float32, ok [N] bool)``; rows of bad images (only with
        ``skip_bad``) are zero and ``ok`` is False there.

    Raises:
        PlacerecError: an image is unreadable and ``skip_bad`` is off.
    """
    files = [Path(f) for f in files]
    n = len(files)
    cfg = model.config
    out = np.zeros((n, model.embedder.dim), dtype=np.float32)
    ok = np.zeros(n, dtype=bool)

    cache: dict[str, np.ndarray] = {}
    keys: list[str | None] = [None] * n
    cache_path = None
    if options.cache_dir is not None:
        cache_path = _cache_file(Path(options.cache_dir), model, geometry, options)
        cache = _read_cache(cache_path)
        for i, f in enumerate(files):
            try:
                keys[i] = _file_key(f)
            except OSError:
                continue  # reported when it is decoded
            hit = cache.get(keys[i])  # type: ignore[arg-type]
            if hit is not None:
                out[i] = hit
                ok[i] = True
        if ok.any():
            log.info("embedding cache: %d of %d image(s) already done", int(ok.sum()), n)
    todo = np.flatnonzero(~ok)
    if len(todo):
        ds = ImageDataset([files[i] for i in todo], geometry, cfg.input_size, cfg.mean, cfg.std)
        workers = options.workers if len(todo) >= 4 * options.batch_size else 0
        loader = make_loader(ds, options.batch_size, workers, collate_fn=_collate)
        prepare_model(model, options)
        bad = 0
        n_batches = (len(todo) + options.batch_size - 1) // options.batch_size
        for idx, batch, errors in progress.track(loader, total=n_batches, desc=desc):
            for j, msg in errors:
                i = int(todo[j])
                loc = where(i) if where else str(files[i])
                if not options.skip_bad:
                    raise PlacerecError(f"{loc}: {msg.split(': ', 1)[-1]}")
                log.warning("%s: %s (skipped)", loc, msg.split(": ", 1)[-1])
                bad += 1
            if batch is None:
                continue
            vecs = run_model(model, batch, options)
            rows = todo[np.asarray(idx, dtype=np.int64)]
            out[rows] = vecs
            ok[rows] = True
            for r, v in zip(rows, vecs):
                k = keys[int(r)]
                if k is not None:
                    cache[k] = v
        if bad:
            log.warning("skipped %d unreadable image(s) of %d", bad, n)
        if cache_path is not None:
            _write_cache(cache_path, cache)
    return out, ok


def embed_manifest(model: LoadedModel, manifest: Manifest, geometry: CameraGeometry,
                   options: EmbedOptions = EmbedOptions(), desc: str = "embedding"
                   ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`embed_files` over a manifest, with errors naming the manifest line."""
    return embed_files(model, manifest.files, geometry, options, where=manifest.where, desc=desc)
