"""Stage: fill an index directory with reference embeddings (``placerec index build/add``)."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from placerec.camera import camera_json, resolve_geometry
from placerec.embed import EmbedOptions, embed_manifest
from placerec.errors import OptionError, PlacerecError
from placerec.index import PlaceIndex
from placerec.index.store import STAGE_META, check_out_dir, check_writable_index, index_lock
from placerec.manifest import Manifest, place_labels, read_manifest
from placerec.models.embedder import load_model, load_recorded_model, model_record
from placerec.omni import CameraGeometry
from placerec.pretext import MAX_SIZE

log = logging.getLogger(__name__)


def reference_rows(manifest: Manifest, keep: np.ndarray) -> list[dict[str, str]]:
    """Manifest rows to store, ``path`` made absolute, only where ``keep``."""
    rows = []
    for i in np.flatnonzero(keep):
        r = dict(manifest.rows[i])
        r["path"] = str(manifest.files[i])
        rows.append(r)
    return rows


def build_index(
    manifest_path: str | Path,
    out_dir: str | Path,
    model: str = "efficientnet_lite0",
    factory: str = "Flat",
    label: str = "cell",
    options: EmbedOptions = EmbedOptions(),
    geometry: CameraGeometry | None = None,
    weights: str | None = None,
    input_size: int | None = None,
    pooling: str = "gem",
    split: str | None = None,
    search_params: str | None = None,
) -> PlaceIndex:
    """Embed every image of a manifest and write an index directory at ``out_dir``.

    Args:
        model: a registry name or a placerec checkpoint.
        label: what queries vote on: ``cell``, ``section`` or ``grid:SIZE`` (metres).
        geometry: camera geometry; default ``camera.json`` beside the manifest, else detected.
        weights: weights for a registry name (``random``, ``imagenet`` or a file).
        input_size: network input side for a registry name (checkpoints carry their own).
        split: only rows of this ``split`` (e.g. ``train``).
        search_params: Faiss search parameters (``nprobe=16``); default: autotuned (see
            :meth:`PlaceIndex.build`).

    Raises:
        PlacerecError: ``out_dir`` exists and is neither a placerec index nor an empty folder
            (it is never replaced then), or any input is bad.
    """
    check_out_dir(out_dir)
    if input_size is not None and not 32 <= input_size <= MAX_SIZE:
        raise OptionError(f"--size must lie in [32, {MAX_SIZE}] pixels, got {input_size}")
    manifest = read_manifest(manifest_path, skip_bad=options.skip_bad).split(split)
    place_labels(manifest.rows, manifest.columns, label, str(manifest.source))  # fail early
    loaded = load_model(model, weights=weights, input_size=input_size, pooling=pooling)
    geo = resolve_geometry(manifest, geometry, skip_bad=options.skip_bad)
    from placerec.backends import choose, onnx_failed

    choice = choose(loaded, options, allow_bf16=options.features is None)
    if not choice.source.startswith("measured"):  # a measurement logs itself
        log.info("backend: %s", choice.describe())
    emb, ok = embed_manifest(loaded, manifest, geo, options, desc="embedding references")
    built_with = "torch (ONNX Runtime failed)" if choice.backend == "onnx" and onnx_failed(loaded) else choice.name
    if not ok.any():
        raise PlacerecError(f"{manifest.source}: no image could be embedded; check the files")
    meta = {"model": model_record(loaded), "geometry": geo.to_dict(), "label": label,
            "manifest": str(Path(manifest_path).resolve()),
            "backend": {"built_with": built_with, "source": choice.source, "ms_per_image": choice.ms_per_image,
                        "cosine_to_fp32": choice.cosine}}
    index = PlaceIndex.build(emb[ok], reference_rows(manifest, ok), manifest.columns, factory, meta, search_params)
    check_out_dir(out_dir)  # again: it may have changed while we embedded
    index.save(out_dir)
    log.debug("wrote %s: %d references, dimension %d, %s", out_dir, len(index), index.dim, factory)
    return index


def add_to_index(index_dir: str | Path, manifest_path: str | Path, options: EmbedOptions = EmbedOptions(),
                 split: str | None = None) -> tuple[PlaceIndex, int]:
    """Embed a manifest with the index's own embedder and append it; old references are kept as
    they are (not re-embedded). Returns the index and the number of references added.

    Holds the index's writers' lock from reading the index to writing it back, so concurrent adds
    are serialised and none is lost (``placerec.index`` module docstring).
    """
    with index_lock(index_dir):
        index = PlaceIndex.load(index_dir, require=STAGE_META)
        check_writable_index(Path(index_dir))
        loaded = load_recorded_model(index.meta["model"], str(index_dir))
        manifest = read_manifest(manifest_path, skip_bad=options.skip_bad).split(split)
        place_labels(manifest.rows, manifest.columns, index.meta.get("label", "cell"), str(manifest.source))
        known = {os.path.normpath(p) for p in index.column("path").tolist()}
        fresh = np.array([os.path.normpath(str(f)) not in known for f in manifest.files])
        if not fresh.all():
            log.warning("%d image(s) are already in the index; skipped", int((~fresh).sum()))
        if not fresh.any():
            return index, 0
        manifest = manifest.subset(np.flatnonzero(fresh))
        geo = CameraGeometry.from_dict(index.meta["geometry"])
        if camera_json(manifest).is_file():
            geo = resolve_geometry(manifest)
        emb, ok = embed_manifest(loaded, manifest, geo, options, desc="embedding new references")
        if not ok.any():
            raise PlacerecError(f"{manifest.source}: no image could be embedded; nothing added")
        index.add(emb[ok], reference_rows(manifest, ok), manifest.columns)
        index.save(index_dir)
    return index, int(ok.sum())


def index_summary(index: PlaceIndex) -> dict[str, object]:
    """What ``placerec index info`` prints."""
    m = index.meta
    labels = place_labels(index.references, index.columns, m.get("label", "cell"), "index (its meta.json label)")
    xy = index.xy()
    s: dict[str, object] = {
        "references": len(index), "dimension": index.dim, "factory": m.get("factory"),
        "model": m.get("model", {}).get("spec"), "digest": str(m.get("model", {}).get("digest"))[:12],
        "input_size": m.get("model", {}).get("config", {}).get("input_size"),
        "label": m.get("label"), "places": len(set(labels.tolist())),
        "created": m.get("created"), "placerec_version": m.get("placerec_version"),
        "geometry": m.get("geometry"),
        "search_params": (m.get("search") or {}).get("search_params", ""),
        "recall_at_10_vs_flat": (m.get("search") or {}).get("recall_at_10_vs_flat", 1.0),
        "backend": (m.get("backend") or {}).get("built_with", "not recorded"),
    }
    if np.isfinite(xy).any():
        s["extent_m"] = {"x": [float(np.nanmin(xy[:, 0])), float(np.nanmax(xy[:, 0]))],
                         "y": [float(np.nanmin(xy[:, 1])), float(np.nanmax(xy[:, 1]))]}
    return s

