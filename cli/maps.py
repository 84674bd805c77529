"""``placerec index build|add|info``: index directories of reference embeddings."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer
import typer.core

from placerec.cli.common import (
    Backend,
    Batch,
    Bf16,
    EngineOpt,
    Features,
    Geometry,
    GpusPerWorker,
    NoCache,
    Quiet,
    RayAddress,
    SearchParams,
    SkipBad,
    Split,
    Workers,
    embed_options,
    index_app,
    parse_geometry,
    setup,
    user_errors,
)
from placerec.core.errors import OptionError
from placerec.core.io import dumps


@index_app.command("build")
@user_errors
def index_build(
    manifest: Annotated[Path, typer.Argument(help="Manifest CSV of reference images, or a benchmark folder: "
                                             "VPR-Bench (ref/, query/, ground_truth_new.npy) or VPR-methods "
                                             "(database/, queries/ of @east@north@...@.jpg): its references, "
                                             "each its own place (label section).")],
    out: Annotated[Path, typer.Option("--out", help="Index directory to write: a new or empty folder, or an earlier "
                                      "index with --overwrite.")],
    overwrite: Annotated[bool, typer.Option(help="Replace the earlier index in --out.")] = False,
    model: Annotated[Optional[str], typer.Option(
        help="resnet18, efficientnet_lite0 or a placerec checkpoint (default: the model of --features, else "
             "efficientnet_lite0).")] = None,
    factory: Annotated[str, typer.Option(
        help="Faiss index factory string: Flat (exact), SQbf16 (exact over bf16 vectors: half the memory, "
             "faster on CPUs with bf16 units), HNSW32, IVF1024,Flat, PCA256,Flat (a PCA learnt from the "
             "references: a compact map), ... or auto (Flat below 100k references, else HNSW32; IVF with "
             "--engine ray).")
    ] = "Flat",
    label: Annotated[str, typer.Option(help="What queries vote on: cell, section or grid:SIZE (m).")] = "cell",
    weights: Annotated[Optional[str], typer.Option(
        help="For a model name: random, imagenet or a state-dict file (torchvision names).")] = None,
    size: Annotated[Optional[int], typer.Option(help="Network input side in pixels (model names only).")
                    ] = None,
    pooling: Annotated[Optional[str], typer.Option(help="How each region is pooled, gem or avg (model names only; "
                                                   "default gem). placerec evaluate --compare pooling=avg,gem "
                                                   "measures both.")
                       ] = None,
    descriptor: Annotated[Optional[str], typer.Option(
        help="What the descriptor reads and keeps (model names only): STAGE[+STAGE]:REGIONS, backbone stages (last, "
             "or mb1..mb7 of efficientnet_lite0, layer1..layer4 of resnet18) each pooled globally or over an RxC "
             "grid of regions; default mb5+mb6:3x3 (efficientnet_lite0), layer3+layer4:3x3 (resnet18); global: the "
             "last stage pooled globally (the default until December 2026). placerec evaluate --compare "
             "'descriptor=mb5+mb6:3x3,global' measures both."
    )] = None,
    photometric: Annotated[Optional[str], typer.Option(
        help="Brightness and contrast of every input (model names only; kept in meta.json, applied to every "
             "query): tone steps clahe, gamma, then one of model (the default: the backbone's own mean/std), "
             "standardise (each image to zero mean and unit variance per channel), imagenet, joined by '+', e.g. "
             "clahe+imagenet. placerec evaluate --compare 'photometric=model,standardise' measures them.")] = None,
    search_params: SearchParams = None,
    geometry: Geometry = None, split: Split = None,
    workers: Workers = 2, batch: Batch = 32, bf16: Bf16 = False, no_cache: NoCache = False,
    skip_bad: SkipBad = False, backend: Backend = "auto", features: Features = None, quiet: Quiet = False,
    engine: EngineOpt = "local", ray_address: RayAddress = None, gpus_per_worker: GpusPerWorker = 0.0,
    int8: Annotated[bool, typer.Option(
        "--int8", help="Quantise the embedder to int8, calibrated on 64 of MANIFEST's images; kept (inside the "
                       "index) only if recall@1 on 512 other references stays within 0.5 points of fp32.")] = False,
    rotations: Annotated[Optional[int], typer.Option(
        min=1, max=36, help="Yaw rotations each query is matched at (kept in meta.json): default 8 (45 degree "
                            "turns, chosen on a tuning day: a robot passes a place driving either way), 1 for a "
                            "camera that does not turn "
                            "(yaw none: perspective, a frame lens taken to look forward; camera.json's yaw "
                            "overrides it).")] = None,
    rerank: Annotated[Optional[int], typer.Option(
        min=0, max=100, help="Candidates of each query re-ranked by local matches (mutual nearest neighbours of "
                             "mid-level features; their maps are kept in the index, 44 KB a reference): default "
                             "10 up to 100k references, 0: none (docs/RESULTS.md §11).")] = None,
) -> None:
    """Embed every image of MANIFEST and write an index directory (--factory auto: Flat below 100k
    references, HNSW32 above; with --engine ray an IVF of about 4 sqrt(N) lists above, since graph indexes
    cannot be merged from shards, and an IVF under Ray is built without any vector passing through this
    process: docs/toolbox.md). Approximate indexes get their search parameter tuned to 95% recall@10
    against exact search (printed, and kept in meta.json). --out must be a new or empty folder, or an
    earlier index replaced with --overwrite: any other folder is refused, never replaced."""
    setup(quiet)
    from placerec.apps.targets import build_references

    for flag, v in (("pooling", pooling), ("descriptor", descriptor), ("photometric", photometric)):
        if v is not None and model is not None and model not in ("resnet18", "efficientnet_lite0") \
                and Path(model).exists():
            raise OptionError(f"--{flag} applies to a model name; {model} is a checkpoint with its own {flag}")
    embedder: dict = {"model": model}
    if model is None and features is not None:  # the embedder the features were made with
        from placerec.inference.features import embedder_of

        embedder = embedder_of(features)
    given = {"weights": weights, "input_size": size, "pooling": pooling, "photometric": photometric,
             "descriptor": descriptor}
    embedder.update({n: v for n, v in given.items() if v is not None})
    idx = build_references(manifest, out, **embedder, factory=factory, label=label,
                           options=embed_options(workers, batch, bf16, no_cache, skip_bad, backend, features,
                                                 engine, ray_address, gpus_per_worker),
                           geometry=parse_geometry(geometry), split=split, search_params=search_params, int8=int8,
                           rotations=rotations, rerank=rerank, overwrite=overwrite)
    if "sensor_model" in idx.meta:
        typer.echo(f"{out}: {len(idx)} references, dimension {idx.dim}, factory {idx.meta['factory']}, label {label}, "
                   f"embeddings of {'+'.join(idx.meta['sensor_model']['sensors'])} ({model}, kept in the index)")
        return
    search = idx.meta.get("search") or {}
    tuned = (f", search {search['search_params'] or 'exact'} (recall@10 vs exact "
             f"{search['recall_at_10_vs_flat']:.3f})") if idx.meta['factory'] not in ("Flat", "IDMap,Flat") else ""
    typer.echo(f"{out}: {len(idx)} references, dimension {idx.dim}, factory {idx.meta['factory']}, "
               f"label {idx.meta['label']}{tuned}, embedder {idx.meta['backend']['built_with']}, "
               f"queries matched at {idx.meta['rotations']} rotation(s)"
               + (f", first {idx.meta['rerank']['shortlist']} re-ranked by local matches" if idx.meta.get("rerank")
                  else ""))


@index_app.command("add")
@user_errors
def index_add(
    index_dir: Annotated[Path, typer.Argument(help="Existing index directory.")],
    manifest: Annotated[Path, typer.Argument(help="Manifest CSV of new reference images.")],
    split: Split = None,
    workers: Workers = 2, batch: Batch = 32, bf16: Bf16 = False, no_cache: NoCache = False,
    skip_bad: SkipBad = False, features: Features = None, quiet: Quiet = False,
    engine: EngineOpt = "local", ray_address: RayAddress = None, gpus_per_worker: GpusPerWorker = 0.0,
) -> None:
    """Add the images of MANIFEST to INDEX_DIR with the index's own embedder. Concurrent adds to one
    index wait for each other (a lock file beside it); readers always see a whole index."""
    setup(quiet)
    from placerec.apps.targets import add_references

    idx, n = add_references(index_dir, manifest,
                            embed_options(workers, batch, bf16, no_cache, skip_bad, features=features,
                                          engine=engine, ray_address=ray_address, gpus_per_worker=gpus_per_worker),
                            split)
    typer.echo(f"{index_dir}: added {n}, now {len(idx)} references")


@index_app.command("info")
@user_errors
def index_info(
    index_dir: Annotated[Path, typer.Argument(help="Index directory.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Describe an index directory."""
    setup(True)
    from placerec.index.store import PlaceIndex
    from placerec.inference.build import index_summary

    s = index_summary(PlaceIndex.load(index_dir), index_dir)
    if as_json:
        typer.echo(dumps(s, indent=2))
        return
    for k, v in s.items():
        typer.echo(f"{k:18s} {json.dumps(v) if isinstance(v, dict) else v}")
