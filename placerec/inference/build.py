"""Stage: fill an index directory with reference embeddings (``placerec index build/add``)."""

from __future__ import annotations

import logging
import math
import os
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from placerec.core.engine import session
from placerec.core.errors import OptionError, PlacerecError
from placerec.core.outputs import path_inputs
from placerec.data.camera import camera_json, resolve_geometry
from placerec.data.manifest import Manifest, place_labels, read_manifest, sample_folders
from placerec.data.omni import MAX_SIZE, CameraGeometry
from placerec.index.store import (
    LOCAL_FILE,
    LOCAL_KEY,
    MAX_ROTATIONS,
    ONDISK_KEY,
    STAGE_META,
    PlaceIndex,
    check_out_dir,
    check_writable_index,
    index_lock,
    is_sensor_index,
    meta_fields,
    recorded_label,
    shard_records,
)
from placerec.inference.embed import embed, embed_manifest
from placerec.inference.localizer import usable_rotations
from placerec.inference.options import EmbedOptions, index_options, refs_in_bf16
from placerec.inference.rerank import LOCAL_STAGES, MAX_REFERENCES, SHORTLIST, local_bytes, local_stage, reference_maps
from placerec.models.embedder import LoadedModel, descriptor_text, load_model, load_recorded_model, model_record

log = logging.getLogger(__name__)


def _num(v: object) -> float:
    try:
        return float(v)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return float("nan")


def _stream_factory(options: EmbedOptions, factory: str, n: int, dim: int) -> str | None:
    """The IVF factory ``index build --engine ray`` streams (no vector through this process), or None: where
    it builds an IVF, named or ``auto`` at :func:`~placerec.index.sharded.auto_factory`'s size for one; a flat
    map is small enough to merge, and ``--features`` is the user's store of vectors, read here. A named IVF
    the ``n`` references cannot train is refused now, before the embedding."""
    from placerec.index.sharded import auto_factory
    from placerec.index.store import check_trainable

    resolved = auto_factory(n) if factory == "auto" else factory
    if not options.engine.is_ray or options.features is not None or not resolved.upper().startswith("IVF"):
        return None
    check_trainable(resolved, n, dim)
    return resolved


def _streamed_build(loaded: LoadedModel, manifest: Manifest, geo: CameraGeometry, options: EmbedOptions,
                    factory: str, staging: Path, meta: dict[str, Any], search_params: str | None) -> PlaceIndex:
    """:func:`~placerec.inference.distributed.streamed_index` of the manifest; a failure says where the work
    so far is kept (the same command resumes from it)."""
    from placerec.inference.distributed import streamed_index

    try:
        return streamed_index(loaded, manifest.files, geo, options, factory, staging,
                              lambda ids: reference_rows(manifest, ids), manifest.columns, meta, search_params,
                              where=manifest.where)
    except PlacerecError as e:
        if not staging.is_dir():
            raise
        raise type(e)(f"{e} (the work so far is kept in {staging}: the same command resumes from it; delete it "
                      "to start afresh)") from None
    except KeyboardInterrupt:
        if staging.is_dir():
            log.warning("the work so far is kept in %s: the same command resumes from it", staging)
        raise


def _rerank_blocker(options: EmbedOptions) -> str | None:
    """Why a build with these options writes no local maps, or None."""
    if options.engine.is_ray:
        return "--engine ray writes no local maps (an in-process build does)"
    if options.features is not None:
        return "--features gives vectors, not the images' local maps"
    return None


def rerank_shortlist(loaded: LoadedModel, n: int, requested: int | None, options: EmbedOptions) -> int:
    """The shortlist an index build re-ranks (0: none): ``requested``, else the default where the build can
    write its references' local maps; an explicit request it cannot honour is refused before any work."""
    if requested == 0:
        return 0
    why = _rerank_blocker(options)
    if why is None and local_stage(loaded) is None:
        why = f"{loaded.config.backbone} has no local stage to match (known: {', '.join(LOCAL_STAGES)})"
    elif why is None and requested is None and n > MAX_REFERENCES:
        why = (f"{n} references: their local maps would take {n * local_bytes(loaded) / 1e9:.1f} GB (above "
               f"{MAX_REFERENCES} references it is asked for with --rerank {SHORTLIST})")
    if why is None:
        return requested or SHORTLIST
    if requested is not None:
        raise OptionError(f"--rerank {requested}: {why}; use --rerank 0")
    log.info("no re-ranking: %s", why)
    return 0


def _local_maps(index: PlaceIndex, loaded: LoadedModel, files: list[Path], geo: CameraGeometry,
                options: EmbedOptions, shortlist: int, staging: Path, out_dir: Path) -> None:
    """The references' local maps into ``index`` (and its meta.json record): written into ``staging`` as they
    come (44 KB a reference at 224 px, never all held), then placed in the index by its save."""
    stage = str(local_stage(loaded))
    staging.mkdir(parents=True, exist_ok=True)
    index.local_file = staging / LOCAL_FILE
    try:
        index.local = reference_maps(loaded, files, geo, stage, options, into=index.local_file)
    except BaseException as e:
        import shutil

        shutil.rmtree(staging, ignore_errors=True)  # nothing half-written stays beside the index
        if isinstance(e, OSError) and not e.filename:  # a write into the map: name the index it was for
            raise OSError(e.errno, e.strerror, str(out_dir / LOCAL_FILE)) from None
        raise
    index.meta[LOCAL_KEY] = {"stage": stage, "shortlist": shortlist,
                             "score": "mutual nearest neighbours, summed cosine"}


def reference_rows(manifest: Manifest, keep: np.ndarray) -> list[dict[str, str]]:
    """Manifest rows to store, ``path`` made absolute: where ``keep`` (a mask), or those positions in order."""
    rows = []
    for i in (np.flatnonzero(keep) if keep.dtype == bool else keep):
        r = dict(manifest.rows[i])
        r["path"] = str(manifest.files[i])
        rows.append(r)
    return rows


# Yaw rotations a query is matched at by default: a robot passes a place driving either way (and
# turning), where the references of a mapping run often all face one way. Chosen on a tuning day of the
# built-in warehouse (benchmarks/tuning_days.py, docs/RESULTS.md §13): recall@1 within 1 m 56.2 / 88.8 /
# 94.5 / 96.3% at 1 / 2 / 4 / 8 turns (the test days, reported after: 47.9 / 90.4 / 95.8 / 97.4%), at
# twice the query's embedding cost of 4. (On the old global-pooled descriptor at 64 px, §0, 8 tied 4.)
QUERY_ROTATIONS = 8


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
    photometric: str | None = None,
    split: str | None = None,
    descriptor: str | None = None,
    search_params: str | None = None,
    int8: bool = False,
    rotations: int | None = None,
    rerank: int | None = None,
    overwrite: bool = False,
) -> PlaceIndex:
    """Embed every image of a manifest and write an index directory at ``out_dir`` (a new or empty
    folder, or an earlier index with ``overwrite``).

    Args:
        model: a registry name or a placerec checkpoint.
        label: what queries vote on: ``cell``, ``section`` or ``grid:SIZE`` (metres).
        geometry: camera geometry; default ``camera.json`` beside the manifest, else detected.
        weights: weights for a registry name (``random``, ``imagenet`` or a file).
        input_size: network input side for a registry name (checkpoints carry their own).
        photometric: brightness and contrast treatment of every input for a registry name
            (:mod:`placerec.data.photometric`; default ``model``; checkpoints carry their own).
        descriptor: ``STAGE[:REGIONS]`` for a registry name (:func:`placerec.models.embedder.parse_descriptor`;
            default the backbone's, e.g. ``mb5+mb6:3x3`` for EfficientNet-Lite0; checkpoints carry their own).
        split: only rows of this ``split`` (e.g. ``train``).
        search_params: Faiss search parameters (``nprobe=16``); default: autotuned (see
            :meth:`PlaceIndex.build`).
        int8: quantise the embedder to int8, calibrated on the manifest's own images, and keep it when
            it passes the recall check (:mod:`placerec.inference.quantize`); the int8 model goes into the index.
        rotations: yaw rotations every query is matched at (recorded in meta.json): default
            :data:`QUERY_ROTATIONS` for a camera with yaw symmetry, 1 for a perspective one.
        rerank: candidates of each query re-ranked by local matches (:mod:`placerec.inference.rerank`; its
            references' local maps are written into the index); 0: none. Default
            :data:`~placerec.inference.rerank.SHORTLIST` where the build can (an in-process build of images
            with a backbone that has a local stage, up to :data:`~placerec.inference.rerank.MAX_REFERENCES`
            references), else none, and the log says why.

    Raises:
        PlacerecError: ``out_dir`` exists and is neither a placerec index nor an empty folder
            (it is never replaced then), or any input is bad.
    """
    inputs = [manifest_path, *sample_folders(manifest_path), *path_inputs(model), *path_inputs(weights),
              options.features]
    check_out_dir(out_dir, inputs, overwrite)
    blocker = _rerank_blocker(options) if rerank else None
    if blocker:  # refused before Ray starts
        raise OptionError(f"--rerank {rerank}: {blocker}; use --rerank 0")
    if options.engine.is_ray:
        from placerec.index.sharded import kind

        kind(factory)  # refused before any work
    with session(options.engine):
        return _build(manifest_path, out_dir, model, factory, label, options, geometry, weights, input_size,
                      pooling, photometric, split, search_params, int8, rotations, overwrite, inputs, descriptor,
                      rerank)


def _build(manifest_path: str | Path, out_dir: str | Path, model: str, factory: str, label: str,
           options: EmbedOptions, geometry: CameraGeometry | None, weights: str | None, input_size: int | None,
           pooling: str, photometric: str | None, split: str | None, search_params: str | None, int8: bool,
           rotations: int | None, overwrite: bool, inputs: list[Any], descriptor: str | None = None,
           rerank: int | None = None) -> PlaceIndex:
    if input_size is not None and not 32 <= input_size <= MAX_SIZE:
        raise OptionError(f"--size must lie in [32, {MAX_SIZE}] pixels, got {input_size}")
    if rerank is not None and not 0 <= rerank <= 100:
        raise OptionError(f"--rerank must lie in [0, 100] candidates (0: none), got {rerank}")
    manifest, label = _references(manifest_path, split, label, options.skip_bad)
    loaded = load_model(model, weights=weights, input_size=input_size, pooling=pooling, photometric=photometric,
                        descriptor=descriptor)
    geo = resolve_geometry(manifest, geometry, skip_bad=options.skip_bad)
    if rotations is not None and not 1 <= rotations <= MAX_ROTATIONS:
        raise OptionError(f"--rotations must lie in [1, {MAX_ROTATIONS}] (each is a forward pass per query), "
                          f"got {rotations}")
    rotations = usable_rotations(rotations or (QUERY_ROTATIONS if geo.yaw != "none" else 1), geo)
    shortlist = rerank_shortlist(loaded, len(manifest.files), rerank, options)
    from placerec.inference.backends import choose, onnx_failed

    choice = choose(loaded, options, allow_bf16=options.features is None)
    if not choice.source.startswith("measured"):  # a measurement logs itself
        log.info("backend: %s", choice.describe())
    options, choice, backend_meta, attachments = _precision(loaded, manifest, geo, label, options, choice, int8)
    streamed = _stream_factory(options, factory, len(manifest.files), loaded.embedder.dim)
    if streamed:  # the vectors stay with the actors that embed them (written beside the index)
        emb, ok = np.zeros((0, loaded.embedder.dim), np.float32), np.ones(len(manifest.files), dtype=bool)
    else:
        emb, ok = embed_manifest(loaded, manifest, geo, options, desc="embedding references")
    built_with = "torch (ONNX Runtime failed)" if choice.backend == "onnx" and onnx_failed(loaded) else choice.name
    if attachments:
        built_with = "onnx-int8"
    if not ok.any():
        raise PlacerecError(f"{manifest.source}: no image could be embedded; check the files")
    meta: dict[str, Any] = {"model": model_record(loaded), "geometry": geo.to_dict(), "label": label,
                            "rotations": rotations, "manifest": str(Path(manifest_path).resolve()),
                            "split": split,
                            "backend": {"built_with": built_with, "source": choice.source,
                                        "ms_per_image": choice.ms_per_image, "cosine_to_fp32": choice.cosine,
                                        **backend_meta}}
    staging = Path(out_dir).parent / f".{Path(out_dir).name}.build"
    if streamed:
        index = _streamed_build(loaded, manifest, geo, options, streamed, staging, meta, search_params)
    elif options.engine.is_ray:
        from placerec.inference.distributed import sharded_index

        index = sharded_index(emb[ok], reference_rows(manifest, ok), manifest.columns, factory, meta, search_params,
                              options.engine)
    else:
        index = PlaceIndex.build(emb[ok], reference_rows(manifest, ok), manifest.columns, factory, meta,
                                 search_params)
    index.attachments = attachments
    if shortlist:
        _local_maps(index, loaded, [manifest.files[i] for i in np.flatnonzero(ok)], geo, options, shortlist,
                    staging, Path(out_dir))
    check_out_dir(out_dir, inputs, overwrite)  # again: it may have changed while we embedded
    index.save(out_dir)
    if streamed or shortlist:  # its parts, shards and maps are in the index now (or were only ever a step to it)
        import shutil

        shutil.rmtree(staging, ignore_errors=True)
    log.debug("wrote %s: %d references, dimension %d, %s", out_dir, len(index), index.dim, factory)
    return index


def _references(manifest_path: str | Path, split: str | None, label: str, skip_bad: bool) -> tuple[Manifest, str]:
    """The reference rows (a manifest, or a public benchmark folder's references, each its own place:
    label section) and the label they vote on; a label the rows cannot give fails here, before any work."""
    from placerec.data.layouts import detect_layout, read_layout

    layout = detect_layout(manifest_path)
    if layout:  # a public benchmark's folder: its references, each its own place
        manifest = read_layout(manifest_path).references.split(split)
        if label == "cell":
            label = "section"
            log.info("%s: a %s folder; the index votes on single references (label section)", manifest_path,
                     layout)
    else:
        manifest = read_manifest(manifest_path, skip_bad=skip_bad).split(split)
    try:
        place_labels(manifest.rows, manifest.columns, label, str(manifest.source))  # fail early
    except PlacerecError as e:
        if not Path(manifest_path).is_dir():
            raise
        raise PlacerecError(f"{e}; {manifest_path} is a folder of images without positions: write a manifest "
                            "(path,x,y or path,cell), or give a benchmark folder (VPR-Bench: ref/, query/, "
                            "ground_truth_new.npy; VPR-methods: database/, queries/)") from None
    return manifest, label


def _precision(loaded: LoadedModel, manifest: Manifest, geo: CameraGeometry, label: str, options: EmbedOptions,
               choice: Any, int8: bool) -> tuple[EmbedOptions, Any, dict[str, Any], dict[str, bytes]]:
    """The precision the references are embedded in: bf16 where the backend choice wants it and the recall
    check keeps it, int8 with ``int8`` where its check keeps it (the int8 model then goes into the index).
    Returns the options, the (corrected) backend choice, the checks' records and the index's attachments."""
    attachments: dict[str, bytes] = {}
    int8_report = None
    options, bf16_report = bf16_check(loaded, manifest, geo, label, options, choice) if not int8 else (options, None)
    if bf16_report is not None and not bf16_report["accepted"]:
        few = bf16_report["why_not"] == "too few references"
        why = "too few references to check it" if few else "refused by the check"
        choice = replace(choice, backend=options.backend, bf16=False, source=f"measured, bf16 {why}")
    if int8:
        if options.features is not None:
            raise OptionError("--int8 cannot fill --features (that folder keeps fp32 vectors); drop one of them")
        int8_report, data = int8_embedder(loaded, manifest, geo, label, replace(options, cache_dir=None))
        if data is not None:
            from placerec.inference import quantize

            options = replace(options, backend="onnx-int8", int8=quantize.register(data), cache_dir=None)
            attachments[quantize.INT8_FILE] = data
    checks = {"int8": int8_report, "bf16_check": bf16_report}
    return options, choice, {k: v for k, v in checks.items() if v is not None}, attachments


def int8_embedder(model: LoadedModel, manifest: Manifest, geometry: CameraGeometry, label: str,
                  options: EmbedOptions) -> tuple[dict[str, Any], bytes | None]:
    """Quantise ``model`` to int8 on :data:`~placerec.inference.quantize.CALIBRATION_IMAGES` of the manifest's
    images, embed up to :data:`~placerec.inference.quantize.PROBE_IMAGES` others (whole places, so that recall@1
    can be counted) both ways, time both backends, and judge (:func:`placerec.inference.quantize.check`).

    Returns:
        ``(report, int8 model bytes or None when it is refused)``.
    """
    import time

    import torch

    from placerec.data.omni import load_and_preprocess
    from placerec.inference import quantize
    from placerec.inference.backends import effective_options, run_model

    n = len(manifest.files)
    rng = np.random.default_rng(0)
    calib = np.sort(rng.choice(n, size=min(quantize.CALIBRATION_IMAGES, n // 2), replace=False))  # half at most
    if len(calib) < 2:
        why = f"{n} references are too few to calibrate and check int8"
        log.warning("int8 NOT used (%s); building in fp32", why)
        return {"accepted": False, "why_not": why, "probes": 0, "recall_rows": 0}, None
    labels = place_labels(manifest.rows, manifest.columns, label, str(manifest.source))
    probe = probe_rows(labels, np.setdiff1d(np.arange(n), calib), rng)
    cfg = model.config
    xs = []
    for i in calib:
        try:
            xs.append(load_and_preprocess(manifest.files[i], geometry, cfg.input_size, cfg.mean, cfg.std,
                                          cfg.photometric))
        except PlacerecError as e:
            if options.skip_bad:
                continue  # counted when the references are embedded
            raise PlacerecError(f"{manifest.where(int(i))}: {str(e).split(': ', 1)[-1]}") from None
    if not xs:
        raise PlacerecError(f"{manifest.source}: no calibration image could be read for --int8")
    log.info("int8: calibrating on %d reference images", len(xs))
    t = time.perf_counter()
    data = quantize.quantize(model, np.stack(xs))
    key = quantize.register(data)
    quant_s = time.perf_counter() - t
    fp32_opts = effective_options(model, replace(options, features=None))
    report = compare_on_probes(model, manifest, geometry, probe, labels, fp32_opts,
                               replace(options, backend="onnx-int8", int8=key, features=None), "int8")
    x = torch.from_numpy(np.stack(xs[:8]))
    ms = {}
    for name, opt in (("int8", replace(options, backend="onnx-int8", int8=key)), ("fp32", fp32_opts)):
        run_model(model, x, opt)
        ts = []
        for _ in range(3):
            t = time.perf_counter()
            run_model(model, x, opt)
            ts.append(time.perf_counter() - t)
        ms[name] = 1000 * min(ts) / len(x)
    fp32_name = "torch-bf16" if fp32_opts.bf16 else fp32_opts.backend
    report.update({"calibration_images": len(xs), "quantise_s": quant_s, "ms_per_image_int8": ms["int8"],
                   "ms_per_image_default": ms["fp32"], "default_backend": fp32_name})
    recall = (f", recall@1 {100 * report['recall_at_1_int8']:.1f}% vs {100 * report['recall_at_1_fp32']:.1f}% "
              f"over {report['recall_rows']} probes") if report.get("recall_rows") else ", no recall counted"
    summary = (f"int8: {ms['int8']:.2f} ms/image vs {fp32_name} {ms['fp32']:.2f}; cosine to fp32 >= "
               f"{report['cosine_min']:.4f} (mean {report['cosine_mean']:.4f}){recall}")
    if report["accepted"]:
        log.info("%s: int8 kept", summary)
        return report, data
    log.warning("%s: int8 NOT used (%s); building with %s", summary, report["why_not"], fp32_name)
    return report, None


def probe_rows(labels: np.ndarray, candidates: np.ndarray, rng: np.random.Generator) -> list[int]:
    """Up to :data:`~placerec.inference.quantize.PROBE_IMAGES` of ``candidates``: whole places seen at least
    twice first (so that recall@1 can be counted), then any."""
    from placerec.inference import quantize

    groups: dict[str, list[int]] = {}
    for i in candidates:
        groups.setdefault(str(labels[i]), []).append(int(i))
    probe: list[int] = []
    for g in rng.permutation(sorted(groups)):
        if len(groups[g]) >= 2 and len(probe) < quantize.PROBE_IMAGES:
            probe += groups[g][: quantize.PROBE_IMAGES - len(probe)]
    if len(probe) < quantize.PROBE_IMAGES:  # too few repeated places: fill with the others
        taken = set(probe)
        probe += [int(i) for i in candidates if int(i) not in taken][: quantize.PROBE_IMAGES - len(probe)]
    return probe


def compare_on_probes(model: LoadedModel, manifest: Manifest, geometry: CameraGeometry, probe: list[int],
                      labels: np.ndarray, ref: EmbedOptions, new: EmbedOptions, what: str) -> dict[str, Any]:
    """Embed the probe rows with ``ref`` (fp32) and ``new`` and judge ``new``
    (:func:`placerec.inference.quantize.check`: cosine, recall@1 by place or, for places seen once, by position)."""
    from placerec.inference import quantize

    files = [manifest.files[i] for i in probe]
    where = lambda j: manifest.where(probe[j])  # noqa: E731
    a = embed(model, files, geometry, replace(ref, cache_dir=None), where=where, desc=f"{what} check: fp32")
    b = embed(model, files, geometry, replace(new, cache_dir=None), where=where, desc=f"{what} check")
    va, oka, vb, okb = a.vectors, a.ok, b.vectors, b.ok
    keep = oka & okb
    if keep.sum() < 2:
        raise PlacerecError(f"{manifest.source}: fewer than 2 probe images could be embedded for the {what} check")
    probe_labels = labels[np.array(probe)][keep]
    if len(set(probe_labels.tolist())) == len(probe_labels):  # every place seen once: neighbourhoods instead
        xy = np.array([[_num(manifest.rows[i].get("x")), _num(manifest.rows[i].get("y"))] for i in probe])[keep]
        probe_labels = quantize.position_labels(xy)
    return quantize.check(va[keep], vb[keep], probe_labels)


def bf16_check(model: LoadedModel, manifest: Manifest, geometry: CameraGeometry, label: str,
               options: EmbedOptions, choice: Any) -> tuple[EmbedOptions, dict[str, Any] | None]:
    """Where ``auto`` chose bf16 and the map is large enough (2 x MIN_PROBES references), check bf16 on
    probe references as int8 is checked (recall@1 within 0.5 points of fp32); if it fails, build with the
    fastest fp32 backend instead. Returns the options to build with and the check's report."""
    from placerec.inference import quantize

    if not (options.backend == "auto" and choice.bf16):
        return options, None
    fp32 = min((n for n in choice.ms_per_image if not n.endswith("-bf16")), key=lambda n: choice.ms_per_image[n],
               default="torch")
    if len(manifest.files) < 2 * quantize.MIN_PROBES:  # too few to check: bf16's small shifts would go unseen
        log.info("bf16 not used: %d references are too few to check it on (at least %d); building with %s",
                 len(manifest.files), 2 * quantize.MIN_PROBES, fp32)
        return replace(options, backend=fp32, bf16=False), {"accepted": False, "why_not": "too few references"}
    labels = place_labels(manifest.rows, manifest.columns, label, str(manifest.source))
    probe = probe_rows(labels, np.arange(len(manifest.files)), np.random.default_rng(0))
    ref = replace(options, backend="torch", bf16=False, features=None)
    rep = compare_on_probes(model, manifest, geometry, probe, labels, ref,
                            replace(options, backend="torch", bf16=True, features=None), "bf16")
    rep["recall_at_1_bf16"] = rep.pop("recall_at_1_int8", None)
    if rep["accepted"]:
        log.info("bf16 check: recall@1 %.1f%% vs fp32 %.1f%% over %d probes: bf16 kept",
                 100 * rep["recall_at_1_bf16"], 100 * rep["recall_at_1_fp32"], rep["recall_rows"])
        return options, rep
    log.warning("bf16 NOT used (%s); building with %s", rep["why_not"], fp32)
    return replace(options, backend=fp32, bf16=False), rep


def add_to_index(index_dir: str | Path, manifest_path: str | Path, options: EmbedOptions = EmbedOptions(),
                 split: str | None = None) -> tuple[PlaceIndex, int]:
    """Embed a manifest with the index's own embedder and append it; old references are kept as
    they are (not re-embedded). Returns the index and the number of references added.

    Holds the index's writers' lock from reading the index to writing it back, so concurrent adds
    are serialised and none is lost (``placerec.index`` module docstring).
    """
    from placerec.core.outputs import json_object

    if (json_object(Path(index_dir) / "meta.json") or {}).get(ONDISK_KEY):  # before Ray and any embedding
        raise PlacerecError(f"{index_dir}: a streamed build (its inverted lists on disk, --engine ray with an "
                            "IVF) takes no new references; rebuild it from one manifest of the old and new "
                            "rows (the two CSVs' rows under one header)")
    with index_lock(index_dir), session(options.engine):
        index = PlaceIndex.load(index_dir, require=STAGE_META)
        check_writable_index(Path(index_dir))
        if shard_records(index.meta):
            from placerec.index.sharded import check_shards

            check_shards(Path(index_dir), shard_records(index.meta))
        with meta_fields(index_dir):  # a damaged field names meta.json, as query does
            loaded = load_recorded_model(index.meta["model"], str(index_dir))
            geo = CameraGeometry.from_dict(index.meta["geometry"])
        manifest = read_manifest(manifest_path, skip_bad=options.skip_bad).split(split)
        place_labels(manifest.rows, manifest.columns, recorded_label(index.meta, index_dir), str(manifest.source))
        fresh = new_rows(index, manifest, "image")
        if fresh is None:
            return index, 0
        manifest = fresh
        if camera_json(manifest).is_file():
            geo = resolve_geometry(manifest)
        options = index_options(index, options, str(index_dir))
        if options.backend == "auto" and not options.bf16:  # the new references in the old ones' precision
            from placerec.inference.backends import effective_options

            options = effective_options(loaded, options, allow_bf16=refs_in_bf16(index))
        emb, ok = embed_manifest(loaded, manifest, geo, options, desc="embedding new references")
        if not ok.any():
            raise PlacerecError(f"{manifest.source}: no image could be embedded; nothing added")
        first_id = len(index)
        local, staging = None, Path(index_dir).parent / f".{Path(index_dir).name}.add"
        if index.local is not None:  # the new references' local maps too, with the index's own stage
            with meta_fields(index_dir):
                stage = str(index.meta[LOCAL_KEY]["stage"])
            local = reference_maps(loaded, [manifest.files[i] for i in np.flatnonzero(ok)], geo, stage, options)
            staging.mkdir(parents=True, exist_ok=True)  # the old and new maps joined on disk, not in memory
        try:
            index.add(emb[ok], reference_rows(manifest, ok), manifest.columns, local,
                      local_into=staging / LOCAL_FILE if local is not None else None)
            if shard_records(index.meta):  # built in shards: the new references are one more
                from placerec.inference.distributed import add_shard

                add_shard(index, emb[ok], first_id)
            index.save(index_dir)
        except OSError as e:
            if not e.filename:  # a write into the joined maps: name the index it was for
                raise OSError(e.errno, e.strerror, str(Path(index_dir) / LOCAL_FILE)) from None
            raise
        finally:
            if local is not None:
                import shutil

                shutil.rmtree(staging, ignore_errors=True)  # linked into the index, or nothing to keep
    return index, int(ok.sum())


def new_rows(index: PlaceIndex, manifest: Manifest, what: str) -> Manifest | None:
    """The rows of ``manifest`` whose ``path`` is not in ``index`` yet (a warning counts the others);
    None when there are none."""
    known = {os.path.normpath(p) for p in index.column("path").tolist()}
    fresh = np.array([os.path.normpath(str(f)) not in known for f in manifest.files])
    if not fresh.all():
        log.warning("%d %s(s) are already in the index; skipped", int((~fresh).sum()), what)
    return manifest.subset(np.flatnonzero(fresh)) if fresh.any() else None


def index_summary(index: PlaceIndex, directory: str | Path) -> dict[str, object]:
    """What ``placerec index info`` prints of the index loaded from ``directory``."""
    m = index.meta
    labels = place_labels(index.references, index.columns, recorded_label(m, directory), "index (its meta.json label)")
    xy = index.xy()
    if is_sensor_index(m):
        sm = m["sensor_model"]
        s: dict[str, object] = {"references": len(index), "dimension": index.dim, "factory": m.get("factory"),
                                "sensors": "+".join(sm.get("sensors", [])), "digest": str(sm.get("sha256"))[:12],
                                "label": m.get("label"), "places": len(set(labels.tolist())),
                                "created": m.get("created"), "placerec_version": m.get("placerec_version"),
                                "search_params": (m.get("search") or {}).get("search_params", "")}
        return {**s, **_extent(xy)}
    s = {
        "references": len(index), "dimension": index.dim, "factory": m.get("factory"),
        "model": m.get("model", {}).get("spec"), "digest": str(m.get("model", {}).get("digest"))[:12],
        "input_size": m.get("model", {}).get("config", {}).get("input_size"),
        "pooling": m.get("model", {}).get("config", {}).get("pooling"),
        "descriptor": descriptor_text(m.get("model", {}).get("config", {})),
        "photometric": m.get("model", {}).get("config", {}).get("photometric", "model"),
        "projection": _projection(m.get("model", {}).get("config", {})),
        "label": m.get("label"), "places": len(set(labels.tolist())),
        "created": m.get("created"), "placerec_version": m.get("placerec_version"),
        "geometry": m.get("geometry"),
        "yaw": CameraGeometry.from_dict(m["geometry"]).yaw if isinstance(m.get("geometry"), dict) else None,
        "rotations": m.get("rotations", 1),  # yaw search of every query (1 for indexes built before it)
        "rerank": (f"first {m['rerank'].get('shortlist')} by local matches of {m['rerank'].get('stage')}"
                   if isinstance(m.get("rerank"), dict) else "none"),
        "search_params": (m.get("search") or {}).get("search_params", ""),
        "recall_at_10_vs_flat": (m.get("search") or {}).get("recall_at_10_vs_flat", 1.0),
        "backend": (m.get("backend") or {}).get("built_with", "not recorded"),
        "engine": _engine_text(m),
    }
    q = (m.get("backend") or {}).get("int8")
    if q:
        s["int8"] = _int8_text(q)
    return {**s, **_extent(xy)}


def _engine_text(m: dict[str, Any]) -> str:
    """``local`` or ``ray, N shards`` (an index built in shards keeps them for serve --engine ray)."""
    name = str((m.get("engine") or {}).get("name", "local"))
    shards = shard_records(m)
    text = f"{name}, {len(shards)} shard(s)" if shards else name
    return text + (f", inverted lists on disk ({m[ONDISK_KEY]})" if m.get(ONDISK_KEY) else "")


def _int8_text(q: dict[str, Any]) -> str:
    """The int8 check of an index as one line, naming only what was measured (a fallback to fp32 before
    the check ran has no cosine or timings, and prints none)."""
    num = lambda k: isinstance(q.get(k), (int, float)) and math.isfinite(q[k])  # noqa: E731
    parts = []
    if num("cosine_min"):
        parts.append(f"cosine to fp32 >= {q['cosine_min']:.4f}")
    if q.get("recall_rows") and num("recall_at_1_int8") and num("recall_at_1_fp32"):
        parts.append(f"recall@1 {100 * q['recall_at_1_int8']:.1f}% vs fp32 {100 * q['recall_at_1_fp32']:.1f}% "
                     f"({q['recall_rows']} probes)")
    if num("ms_per_image_int8") and num("ms_per_image_default"):
        parts.append(f"{q['ms_per_image_int8']:.2f} vs {q.get('default_backend')} {q['ms_per_image_default']:.2f} "
                     "ms/image")
    head = "kept" if q.get("accepted") else f"not used ({q.get('why_not') or 'no reason recorded'})"
    return head + (": " + ", ".join(parts) if parts else "")


def _projection(cfg: dict[str, Any]) -> str:
    """How the pooled descriptor is projected: none, learnt, or a whitening (``placerec adapt``)."""
    if not cfg.get("proj_dim"):
        return "none"
    return f"{'whitening (placerec adapt)' if cfg.get('prenorm') else 'linear'}, {cfg['proj_dim']} dimensions"


def _extent(xy: np.ndarray) -> dict[str, object]:
    if not np.isfinite(xy).any():
        return {}
    return {"extent_m": {"x": [float(np.nanmin(xy[:, 0])), float(np.nanmax(xy[:, 0]))],
                         "y": [float(np.nanmin(xy[:, 1])), float(np.nanmax(xy[:, 1]))]}}
