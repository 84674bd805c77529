"""placerec: localise a robot from one omnidirectional image.

Each command parses its options and calls one library function; no torch or Faiss code
lives here. User errors are printed as one line on stderr with exit status 1.
"""

from __future__ import annotations

import functools
import json
import logging
import sys
from collections.abc import Callable
from enum import Enum
from pathlib import Path
from typing import Annotated, Any, Optional

import typer
import typer.core

try:  # typer >= 0.2x carries its own copy of click
    from typer._click import exceptions as click_errors
    from typer._click.globals import get_current_context
except ImportError:  # pragma: no cover - older typer on click
    import click.exceptions as click_errors  # type: ignore[no-redef]
    from click import get_current_context  # type: ignore[no-redef]

from placerec.core import progress
from placerec.core.errors import OptionError, PlacerecError, one_line, os_error_line
from placerec.core.io import dumps


def _app(**kw: Any) -> typer.Typer:
    """A Typer app with click's plain help layout: rich's panels squeeze the help of commands with
    many options into narrow columns at 80 columns."""
    return typer.Typer(rich_markup_mode=None, **kw)


app = _app(help=__doc__.split("\n")[0], no_args_is_help=True, add_completion=False,
                  pretty_exceptions_enable=False)
index_app = _app(help="Build, extend and inspect index directories.", no_args_is_help=True)
synth_app = _app(help="The built-in synthetic omnidirectional warehouse.", no_args_is_help=True)


class DefaultCommandGroup(typer.core.TyperGroup):
    """A group whose arguments run its ``run`` command unless they name another subcommand."""

    def parse_args(self, ctx, args):  # type: ignore[no-untyped-def]
        if not args or args[0] not in self.commands:
            # ``pretrain --help`` shows the training options (which name preview); no arguments is a
            # missing argument (exit 2), as for every other command
            args = ["run", *args]
        return super().parse_args(ctx, args)


pretrain_app = _app(
    cls=DefaultCommandGroup,
    help="Self-supervised radial-patch pretraining: placerec pretrain UNLABELLED --out CKPT, "
         "or placerec pretrain preview IMAGE.")
embed_app = _app(
    cls=DefaultCommandGroup,
    help="Embeddings as a file: placerec embed MANIFEST --model M --out FEATURES (new images appended), "
         "or placerec embed info FEATURES.")
app.add_typer(pretrain_app, name="pretrain")
app.add_typer(embed_app, name="embed")
app.add_typer(index_app, name="index")
app.add_typer(synth_app, name="synth")
odometry_app = _app(help="LiDAR odometry: a CNN on consecutive range images, ICP beside it.",
                           no_args_is_help=True)
app.add_typer(odometry_app, name="odometry")

log = logging.getLogger("placerec")

Quiet = Annotated[bool, typer.Option("--quiet", "-q", help="No progress bars or info messages.")]
Overwrite = Annotated[bool, typer.Option(help="Replace an existing --out file (never an input of the command).")]
OverwriteRun = Annotated[bool, typer.Option(help="Start afresh over the earlier run in --out (default: refused, "
                                            "so a re-run does not replace a trained model unasked; --resume "
                                            "continues it).")]
Step = Annotated[Optional[int], typer.Option(
    help="Epochs between x0.1 learning-rate decays (default: none, constant; the seed decayed every 20 of "
         "its 100 epochs, longer than a CPU-sized run; --preset full sets 20).")]
PresetOpt = Annotated[str, typer.Option(
    "--preset", help="Budget from placerec.training.presets: cpu (default), demo or full (the published settings); "
                     "explicit options override it.")]
Workers = Annotated[int, typer.Option(help="Image-decoding worker processes (0: in the main process).")]
Batch = Annotated[int, typer.Option("--batch", help="Images per forward pass.")]
Bf16 = Annotated[bool, typer.Option("--bf16/--fp32", help="--bf16 forces bf16 autocast. Without it, --backend "
                                    "auto still picks bf16 where it measured fastest with the same vectors; "
                                    "--backend onnx or torch keeps fp32.")]
TrainBf16 = Annotated[bool, typer.Option("--bf16/--fp32", help="bf16 autocast in training's forward passes (an "
                                         "explicit choice: faster only on CPUs with AVX-512 BF16 or AMX; warned "
                                         "about elsewhere).")]
Backend = Annotated[str, typer.Option(help="Inference backend: auto (the fastest of ONNX Runtime, torch fp32 and torch "
                                           "bf16 measured on this machine: placerec bench), onnx or torch.")]
NoCache = Annotated[bool, typer.Option("--no-cache", help="Do not read or write the embedding cache.")]
Features = Annotated[Optional[Path], typer.Option(
    help="Embeddings folder (placerec embed): reuse its vectors of unchanged images, embed and append the "
         "rest (it must be this embedder's; used instead of the cache).")]
SkipBad = Annotated[bool, typer.Option("--skip-bad", help="Warn about and skip bad rows/images.")]
K = Annotated[int, typer.Option("--k", min=1, help="Neighbours that vote.")]
UseSensors = Annotated[Optional[str], typer.Option(
    "--sensors", help="Sensor models and indexes: answer from only these of the model's sensors (comma list; "
                      "the others count as missing).")]
SearchParams = Annotated[Optional[str], typer.Option(
    help="Faiss search parameters of an approximate index, e.g. nprobe=32 or efSearch=256 (default: the "
         "index's tuned value).")]
Split = Annotated[Optional[str], typer.Option(help="Only manifest rows with this split (e.g. train, test).")]
Geometry = Annotated[Optional[str], typer.Option(
    help="Camera model and geometry: circle, catadioptric, frame, equirect or perspective (the circle detected), "
         "cx,cy,r_outer[,r_inner] in pixels, or MODEL:cx,cy,r_outer (default: camera.json beside the manifest, "
         "else detected, with the reason logged).")]
QueryGeometry = Annotated[Optional[str], typer.Option(
    "--geometry", help="Camera model and geometry of the query images: a model (circle, catadioptric, frame, "
                       "equirect, perspective), cx,cy,r_outer[,r_inner] in pixels or MODEL:cx,cy,r (default: "
                       "evaluate: camera.json beside the query manifest; then the geometry the index or "
                       "checkpoint recorded).")]


def user_errors(fn: Callable[..., None]) -> Callable[..., None]:
    """Turn a :class:`PlacerecError` into one line on stderr and exit status 1."""

    @functools.wraps(fn)
    def wrapper(*args: object, **kwargs: object) -> None:
        try:
            fn(*args, **kwargs)
        except PlacerecError as e:
            typer.echo(f"error: {one_line(str(e))}", err=True)
            raise typer.Exit(2 if isinstance(e, OptionError) else 1) from None
        except BrokenPipeError:  # the reader went away (| head): not an error of ours
            _quiet_stdout()
            raise typer.Exit(0) from None
        except OSError as e:
            typer.echo(f"error: {os_error_line(e)}", err=True)
            raise typer.Exit(1) from None

    return wrapper


class _StderrHandler(logging.StreamHandler):  # type: ignore[type-arg]
    """Writes to whatever ``sys.stderr`` is now (tests and wrappers replace it)."""

    @property  # type: ignore[override]
    def stream(self):  # type: ignore[no-untyped-def]
        return sys.stderr

    @stream.setter
    def stream(self, _value) -> None:  # type: ignore[no-untyped-def]
        pass


def _setup(quiet: bool) -> None:
    """Progress bars and the placerec logger's level for this command; put back as they were when the
    command ends (a command run in-process, by a test or a wrapper, must not silence what runs next)."""
    root = logging.getLogger("placerec")
    ctx = get_current_context(silent=True)
    if ctx is not None:
        level, bars = root.level, progress.forced()

        def restore() -> None:
            root.setLevel(level)
            progress.set_enabled(bars)

        ctx.find_root().call_on_close(restore)
    progress.set_enabled(False if quiet else None)
    if not root.handlers:
        h = _StderrHandler()
        h.setFormatter(logging.Formatter("%(levelname)s: %(message)s"))
        root.addHandler(h)
    root.setLevel(logging.WARNING if quiet else logging.INFO)


def _options(workers: int, batch: int, bf16: bool, no_cache: bool, skip_bad: bool,  # type: ignore[no-untyped-def]
             backend: str = "auto", features: Path | None = None):
    from placerec.inference.features import default_cache_dir
    from placerec.inference.options import EmbedOptions

    # EmbedOptions validates every field, --backend included
    return EmbedOptions(batch_size=batch, workers=workers, bf16=bf16,
                        cache_dir=None if no_cache else default_cache_dir(), skip_bad=skip_bad, backend=backend,
                        features=features)


def _geometry(spec: str | None):  # type: ignore[no-untyped-def]
    from placerec.data.omni import CameraGeometry

    return CameraGeometry.parse(spec) if spec else None


def _echo_table(rows: list[list[str]], header: list[str]) -> None:
    widths = [max(len(str(x)) for x in col) for col in zip(header, *rows)]
    typer.echo("  ".join(h.ljust(w) for h, w in zip(header, widths)))
    for r in rows:
        typer.echo("  ".join(str(x).ljust(w) for x, w in zip(r, widths)))


# --------------------------------------------------------------------------- index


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
             "faster on CPUs with bf16 units), HNSW32, IVF1024,Flat, ... or auto.")] = "Flat",
    label: Annotated[str, typer.Option(help="What queries vote on: cell, section or grid:SIZE (m).")] = "cell",
    weights: Annotated[Optional[str], typer.Option(
        help="For a model name: random, imagenet or a state-dict file (torchvision names).")] = None,
    size: Annotated[Optional[int], typer.Option(help="Network input side in pixels (model names only).")
                    ] = None,
    pooling: Annotated[Optional[str], typer.Option(help="Global pooling, gem or avg (model names only; default gem). "
                                                   "placerec evaluate --compare pooling=avg,gem measures both.")
                       ] = None,
    search_params: SearchParams = None,
    geometry: Geometry = None, split: Split = None,
    workers: Workers = 2, batch: Batch = 32, bf16: Bf16 = False, no_cache: NoCache = False,
    skip_bad: SkipBad = False, backend: Backend = "auto", features: Features = None, quiet: Quiet = False,
    int8: Annotated[bool, typer.Option(
        "--int8", help="Quantise the embedder to int8, calibrated on 64 of MANIFEST's images; kept (inside the "
                       "index) only if recall@1 on 512 other references stays within 0.5 points of fp32.")] = False,
    rotations: Annotated[Optional[int], typer.Option(
        min=1, max=36, help="Yaw rotations each query is matched at (kept in meta.json): default 4 (quarter "
                            "turns: a robot passes a place driving either way), 1 for a perspective camera.")] = None,
) -> None:
    """Embed every image of MANIFEST and write an index directory (--factory auto: Flat below 100k
    references, HNSW32 above). Approximate indexes get their search parameter tuned to 95% recall@10
    against exact search (printed, and kept in meta.json). --out must be a new or empty folder, or an
    earlier index replaced with --overwrite: any other folder is refused, never replaced."""
    _setup(quiet)
    from placerec.apps.targets import build_references

    if pooling is not None and model is not None and model not in ("resnet18", "efficientnet_lite0") \
            and Path(model).exists():
        raise OptionError(f"--pooling applies to a model name; {model} is a checkpoint with its own pooling")
    embedder: dict = {"model": model}
    if model is None and features is not None:  # the embedder the features were made with
        from placerec.inference.features import embedder_of

        embedder = embedder_of(features)
    given = {"weights": weights, "input_size": size, "pooling": pooling}
    embedder.update({n: v for n, v in given.items() if v is not None})
    idx = build_references(manifest, out, **embedder, factory=factory, label=label,
                           options=_options(workers, batch, bf16, no_cache, skip_bad, backend, features),
                           geometry=_geometry(geometry), split=split, search_params=search_params, int8=int8,
                           rotations=rotations, overwrite=overwrite)
    if "sensor_model" in idx.meta:
        typer.echo(f"{out}: {len(idx)} references, dimension {idx.dim}, factory {idx.meta['factory']}, label {label}, "
                   f"embeddings of {'+'.join(idx.meta['sensor_model']['sensors'])} ({model}, kept in the index)")
        return
    search = idx.meta.get("search") or {}
    tuned = (f", search {search['search_params'] or 'exact'} (recall@10 vs exact "
             f"{search['recall_at_10_vs_flat']:.3f})") if idx.meta['factory'] not in ("Flat", "IDMap,Flat") else ""
    typer.echo(f"{out}: {len(idx)} references, dimension {idx.dim}, factory {idx.meta['factory']}, "
               f"label {idx.meta['label']}{tuned}, embedder {idx.meta['backend']['built_with']}, "
               f"queries matched at {idx.meta['rotations']} rotation(s)")


@index_app.command("add")
@user_errors
def index_add(
    index_dir: Annotated[Path, typer.Argument(help="Existing index directory.")],
    manifest: Annotated[Path, typer.Argument(help="Manifest CSV of new reference images.")],
    split: Split = None,
    workers: Workers = 2, batch: Batch = 32, bf16: Bf16 = False, no_cache: NoCache = False,
    skip_bad: SkipBad = False, features: Features = None, quiet: Quiet = False,
) -> None:
    """Add the images of MANIFEST to INDEX_DIR with the index's own embedder. Concurrent adds to one
    index wait for each other (a lock file beside it); readers always see a whole index."""
    _setup(quiet)
    from placerec.apps.targets import add_references

    idx, n = add_references(index_dir, manifest, _options(workers, batch, bf16, no_cache, skip_bad, features=features),
                          split)
    typer.echo(f"{index_dir}: added {n}, now {len(idx)} references")


@index_app.command("info")
@user_errors
def index_info(
    index_dir: Annotated[Path, typer.Argument(help="Index directory.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Describe an index directory."""
    _setup(True)
    from placerec.index.store import PlaceIndex

    from placerec.inference.build import index_summary

    s = index_summary(PlaceIndex.load(index_dir), index_dir)
    if as_json:
        typer.echo(dumps(s, indent=2))
        return
    for k, v in s.items():
        typer.echo(f"{k:18s} {json.dumps(v) if isinstance(v, dict) else v}")


# --------------------------------------------------------------------------- query / evaluate


@app.command("query")
@user_errors
def query(
    index_dir: Annotated[Path, typer.Argument(help="Index directory (or a classify/regress checkpoint).")],
    images: Annotated[list[Path], typer.Argument(help="Query image(s); for a sensor model or index, manifest(s) "
                                                 "of sensor readings.")],
    k: K = 5,
    threshold: Annotated[Optional[float], typer.Option(
        help="L2 distance above which the answer is 'unknown place'.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="One JSON object per image.")] = False,
    rotations: Annotated[int, typer.Option(min=1, help="Checkpoints: average over this many yaw rotations.")] = 1,
    search_params: SearchParams = None, geometry: QueryGeometry = None, sensors: UseSensors = None,
    skip_bad: Annotated[bool, typer.Option("--skip-bad", help="Answer the good images and skip (with a warning) "
                                           "those that cannot be used: unreadable, or another frame size. Sensor "
                                           "manifests: skip bad rows, and count bad readings as missing.")] = False,
    bf16: Bf16 = False, backend: Backend = "auto", quiet: Quiet = False,
) -> None:
    """Where was each IMAGE taken? Prints the neighbours and the voted answer (images cropped with
    --geometry, else the index's or checkpoint's recorded geometry). A sensor model or an index of
    sensor embeddings takes manifests of sensor readings instead of images: one answer per row."""
    _setup(quiet or as_json)
    from placerec.apps.targets import open_localizer

    loc = open_localizer(index_dir, k=k, options=_options(0, 32, bf16, True, False, backend), threshold=threshold,
                         search_params=search_params, rotations=rotations, geometry=_geometry(geometry),
                         sensors=_use(sensors))
    results = loc.query(list(images), skip_bad=skip_bad)
    if as_json:
        for res in results:
            typer.echo(dumps(res.to_dict()))
    elif loc.inputs == "readings":
        _print_readings(loc, results)
    else:
        _print_images(loc, results)


def _answer_text(a: Any) -> tuple[str, str]:
    label = "unknown place" if a.unknown else (a.label or "")
    return label, f"{a.confidence:.2f}" if a.confidence == a.confidence else "n/a"  # a regressor has none


def _print_images(loc: Any, results: list[Any]) -> None:
    for res in results:
        typer.echo(f"\n{res.query}")
        if loc.mode == "retrieval":
            rows = [[str(n["rank"]), str(n["path"]), f"{n['distance']:.4f}", str(n.get("cell") or ""),
                     str(n.get("section") or ""), _f(n["x"]), _f(n["y"])] for n in res.neighbors]
            _echo_table(rows, ["rank", "reference", "distance", "cell", "section", "x", "y"])
        elif res.neighbors:
            _echo_table([[str(c["rank"]), c["label"], f"{c['probability']:.3f}", _f(c["x"]), _f(c["y"])]
                         for c in res.neighbors], ["rank", loc.label_kind, "probability", "x", "y"])
        label, conf = _answer_text(res.answer)
        typer.echo(f"answer: {label}  x={_f(res.answer.x)} y={_f(res.answer.y)}  confidence={conf}")


def _print_readings(loc: Any, results: list[Any]) -> None:
    """One table per manifest of readings: a row's sensors used and its answer."""
    by_manifest: dict[str, list[list[str]]] = {}
    for res in results:
        label, conf = _answer_text(res.answer)
        by_manifest.setdefault(res.extra["manifest"], []).append(
            [res.query, "+".join(res.extra["used"]) or "none", label, _f(res.answer.x), _f(res.answer.y), conf])
    for m, rows in by_manifest.items():
        typer.echo(f"\n{m}")
        _echo_table(rows, ["row", "sensors used", loc.label_kind if loc.mode != "regress" else "answer", "x", "y",
                           "confidence"])


def _use(sensors: str | None) -> tuple[str, ...] | None:
    from placerec.sensors.data import parse_sensors

    return None if sensors is None else parse_sensors(sensors)


def _f(v: float | None) -> str:
    return "" if v is None or v != v else f"{v:.3f}"


@app.command("evaluate")
@user_errors
def evaluate(
    index_dir: Annotated[Path, typer.Argument(help="Index directory (or a classify/regress checkpoint).")],
    query_manifest: Annotated[Path, typer.Argument(help="Manifest CSV of labelled query images, or a benchmark "
                                                   "folder: VPR-Bench (positives: its ground_truth_new.npy) or "
                                                   "VPR-methods (positives: radius:25).")],
    positives: Annotated[Optional[str], typer.Option(help="cell, section, grid:SIZE or radius:R (metres) (default: "
                                                   "a benchmark folder's own ground truth; a checkpoint's or sensor "
                                                   "model's label; else cell).")] = None,
    k: Annotated[Optional[int], typer.Option("--k", min=1, help="Neighbours that vote (default 5; 10 with --track).")
                 ] = None,
    out: Annotated[Optional[Path], typer.Option("--out", help="Report folder (JSON, CSV, PNG plots): a new folder, "
                                                "or an earlier report with --overwrite.")] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace the earlier report in --out.")] = False,
    threshold: Annotated[Optional[float], typer.Option(help="Unknown-place L2 distance threshold.")] = None,
    latency_samples: Annotated[int, typer.Option(min=0, help="Queries timed one by one at batch 1.")] = 20,
    rotations: TrackRotations = None,
    track: Annotated[bool, typer.Option("--track", help="QUERY_MANIFEST holds sequences of frames: track them "
                                        "(placerec track) and report per-frame accuracy, error percentiles, "
                                        "first fix, kidnap recovery and a trajectory plot.")] = False,
    method: Method = "filter", particles: Particles = 1000, length: SeqLength = 10,
    no_odometry: NoOdometry = False, rate: Rate = 10.0,
    search_params: SearchParams = None,
    split: Split = None,
    workers: Workers = 2, batch: Batch = 32, bf16: Bf16 = False, no_cache: NoCache = False,
    skip_bad: SkipBad = False, backend: Backend = "auto", features: Features = None, geometry: QueryGeometry = None,
    sensors: UseSensors = None, quiet: Quiet = False,
    compare: Annotated[Optional[str], typer.Option(
        help="Compare preprocessing choices on these queries: KEY=V1,V2[;KEY=...] with KEY model, pooling "
             "(avg, gem), size (pixels) or geometry (circle|frame|equirect|perspective|catadioptric, '|' between "
             "values); an index of the same references is built for each (at most 8) and the best is named.")
                       ] = None,
) -> None:
    """recall@k, voted accuracy, metric error and latency of QUERY_MANIFEST against INDEX_DIR (queries cropped
    with --geometry, else camera.json beside the query manifest, else the index's or checkpoint's geometry)."""
    _setup(quiet)
    from placerec.evaluation.evaluate import format_summary

    if compare is not None:
        from placerec.evaluation.compare import compare as run_compare
        from placerec.evaluation.compare import format_compare

        given = [f for f, on in (("--track", track), ("--out", out is not None), ("--geometry", geometry is not None),
                                 ("--features", features is not None), ("--threshold", threshold is not None),
                                 ("--rotations", rotations is not None), ("--sensors", sensors is not None)) if on]
        if given or index_dir.is_file():
            what = ", ".join(given) or "a checkpoint"
            raise OptionError(f"--compare takes an image index directory and none of {what}")
        rows = run_compare(index_dir, query_manifest, compare, split=split, k=_or(k, 5), positives=positives,
                           options=_options(workers, batch, bf16, no_cache, skip_bad, backend))
        typer.echo(format_compare(rows))
        return

    if track:
        from placerec.apps.targets import open_localizer
        from placerec.tracking.report import format_track_summary
        from placerec.tracking.track import TRACK_ROTATIONS, evaluate_track

        if split is not None or features is not None or threshold is not None:
            raise OptionError("--split, --features and --threshold do not apply to --track")
        loc = open_localizer(index_dir, k=_or(k, 10), search_params=search_params,
                             options=_options(workers, batch, bf16, no_cache, skip_bad, backend),
                             geometry=_geometry(geometry))
        report = evaluate_track(loc, query_manifest, method, out, geometry is not None, overwrite=overwrite,
                                rotations=rotations or TRACK_ROTATIONS, use_odometry=not no_odometry,
                                **_trackers(particles, length, rate))
        typer.echo(format_track_summary(report))
        if out is not None:
            typer.echo(f"report: {out}")
        return
    from placerec.apps.targets import evaluate_target
    from placerec.sensors.query import format_sensor_report

    report = evaluate_target(index_dir, query_manifest, _options(workers, batch, bf16, no_cache, skip_bad, backend,
                                                                 features),
                             positives=positives, k=_or(k, 5), out_dir=out, overwrite=overwrite,
                             latency_samples=latency_samples, split=split, threshold=threshold,
                             search_params=search_params, geometry=_geometry(geometry), rotations=rotations,
                             sensors=_use(sensors))
    typer.echo(format_sensor_report(report) if "cases" in report else format_summary(report))
    if out is not None:
        typer.echo(f"report: {out}")


# --------------------------------------------------------------------------- track

Method = Annotated[str, typer.Option(help="filter (particle filter over x,y,heading, with odometry where the "
                                          "manifest has it) or seqslam (sequence matching, no odometry).")]
TrackRotations = Annotated[Optional[int], typer.Option(
    "--rotations", min=1, help="Yaw rotations each frame is matched at (default: an index's own, meta.json, 4 "
                               "unless built otherwise; 1 for a checkpoint; 8 for tracking: the robot drives both "
                               "ways and turns, the references face one way).")]
Particles = Annotated[int, typer.Option(min=10, help="Particles of the filter.")]
SeqLength = Annotated[int, typer.Option("--length", min=1, help="seqslam: frames matched (L).")]
NoOdometry = Annotated[bool, typer.Option("--no-odometry", help="Ignore odometry columns (speed prior only).")]
Rate = Annotated[float, typer.Option(min=0.001, help="Frames per second where the manifest has no timestamp.")]


def _trackers(particles: int, length: int, rate: float):  # type: ignore[no-untyped-def]
    from placerec.tracking.filter import FilterConfig
    from placerec.tracking.seqmatch import SeqConfig

    return {"filter_cfg": FilterConfig(particles=particles), "seq_cfg": SeqConfig(length=length, rate=rate),
            "rate": rate}


@app.command("track")
@user_errors
def track_cmd(
    index_dir: Annotated[Path, typer.Argument(help="Index directory (or a classify checkpoint).")],
    frames: Annotated[Path, typer.Argument(help="Manifest CSV of frames in order (sequence, timestamp and "
                                                "odometry columns used where present), or an image folder.")],
    method: Method = "filter", k: Annotated[int, typer.Option("--k", min=1, help="Candidates per frame.")] = 10,
    rotations: TrackRotations = None, particles: Particles = 1000, length: SeqLength = 10,
    no_odometry: NoOdometry = False, rate: Rate = 10.0,
    as_json: Annotated[bool, typer.Option("--json", help="One JSON object per frame.")] = False,
    geometry: QueryGeometry = None, skip_bad: SkipBad = False, bf16: Bf16 = False, backend: Backend = "auto",
    quiet: Quiet = False,
) -> None:
    """Localise a robot over FRAMES: per frame the tracked place, x, y, confidence and whether it is lost,
    beside the single-image answer."""
    _setup(quiet or as_json)
    from placerec.apps.targets import open_localizer
    from placerec.tracking.track import TRACK_ROTATIONS, open_frames, track

    loc = open_localizer(index_dir, k=k, options=_options(0, 32, bf16, True, False, backend),
                         geometry=_geometry(geometry))
    manifest = open_frames(loc, frames, geometry is not None, skip_bad)
    results = track(loc, manifest, method, rotations=rotations or TRACK_ROTATIONS, use_odometry=not no_odometry,
                    **_trackers(particles, length, rate))
    rows = []
    for r in results:
        if as_json:
            typer.echo(dumps(r.to_dict()))
            continue
        f = r.fix
        rows.append([r.sequence, r.query, f.label or "", _f(f.x), _f(f.y), f"{f.confidence:.2f}",
                     "lost" if f.lost else "tracking", str(r.single.get("label") or "")])
    if not as_json:
        _echo_table(rows, ["sequence", "frame", loc.label_kind, "x", "y", "confidence", "status", "single image"])


@app.command("ingest")
@user_errors
def ingest_cmd(
    bag: Annotated[Path, typer.Argument(help="ROS 1 bag file (.bag) or ROS 2 bag folder.")],
    image_topic: Annotated[str, typer.Option(help="sensor_msgs/Image or CompressedImage topic.")],
    out: Annotated[Path, typer.Option("--out", help="New folder for frames/ and manifest.csv.")],
    odom_topic: Annotated[Optional[str], typer.Option(help="nav_msgs/Odometry topic (x_odom, y_odom, "
                                                           "heading_odom per frame).")] = None,
    every: Annotated[int, typer.Option(min=1, help="Keep every N-th image.")] = 1,
    sequence: Annotated[Optional[str], typer.Option(help="Sequence name (default: the bag's name).")] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an earlier ingest in --out.")] = False,
    quiet: Quiet = False,
) -> None:
    """Frames and odometry out of a ROS bag, as a manifest that placerec track reads."""
    _setup(quiet)
    from placerec.data.ingest import ingest

    s = ingest(bag, out, image_topic, odom_topic, every=every, sequence=sequence, overwrite=overwrite)
    odo = f", odometry from {s['odometry_messages']} messages" if odom_topic else ""
    typer.echo(f"{out}: {s['frames']} frames over {s['seconds']:.1f} s{odo} (manifest.csv)")


# --------------------------------------------------------------------------- embed


@embed_app.command("run", hidden=True)
@user_errors
def embed_run(
    manifest: Annotated[Path, typer.Argument(help="Manifest CSV (or image folder) to embed.")],
    out: Annotated[Path, typer.Option("--out", help="Features folder to create or append to.")],
    model: Annotated[str, typer.Option(help="resnet18, efficientnet_lite0, a placerec checkpoint, or an index "
                                       "directory (its embedder and geometry).")] = "efficientnet_lite0",
    weights: Annotated[Optional[str], typer.Option(
        help="For a model name: random, imagenet or a state-dict file (torchvision names).")] = None,
    size: Annotated[Optional[int], typer.Option(help="Network input side in pixels (model names only).")
                    ] = None,
    geometry: Geometry = None, split: Split = None,
    workers: Workers = 2, batch: Batch = 32, bf16: Bf16 = False, skip_bad: SkipBad = False,
    backend: Backend = "auto", quiet: Quiet = False,
) -> None:
    """Embed the images of MANIFEST into the features folder OUT: images already there (same file content)
    are reused, the rest embedded and appended as a new shard. index build, index add and evaluate read
    it with --features."""
    _setup(quiet)
    from placerec.inference.embed import write_features

    r = write_features(manifest, out, model=model, options=_options(workers, batch, bf16, True, skip_bad, backend),
                       geometry=_geometry(geometry), weights=weights, input_size=size, split=split)
    assert r.store is not None
    bad = len(r.ok) - int(r.ok.sum())
    typer.echo(f"{out}: {r.embedded} new, {r.reused} reused{f', {bad} skipped' if bad else ''}; now {len(r.store)} "
               f"vectors, dimension {r.store.dim}, model {r.store.header['model'].get('spec')} "
               f"(digest {r.store.header['digest'][:12]})")


@embed_app.command("info")
@user_errors
def embed_info(
    features: Annotated[Path, typer.Argument(help="Features folder (written by placerec embed).")],
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Describe a features folder: vectors, dimension, embedder digest and model, geometry."""
    _setup(True)
    from placerec.inference.features import FeatureStore

    s = FeatureStore.open(features).info()
    if as_json:
        typer.echo(dumps(s, indent=2))
        return
    for k, v in s.items():
        typer.echo(f"{k:18s} {json.dumps(v) if isinstance(v, dict) else v}")


# --------------------------------------------------------------------------- synth


class Camera(str, Enum):
    fisheye = "fisheye"
    catadioptric = "catadioptric"


@synth_app.command("warehouse")
@user_errors
def synth_warehouse(
    out_dir: Annotated[Path, typer.Argument(help="Folder to write the data set to.")],
    sweeps: Annotated[int, typer.Option(help="Labelled sweeps (days); the last 3/11 of them, rounded, are the test "
                                        "split (3 of 11, 2 of 6, 1 of 2-5, none of 1).")] = 11,
    size: Annotated[int, typer.Option(help="Image side in pixels.")] = 256,
    camera: Annotated[Camera, typer.Option(help="Camera model.")] = Camera.fisheye,
    seed: Annotated[int, typer.Option(help="Seed of everything random.")] = 0,
    unlabelled: Annotated[int, typer.Option(help="Unlabelled images from random drives.")] = 2000,
    aisles: Annotated[int, typer.Option(help="Look-alike aisles side by side.")] = 1,
    rows: Annotated[int, typer.Option(help="Grid rows along each aisle (73 = 73 ft).")] = 73,
    cols: Annotated[int, typer.Option(help="Grid columns across each aisle (6 = 6 ft).")] = 6,
    box_change: Annotated[float, typer.Option(help="Share of box slots that change between sweeps.")] = 0.2,
    lights_off: Annotated[float, typer.Option(help="Chance that a light is off on a day.")] = 0.15,
    occluders: Annotated[float, typer.Option(help="Chance of a person or forklift in an image.")] = 0.0,
    motion_blur: Annotated[float, typer.Option(help="Chance of motion blur in an image.")] = 0.0,
    queries: Annotated[str, typer.Option(help="Held-out sweeps: robot (poses anywhere in the aisle, both driving "
                                         "directions and turns, days with a bank of lights off, occluders, blur, "
                                         "tilt; scene.json has every parameter) or grid (the reference grid "
                                         "again within 3 cm and 2 deg: near-duplicates, an untrained network "
                                         "wins them).")] = "robot",
    drives: Annotated[str, typer.Option(help="Unlabelled poses: aisle (driving along the aisle, both "
                                        "directions, some turns) or uniform (any position and heading).")
                      ] = "aisle",
    sequences: Annotated[int, typer.Option(min=0, help="Continuous drives with wheel odometry and a kidnap "
                                           "(sequences/, for placerec track), on the held-out days.")] = 2,
    sequence_frames: Annotated[int, typer.Option(min=2, help="Frames per drive (--drive-rate per second).")] = 300,
    drive_rate: Annotated[float, typer.Option(min=0.1, help="Frames (and LiDAR sweeps) per second of the drives "
                                              "(the LiDAR odometry paper's scans: 5).")] = 10.0,
    speed_jitter: Annotated[float, typer.Option(min=0.0, help="The drives speed up and slow down: sigma of a "
                                                "smooth random factor on the speed (0: steady 1 m/s).")] = 0.0,
    adapt_drives: Annotated[int, typer.Option(min=0, help="Continuous drives on the training days with no positions "
                                              "(drives/: image, sequence, timestamp, wheel odometry), for "
                                              "placerec adapt.")] = 0,
    sensors: Annotated[str, typer.Option(help="Sensors per labelled sample and drive frame, comma list of camera, "
                                         "uwb (32-slot ranges), mmwave (60 GHz RSSI), lidar (VLP-16 sweeps, "
                                         "lidar/*.npz).")] = "camera",
    lidar_bins: Annotated[int, typer.Option(min=16, help="LiDAR azimuth bins per channel (1800: a real VLP-16, "
                                            "about 29k points).")] = 360,
    workers: Annotated[int, typer.Option(help="Rendering processes.")] = 1,
    overwrite: Annotated[bool, typer.Option(help="Re-render images already on disk.")] = False,
    quiet: Quiet = False,
) -> None:
    """Render the synthetic omnidirectional warehouse: labelled sweeps, unlabelled drives, continuous drives
    with odometry, manifests."""
    _setup(quiet)
    from placerec.synth.scene import QUERIES, SceneConfig
    from placerec.synth.warehouse import render_dataset

    if queries not in QUERIES:
        raise OptionError(f"--queries must be one of {', '.join(QUERIES)}, got {queries!r}")
    for name, v in (("box-change", box_change), ("lights-off", lights_off), ("occluders", occluders),
                    ("motion-blur", motion_blur)):
        if not 0 <= v <= 1:
            raise OptionError(f"--{name} must lie in [0, 1], got {v}")
    if min(sweeps, size, rows, cols, aisles) < 1 or size < 32:
        raise OptionError("--sweeps, --rows, --cols and --aisles must be >= 1 and --size >= 32")
    cfg = SceneConfig(aisles=aisles, rows=rows, cols=cols, camera=camera.value, size=size, seed=seed,
                      box_change=box_change, lights_off=lights_off, occluders=occluders, motion_blur=motion_blur,
                      queries=queries, drives=drives, sensors=sensors, lidar_bins=lidar_bins, drive_rate=drive_rate,
                      drive_speed_jitter=speed_jitter)
    render_dataset(out_dir, cfg, sweeps=sweeps, unlabelled=unlabelled, workers=workers, overwrite=overwrite,
                   sequences=sequences, sequence_frames=sequence_frames, adapt_drives=adapt_drives)
    n = sweeps * aisles * rows * cols
    seq = f", {sequences} drives x {sequence_frames} frames (sequences/)" if sequences else ""
    seq += f", {adapt_drives} unlabelled drives x {sequence_frames} frames (drives/)" if adapt_drives else ""
    other = sorted({x.strip() for x in sensors.split(",")} - {"camera", ""})
    typer.echo(f"{out_dir}: {n} labelled images (manifest.csv), {unlabelled} unlabelled (unlabelled/){seq}, "
               f"{camera.value} {size}x{size}" + (f"; also {', '.join(other)}" if other else ""))


@synth_app.command("preview")
@user_errors
def synth_preview(
    dataset: Annotated[Path, typer.Argument(help="A folder written by placerec synth warehouse.")],
    out: Annotated[Optional[Path], typer.Option("--out", help="PNG or JPEG to write, a new file outside the data "
                                                "set (default DATASET/preview.png, replaced each run).")] = None,
    overwrite: Overwrite = False,
) -> None:
    """Contact sheet: one cell over several sweeps, neighbouring cells, both camera models."""
    _setup(True)
    from placerec.synth.preview import preview

    typer.echo(str(preview(dataset, out, overwrite=overwrite)))


# --------------------------------------------------------------------------- train


class Task(str, Enum):
    classify = "classify"
    regress = "regress"
    embed = "embed"


@app.command("train")
@user_errors
def train_cmd(
    manifest: Annotated[Path, typer.Argument(help="Labelled manifest CSV (rows with split=test are not used).")],
    task: Annotated[Task, typer.Option(help="classify (cells/sections), regress (x,y) or embed (retrieval).")],
    out: Annotated[Path, typer.Option("--out", help="Best checkpoint; the last epoch goes to OUT.last.pt.")],
    model: Annotated[str, typer.Option(help="Backbone: resnet18 or efficientnet_lite0.")] = "resnet18",
    init: Annotated[str, typer.Option(
        help="random, imagenet, a state-dict file, or a placerec (pretext) checkpoint.")] = "random",
    label: Annotated[str, typer.Option(help="cell, section or grid:SIZE (metres).")] = "cell",
    epochs: Annotated[Optional[int], typer.Option(help="Epochs (default: 10, or the preset's).")] = None,
    lr: Annotated[Optional[float], typer.Option(help="Learning rate (default: SGD 0.01; with --sensors, Adam "
                                                   "0.001).")] = None,
    step: Step = None,
    batch: Annotated[Optional[int], typer.Option(help="Batch size (default: 16, or the preset's).")] = None,
    size: Annotated[Optional[int], typer.Option(
        help="Network input side in pixels (default: 64, as pretrain and the demo: sized for 2 CPU cores; "
             "the thesis: 224).")] = None,
    init_stages: Annotated[Optional[int], typer.Option(
        min=1, help="Take only the first K backbone stages from --init (resnet18: 5, stem first), the rest "
                    "random (default: all).")] = None,
    preset: PresetOpt = "cpu",
    full: Annotated[bool, typer.Option(help="Same as --preset full: the published 224 px, 100 epochs, "
                                       "x0.1 every 20.")] = False,
    embed_loss: Annotated[str, typer.Option(help="embed task: ce (classifier over places) or triplet.")] = "ce",
    proj_dim: Annotated[Optional[int], typer.Option(help="embed task: projection dimension.")] = None,
    val_fraction: Annotated[float, typer.Option(help="Held-out share of training rows if no split=val.")] = 0.1,
    rotate: Annotated[bool, typer.Option(help="Augment: yaw rotation about the centre (--no-rotate: none).")] = True,
    max_yaw: Annotated[Optional[float], typer.Option(
        help="Yaw augmentation up to +-this many degrees (default: measured, the spread of headings among the "
             "images of each place plus 5; 180 without a heading column).")] = None,
    lighting: Annotated[bool, typer.Option(help="Augment: brightness, gamma, lights off.")] = True,
    blur: Annotated[bool, typer.Option(help="Augment: Gaussian blur.")] = True,
    jitter: Annotated[bool, typer.Option(help="Augment: small centre jitter.")] = True,
    seed: Annotated[int, typer.Option(help="Seed of initialisation, order and augmentation.")] = 0,
    resume: Annotated[bool, typer.Option(help="Continue the interrupted run (OUT.last.pt).")] = False,
    overwrite: OverwriteRun = False,
    sensors: Annotated[Optional[str], typer.Option(
        help="Train a place model of other sensors instead of an image CNN: a comma list of uwb, mmwave, lidar "
             "and camera (a frozen EfficientNet-Lite0 embedding); several = fused (see --fusion). Uses "
             "--epochs (default 30), --batch (64), --lr (Adam, default 0.001 here), --label, --val-fraction, "
             "--seed, --resume; --task embed also --embed-loss and --proj-dim (default 128), for an index of "
             "sensor embeddings (placerec index build ROWS.csv --model OUT).")] = None,
    lidar_encoder: Annotated[str, typer.Option(help="--sensors lidar: range (2-D CNN on the range image) or "
                                               "points (PointNet).")] = "range",
    lidar_points: Annotated[int, typer.Option(help="--lidar-encoder points: points sampled per sweep (the "
                                              "published PointNet++ saw a whole VLP-16 sweep, ~29k).")] = 512,
    fusion: Annotated[Optional[str], typer.Option(
        help="--sensors with several: late (a model per sensor, their class posteriors multiplied; measured best; "
             "the default for classify) or early (one network over all, with sensor dropout; the default and only "
             "choice for regress and embed).")] = None,
    sensor_dropout: Annotated[float, typer.Option(help="--fusion early: chance each sensor of a training "
                                                  "sample is dropped (never all).")] = 0.5,
    geometry: Geometry = None, workers: Workers = 2, bf16: TrainBf16 = False, skip_bad: SkipBad = False,
    quiet: Quiet = False,
) -> None:
    """Train a classifier, a regressor or a retrieval embedding. Every image is decoded once before
    the first epoch: a bad one stops the run at once (or is skipped with --skip-bad)."""
    _setup(quiet)
    if sensors is not None:
        from placerec.sensors.data import parse_sensors
        from placerec.sensors.training import SensorSpec, train_sensors
        from placerec.training.trainer import OptimConfig as _Optim

        spec_s = SensorSpec(sensors=parse_sensors(sensors), task=task.value, label=label,
                            lidar_encoder=lidar_encoder, drop=sensor_dropout, val_fraction=val_fraction,
                            fusion=fusion or ("late" if task.value == "classify" else "early"),
                            embed_loss=embed_loss, embed_dim=proj_dim or 128, lidar_points=lidar_points)
        optim_s = _Optim(epochs=_or(epochs, 30), lr=_or(lr, 1e-3), batch=_or(batch, 64), seed=seed,
                         optimizer="adam")
        train_sensors(manifest, out, spec_s, optim_s, resume=resume, skip_bad=skip_bad, overwrite=overwrite)
        if len(spec_s.sensors) > 1 and spec_s.fusion == "late":
            typer.echo(f"{out}: late fusion of {', '.join(str(out.with_suffix(f'.{x}.pt')) for x in spec_s.sensors)} "
                       "(each with its own log and plot)")
        else:
            typer.echo(f"{out}: best {task.value} model of {'+'.join(spec_s.sensors)}; log "
                       f"{out.with_suffix('.log.csv')}, plot {out.with_suffix('.png')}")
        return
    from placerec.data.augment import AugmentConfig
    from placerec.training.init import TrainSpec
    from placerec.training.train import train
    from placerec.training.trainer import OptimConfig

    p = _preset("full" if full else preset)
    size, epochs, step = _or(size, p.input_size), _or(epochs, p.train_epochs), _or(step, p.step)
    batch = _or(batch, p.batch)
    if not rotate and max_yaw not in (None, 0):
        raise OptionError(f"--no-rotate and --max-yaw {max_yaw:g} disagree; give one of them")
    aug = AugmentConfig(max_yaw_deg=max_yaw if rotate else 0.0, brightness=0.25 if lighting else 0.0,
                        gamma=0.25 if lighting else 0.0, lights_off=0.3 if lighting else 0.0, blur=0.3 if blur else 0.0,
                        center_jitter=0.02 if jitter else 0.0)
    spec = TrainSpec(task=task.value, model=model, init=init, label=label, size=size, embed_loss=embed_loss,
                     proj_dim=proj_dim, val_fraction=val_fraction, init_stages=init_stages)
    optim = OptimConfig(epochs=epochs, lr=_or(lr, 0.01), step=step, batch=batch, seed=seed, bf16=bf16)
    train(manifest, out, spec, optim, aug, workers=workers, geometry=_geometry(geometry), resume=resume,
          skip_bad=skip_bad, overwrite=overwrite)
    typer.echo(f"{out}: best {task.value} checkpoint; log {out.with_suffix('.log.csv')}, "
               f"plot {out.with_suffix('.png')}")


@app.command("adapt")
@user_errors
def adapt_cmd(
    frames: Annotated[Path, typer.Argument(help="Unlabelled drives: a manifest CSV with path and, for several drives, "
                                           "sequence; timestamp and odometry (x_odom,y_odom[,heading_odom] or "
                                           "dx,dy[,dheading]) where known. Or a folder of one drive's images in "
                                           "name order. Without timestamp, frames are taken as 0.1 s apart (10 Hz). "
                                           "Position columns are never read.")],
    out: Annotated[Path, typer.Option("--out", help="Best checkpoint (by validation loss); the last epoch goes to "
                                      "OUT.last.pt.")],
    model: Annotated[str, typer.Option(help="Backbone: efficientnet_lite0 or resnet18.")] = "efficientnet_lite0",
    init: Annotated[str, typer.Option(help="imagenet, random, a state-dict file or a placerec checkpoint (e.g. a "
                                      "radial-patch pretext's).")] = "imagenet",
    loss: Annotated[str, typer.Option(help="ms (multi-similarity loss and miner) or triplet (batch-hard), from "
                                      "pytorch-metric-learning.")] = "ms",
    epochs: Annotated[int, typer.Option(min=0, help="Epochs of metric learning before the whitening (default 0: "
                                        "whitening alone, measured best on the built-in warehouse).")] = 0,
    lr: Annotated[float, typer.Option(help="Adam learning rate.")] = 1e-4,
    size: Annotated[int, typer.Option(help="Network input side in pixels.")] = 64,
    groups: Annotated[int, typer.Option(help="Places per batch (pairwise different places of one drive).")] = 8,
    per_group: Annotated[int, typer.Option(help="Frames per place in a batch.")] = 4,
    pos_m: Annotated[float, typer.Option(help="With odometry: frames this close (m) are the same place.")] = 0.3,
    neg_m: Annotated[float, typer.Option(help="With odometry: frames this far apart (m) are different places.")
                     ] = 1.0,
    pos_s: Annotated[float, typer.Option(help="Without odometry: frames this close in time (s) are the same "
                                         "place.")] = 0.5,
    neg_s: Annotated[float, typer.Option(help="Without odometry: frames this far apart in time (s) are different "
                                         "places.")] = 10.0,
    max_turn: Annotated[float, typer.Option(help="With an odometry heading: positives face within this many "
                                            "degrees of each other.")] = 45.0,
    max_yaw: Annotated[float, typer.Option(help="Yaw augmentation up to +-this many degrees.")] = 10.0,
    val_drives: Annotated[int, typer.Option(min=0, help="Last drives held out for the validation loss.")] = 1,
    revisits: Annotated[bool, typer.Option(help="Mine the places two training drives share (sequence matching in "
                                           "the initial embedding) as positives across days.")] = True,
    revisit_window: Annotated[int, typer.Option(min=1, help="Revisits: frames either side of a match that must "
                                                "match too.")] = 10,
    revisit_ratio: Annotated[float, typer.Option(min=0.01, max=1.0, help="Revisits: a match's score must be below "
                                                 "this share of the best elsewhere.")] = 0.7,
    revisit_reach: Annotated[float, typer.Option(min=0.0, help="Revisits: extend each match this far (m) along "
                                                 "both drives' odometry (0: off).")] = 2.0,
    remine: Annotated[bool, typer.Option(help="Revisits: mine again before every epoch in the embedding as it is "
                                         "then (measured no better).")] = False,
    whiten: Annotated[int, typer.Option(min=0, help="Then fit a whitening of this many dimensions on the drives' "
                                        "embeddings as the embedder's projection (0: none).")] = 512,
    whitening: Annotated[str, typer.Option(help="pairs (learnt from frames of one place: close in the drives' order "
                                           "or odometry, or revisits across drives) or pca.")] = "pairs",
    seed: Annotated[int, typer.Option(help="Seed of batches and augmentation.")] = 0,
    resume: Annotated[bool, typer.Option(help="Continue the interrupted run (OUT.last.pt).")] = False,
    overwrite: OverwriteRun = False,
    geometry: Geometry = None, workers: Workers = 2, skip_bad: SkipBad = False, quiet: Quiet = False,
) -> None:
    """Adapt an embedding to a site from its unlabelled drives, no position label used: a
    whitening learnt from the drives (default: what varies between frames of one place is shrunk),
    after --epochs N of metric learning where
    frames close in time or odometry are positives, frames of one drive far apart negatives (hard
    ones mined in the current embedding), and places two drives share, found by sequence matching,
    positives across days. Then: placerec index build REFS.csv --model OUT."""
    _setup(quiet)
    from placerec.data.augment import AugmentConfig
    from placerec.training.adapt import AdaptSpec, adapt
    from placerec.training.tasks.adapt import PairRules
    from placerec.training.trainer import OptimConfig

    rules = PairRules(pos_m=pos_m, neg_m=neg_m, pos_s=pos_s, neg_s=neg_s, max_turn_deg=max_turn)
    spec = AdaptSpec(model=model, init=init, size=size, loss=loss, groups=groups, per_group=per_group, rules=rules,
                     val_drives=val_drives, revisits=revisits, revisit_window=revisit_window,
                     revisit_ratio=revisit_ratio, revisit_reach=revisit_reach, remine=remine, whiten=whiten,
                     whitening=whitening, fine_tune=epochs > 0)
    optim = OptimConfig(epochs=max(1, epochs), lr=lr, batch=groups * per_group, seed=seed, optimizer="adam")
    adapt(frames, out, spec, optim, AugmentConfig(max_yaw_deg=max_yaw), workers=workers, geometry=_geometry(geometry),
          resume=resume, skip_bad=skip_bad, overwrite=overwrite)
    from placerec.models.embedder import read_checkpoint

    white = read_checkpoint(out)["meta"].get("whitening")
    runs = (f"; log {out.with_suffix('.log.csv')}, plot {out.with_suffix('.png')}, resume state "
            f"{out.with_suffix('.last.pt')} (not for indexing{': it has no whitening' if white else ''})"
            if epochs > 0 else "")
    how = f"{white['method']} whitening, {white['dim']} dimensions" if white else "no whitening"
    typer.echo(f"{out}: adapted {model} embedding ({'metric learning, ' if epochs > 0 else ''}{how}){runs}; "
               f"next: placerec index build REFS.csv --model {out}")


# --------------------------------------------------------------------------- pretrain


def _or(value, default):  # type: ignore[no-untyped-def]
    """An explicit option (0 included, so that it is checked) over the preset's value."""
    return default if value is None else value


def _preset(name: str):  # type: ignore[no-untyped-def]
    from placerec.training.presets import preset

    return preset(name)


def _task(patches: int, size: int, labels: str, max_rotation: float | None):  # type: ignore[no-untyped-def]
    """The pretext of the command line; an unset --max-rotation is the most each labelling allows:
    a quarter slot (90/N degrees) for absolute labels, the full circle for relative ones."""
    from placerec.training.pretext import RadialPatchTask, largest_rotation

    rotation = largest_rotation(patches, labels) if max_rotation is None else max_rotation
    return RadialPatchTask(n_patches=patches, out_size=size, labels=labels, max_rotation_deg=rotation)


class _DefaultCommand(typer.core.TyperCommand):
    """The hidden default command of a :class:`DefaultCommandGroup`: its usage line names the group
    (``placerec pretrain UNLABELLED``), as users type it, not the hidden ``run``."""

    def format_usage(self, ctx: Any, formatter: Any) -> None:
        path = ctx.command_path.rsplit(" ", 1)[0] if ctx.command_path.endswith(" run") else ctx.command_path
        formatter.write_usage(path, " ".join(self.collect_usage_pieces(ctx)))


@pretrain_app.command("run", hidden=True, cls=_DefaultCommand)
@user_errors
def pretrain_run(
    unlabelled: Annotated[Path, typer.Argument(help="Folder of unlabelled images or a manifest CSV.")],
    out: Annotated[Path, typer.Option("--out", help="Checkpoint to write (every epoch).")],
    patches: Annotated[int, typer.Option(help="Radial patches N (2..10; the seed found 4 best; 3 with absolute "
                                         "labels learns on every seed at a CPU budget, docs/RESULTS.md §2e).")] = 3,
    model: Annotated[str, typer.Option(help="Backbone: resnet18 or efficientnet_lite0.")] = "resnet18",
    init: Annotated[str, typer.Option(help="random, imagenet or a state-dict file.")] = "random",
    epochs: Annotated[Optional[int], typer.Option(help="Epochs (default: 10, or the preset's) (the seed: 100).")
                      ] = None,
    optimizer: Annotated[str, typer.Option(help="adam (leaves chance at a CPU budget, see "
                                           "benchmarks/results/pretext_learning.md) or sgd (the seed's).")
                         ] = "adam",
    lr: Annotated[float, typer.Option(help="Learning rate (the seed: SGD 0.01).")] = 1e-3,
    step: Step = None,
    batch: Annotated[int, typer.Option(help="Batch size.")] = 32,
    size: Annotated[Optional[int], typer.Option(
        help="Network input side (default: 64, as train and the demo: the cheapest side where the pretext "
             "learns on 2 CPU cores; the seed: 224).")] = None,
    preset: PresetOpt = "cpu",
    labels: Annotated[str, typer.Option(help="absolute (the seed's: slot j names its patch; needs images "
                                        "with a consistent heading, e.g. drives along aisles, and --max-rotation "
                                        "<= slot/4) or relative (offset to slot 0's patch; learnable under any "
                                        "rotation, for images at any heading).")] = "absolute",
    max_rotation: Annotated[Optional[float], typer.Option(help="Random rotation of the image first, up to +-this "
                                                          "many degrees (default: a quarter slot, 90/N, for "
                                                          "absolute labels; 180 = uniform for relative).")
                            ] = None,
    samples_per_image: Annotated[Optional[int], typer.Option(
        help="Pretext samples per image per epoch (default: 1, or the preset's) (seed: 2).")] = None,
    loss: Annotated[str, typer.Option(help="ce (per-slot cross-entropy) or bce (the seed's multi-hot BCE).")
                    ] = "ce",
    fixed_samples: Annotated[bool, typer.Option(help="Same pretext samples every epoch (a fixed set).")] = False,
    seed: Annotated[int, typer.Option(help="Seed of initialisation and sampling.")] = 0,
    resume: Annotated[bool, typer.Option(help="Continue the interrupted run in --out.")] = False,
    overwrite: OverwriteRun = False,
    geometry: Geometry = None, workers: Workers = 2, bf16: TrainBf16 = False, skip_bad: SkipBad = False,
    quiet: Quiet = False,
) -> None:
    """Pretrain a backbone on the radial-patch task (placerec pretrain UNLABELLED --out CKPT).

    Also: placerec pretrain preview IMAGE --out PNG draws the patch layout and a shuffled sample."""
    _setup(quiet)
    from placerec.training.pretrain import pretrain
    from placerec.training.trainer import OptimConfig

    p = _preset(preset)
    size, epochs, step = _or(size, p.input_size), _or(epochs, p.pretrain_epochs), _or(step, p.step)
    samples_per_image = _or(samples_per_image, p.samples_per_image)

    optim = OptimConfig(epochs=epochs, lr=lr, step=step, batch=batch, seed=seed, bf16=bf16, optimizer=optimizer)
    task = _task(patches, size, labels, max_rotation)
    pretrain(unlabelled, out, task, model=model, init=init, optim=optim,
             samples_per_image=samples_per_image, loss=loss, workers=workers, geometry=_geometry(geometry),
             resume=resume, fixed_samples=fixed_samples, skip_bad=skip_bad, overwrite=overwrite)
    from placerec.models.embedder import read_checkpoint
    from placerec.training.pretext import checkpoint_at_chance

    meta = read_checkpoint(out)["meta"]
    acc = float((meta.get("history") or [{}])[-1].get("train_slot_acc", float("nan")))
    then = "retrain it (see the warning above)" if checkpoint_at_chance(meta) else next_train_command(out, model)
    typer.echo(f"{out}: pretext checkpoint ({model}, {patches} patches), slot accuracy {acc:.2f} (chance "
               f"{task.chance:.2f}); log {out.with_suffix('.log.csv')}; next: {then}")


def next_train_command(pretext: Path, model: str) -> str:
    """What to run after a pretext that learned: a cell classifier from its early stages (ResNet18:
    stages 1-3, what docs/RESULTS.md §2e measured best; EfficientNet-Lite0 from ImageNet: whole)."""
    stages = " --init-stages 3" if model == "resnet18" else ""
    return (f"placerec train MANIFEST --task classify --model {model} --init {pretext}{stages} "
            f"--out {pretext.with_name(pretext.stem + '_classifier.pt')}")


@pretrain_app.command("preview")
@user_errors
def pretrain_preview(
    image: Annotated[Path, typer.Argument(help="An omnidirectional image.")],
    out: Annotated[Path, typer.Option("--out", help="PNG or JPEG to write, a new file.")],
    patches: Annotated[int, typer.Option(help="Radial patches N.")] = 3,
    size: Annotated[int, typer.Option(help="Output side in pixels.")] = 224,
    labels: Annotated[str, typer.Option(help="absolute or relative (see placerec pretrain --help).")
                      ] = "absolute",
    max_rotation: Annotated[Optional[float], typer.Option(
        help="Rotation up to +-this many degrees (default: 90/N for absolute labels, 180 for relative).")] = None,
    seed: Annotated[int, typer.Option(help="Seed of the sample.")] = 0,
    geometry: Geometry = None, overwrite: Overwrite = False,
) -> None:
    """Draw the original, the patch layout and a shuffled sample with its label."""
    _setup(True)
    from placerec.training.pretrain import preview

    task = _task(patches, size, labels, max_rotation)
    typer.echo(str(preview(image, out, task, seed=seed, geometry=_geometry(geometry), overwrite=overwrite)))


# --------------------------------------------------------------------------- export


@app.command("serve")
@user_errors
def serve_cmd(
    index_dir: Annotated[Path, typer.Argument(help="Index directory (or a classify checkpoint).")],
    track: Annotated[bool, typer.Option("--track", help="Keep a particle filter between requests (odometry "
                                        "dx,dy,dheading in each JSON request).")] = False,
    k: Annotated[Optional[int], typer.Option("--k", min=1, help="Neighbours that vote (default 5, as query) or, "
                                             "with --track, candidates per frame (default 10).")] = None,
    rotations: TrackRotations = None, particles: Particles = 1000, rate: Rate = 10.0,
    geometry: QueryGeometry = None, bf16: Bf16 = False, backend: Backend = "auto",
) -> None:
    """Answer image paths (or JSON requests) from standard input, one JSON line each on standard output,
    with the model and index loaded once: for a robot that asks many times a second."""
    _setup(True)
    from placerec.apps.serve import Server
    from placerec.apps.targets import open_localizer
    from placerec.tracking.filter import FilterConfig
    from placerec.tracking.track import TRACK_ROTATIONS

    loc = open_localizer(index_dir, k=k or (10 if track else 5), options=_options(0, 1, bf16, True, False, backend),
                         geometry=_geometry(geometry))
    srv = Server(loc, track=track, rotations=rotations or (TRACK_ROTATIONS if track else 1), rate=rate,
                 filter_cfg=FilterConfig(particles=particles))
    srv.run(sys.stdin, sys.stdout)


@app.command("bench")
@user_errors
def bench_cmd(
    model: Annotated[str, typer.Argument(help="An index directory, a placerec checkpoint or a model name.")
                     ] = "efficientnet_lite0",
    size: Annotated[Optional[int], typer.Option(help="Input side for a model name (default: its own).")] = None,
    batch: Annotated[int, typer.Option("--batch", min=1, help="Probe batch (at most 8 images are timed).")] = 8,
    as_json: Annotated[bool, typer.Option("--json", help="The measurement as JSON.")] = False,
    quiet: Quiet = False,
) -> None:
    """Time the inference backends for MODEL on this machine (ONNX Runtime fp32, torch fp32, torch bf16 where
    the CPU has bf16 units), check each against torch fp32, and cache the fastest that matches: the one
    --backend auto uses from then on."""
    _setup(quiet or as_json)
    from placerec.inference.backends import choose
    from placerec.models.embedder import load_model, load_recorded_model

    p = Path(model)
    int8_note = ""
    if p.is_dir():
        from placerec.index.store import STAGE_META, PlaceIndex

        from placerec.inference.quantize import INT8_FILE

        idx = PlaceIndex.load(p, require=STAGE_META)
        m = load_recorded_model(idx.meta["model"], str(p))
        q = (idx.meta.get("backend") or {}).get("int8") or {}
        if INT8_FILE in idx.attachments:
            int8_note = (f"\n{p} runs its int8 embedder ({INT8_FILE}: {q.get('ms_per_image_int8', float('nan')):.2f} "
                         "ms/image at build, batch 8), not the fp32 choice above")
    else:
        m = load_model(model, input_size=size)
    if p.is_dir() and size is not None:
        raise OptionError("--size applies to a model name; an index's embedder has its own input size")
    c = choose(m, _options(0, batch, False, False, False, "auto"), remeasure=True)
    if as_json:
        from dataclasses import asdict

        typer.echo(dumps({"model": m.source, "input_size": m.config.input_size, **asdict(c)}))
        return
    rows = [[n, f"{c.ms_per_image[n]:.2f}", f"{c.cosine[n]:.5f}", "chosen" if n == c.name else
             ("vectors differ" if c.cosine[n] < 0.999 else "")] for n in sorted(c.ms_per_image)]
    _echo_table(rows, ["backend", "ms/image", "cosine to fp32 (min)", ""])
    cached = "cached for this machine" if c.source == "measured" else "NOT cached: the cache folder is not writable"
    typer.echo(f"auto for {m.source}: {c.name} (input {m.config.input_size} px, probe batch {min(8, batch)}; "
               f"{cached}){int8_note}")


@app.command("export")
@user_errors
def export(
    checkpoint: Annotated[str, typer.Argument(help="A placerec checkpoint or a model name.")],
    onnx: Annotated[Path, typer.Option("--onnx", help="ONNX file to write: a new file, or (with --overwrite) an "
                                        "earlier placerec export.")],
    overwrite: Annotated[bool, typer.Option(help="Replace an earlier placerec ONNX export at --onnx.")] = False,
) -> None:
    """Export an embedder to ONNX (opset 17, dynamic batch) and check it against torch.

    Input ``images`` [N, 3, S, S] float32 (RGB, normalised with the checkpoint's mean/std, masked),
    output ``embeddings`` [N, D] (L2-normalised). The checkpoint's config and digest are stored in
    the model's metadata.
    """
    _setup(True)
    from placerec.core.outputs import ONNX, claim, path_inputs
    from placerec.inference import onnx_backend
    from placerec.models.embedder import load_model

    claim(onnx, ONNX, path_inputs(checkpoint), overwrite, option="--onnx")
    model = load_model(checkpoint)
    onnx_backend.export_onnx(model, onnx)
    side = model.config.input_size
    msg = f"{onnx}: input images [N, 3, {side}, {side}], output embeddings [N, {model.embedder.dim}]"
    if onnx_backend.available():
        diff = onnx_backend.check_parity(model, onnx)
        msg += f"; ONNX Runtime vs torch max abs difference {diff:.2e}"
    typer.echo(msg)


# --------------------------------------------------------------------------- demo


@app.command("demo")
@user_errors
def demo(
    out: Annotated[Path, typer.Option("--out", help="Folder for the data, models, indexes and report.")
                   ] = Path("placerec-demo"),
    full: Annotated[bool, typer.Option(help="The published settings (224 px, 100 epochs): hours on a CPU.")
                    ] = False,
    workers: Workers = 2, quiet: Quiet = False,
) -> None:
    """Synthetic warehouse -> radial-patch pretraining -> embedding -> index -> evaluation, with a summary."""
    _setup(quiet)
    from placerec.apps.demo import run_demo, summary_table

    summary = run_demo(out, full=full, workers=workers)
    typer.echo(summary_table(summary["results"]))
    typer.echo(f"\nreport: {out / 'summary.md'}")


def _quiet_stdout() -> None:
    """After a broken pipe: point stdout at /dev/null so Python's exit-time flush stays silent."""
    import os

    try:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    except (OSError, ValueError):
        pass


def main(argv: list[str] | None = None) -> None:
    """Console entry point: user errors, bad options included, become one line on stderr (exit status 1
    for bad input, 2 for a bad command line) instead of a traceback or a box. Libraries' warnings
    (torch's, ONNX's) are kept from the terminal: placerec says what a user must act on itself, in its
    log; ``python -W`` or ``PYTHONWARNINGS`` still shows them."""
    if not sys.warnoptions:
        import warnings

        warnings.simplefilter("ignore")
    try:
        rv = app(args=argv, standalone_mode=False)
    except click_errors.UsageError as e:
        if type(e).__name__ == "NoArgsIsHelpError":  # the help was printed; nothing to run
            sys.exit(2)
        cmd = e.ctx.command_path if e.ctx is not None else "placerec"
        cmd = cmd[: -len(" run")] if cmd.endswith(" run") else cmd  # the hidden default command
        typer.echo(f"error: {one_line(e.format_message())} (see '{cmd} --help')", err=True)
        sys.exit(2)
    except click_errors.ClickException as e:
        typer.echo(f"error: {one_line(e.format_message())}", err=True)
        sys.exit(e.exit_code)
    except typer.Abort:
        typer.echo("interrupted", err=True)
        sys.exit(130)
    except PlacerecError as e:
        typer.echo(f"error: {one_line(str(e))}", err=True)
        sys.exit(2 if isinstance(e, OptionError) else 1)
    except BrokenPipeError:
        _quiet_stdout()
        sys.exit(0)
    except OSError as e:
        typer.echo(f"error: {os_error_line(e)}", err=True)
        sys.exit(1)
    except KeyboardInterrupt:
        typer.echo("interrupted", err=True)
        sys.exit(130)
    sys.exit(rv if isinstance(rv, int) else 0)


# --------------------------------------------------------------------------- odometry


def _ints(text: str, name: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise OptionError(f"--{name} must be comma-separated whole numbers, got {text!r}") from None


@odometry_app.command("train")
@user_errors
def odometry_train(
    sequences: Annotated[Path, typer.Argument(help="Sequence manifest with lidar, x, y, heading (and sequence, "
                                              "timestamp).")],
    out: Annotated[Path, typer.Option("--out", help="Model to write (best by validation; OUT.last.pt resumable).")],
    val: Annotated[Optional[Path], typer.Option(help="Validation sequences (default: the last 10% of pairs).")
                   ] = None,
    epochs: Annotated[int, typer.Option(min=1)] = 20,
    batch: Annotated[int, typer.Option(min=2)] = 32,
    lr: Annotated[float, typer.Option(help="Adam learning rate.")] = 1e-3,
    step: Annotated[int, typer.Option(min=0, help="Epochs between learning-rate decays by --gamma (0.3: measured "
                                      "better than a constant rate, RESULTS section 6); 0: none, the paper's "
                                      "constant rate.")] = 7,
    gamma: Annotated[float, typer.Option(min=0.0, max=1.0)] = 0.3,
    bf16: Annotated[bool, typer.Option("--bf16/--fp32", help="bf16 autocast in the forward passes: on CPUs with bf16 "
                                       "units (AVX-512 BF16, AMX) measured 1.9x faster per batch; elsewhere slower. "
                                       "placerec bench does not measure training: try both.")] = False,
    gaps: Annotated[str, typer.Option(help="Pair each sweep with these next ones (the paper: 1,2,3).")] = "1,2,3",
    reverse: Annotated[bool, typer.Option(help="Also every pair in reverse order (the inverse motion).")] = True,
    conv: Annotated[str, typer.Option(help="Widths of the 4 convolutions.")] = "32,32,64,64",
    fc: Annotated[str, typer.Option(help="Fully connected widths (the paper: 256,128,32 or 128,64,16).")
                  ] = "256,128,32",
    autoencoder_epochs: Annotated[int, typer.Option(min=0, help="Pretrain the convolutions as an autoencoder "
                                                    "first, this many epochs.")] = 0,
    align: Annotated[bool, typer.Option(help="Not in the paper: turn the second sweep onto the first by "
                                        "cross-correlation over azimuth; the network learns the translation and the "
                                        "rest of the turn (--no-align --no-calibrate: the paper's).")] = True,
    calibrate: Annotated[bool, typer.Option(help="Not in the paper: rescale the predicted dx, dy by factors fitted "
                                            "on the validation pairs (a squared loss learns steps that are too "
                                            "short where the sweeps hide them).")] = True,
    turn_weight: Annotated[float, typer.Option(min=0.0, help="Not in the paper: the turn's weight in the loss "
                                               "(dx, dy: 1; RESULTS section 6).")] = 0.1,
    seed: Annotated[int, typer.Option()] = 0,
    resume: Annotated[bool, typer.Option(help="Continue the interrupted run (OUT.last.pt).")] = False,
    overwrite: OverwriteRun = False,
    quiet: Quiet = False,
) -> None:
    """Train the odometry CNN on pairs of consecutive LiDAR sweeps with ground-truth poses."""
    _setup(quiet)
    from placerec.odometry.lidar import OdometrySpec, train_odometry
    from placerec.training.trainer import OptimConfig

    spec = OdometrySpec(conv=_ints(conv, "conv"), fc=_ints(fc, "fc"), gaps=_ints(gaps, "gaps"), reverse=reverse,
                        autoencoder_epochs=autoencoder_epochs, align=align, calibrate=calibrate,
                        turn_weight=turn_weight)
    optim = OptimConfig(epochs=epochs, lr=lr, batch=batch, seed=seed, optimizer="adam", step=step or None, gamma=gamma,
                        bf16=bf16)
    train_odometry(sequences, out, spec, optim,
                   val_sequences=val, resume=resume, overwrite=overwrite)
    typer.echo(f"{out}: lidar odometry model; log {out.with_suffix('.log.csv')}, plot {out.with_suffix('.png')}")


@odometry_app.command("run")
@user_errors
def odometry_run(
    sequences: Annotated[Path, typer.Argument(help="Sequence manifest with a lidar column.")],
    model: Annotated[Optional[Path], typer.Option(help="Odometry model (placerec odometry train); without it, "
                                                  "ICP only.")] = None,
    icp: Annotated[bool, typer.Option("--icp", help="Also run ICP scan matching on the same pairs.")] = False,
    out: Annotated[Optional[Path], typer.Option("--out", help="Write the manifest again with the LiDAR odometry "
                                                "(the CNN's with --model, else ICP's) as x_odom,y_odom,heading_odom "
                                                "(replacing any wheel odometry; placerec track uses it) and the "
                                                "steps lidar_dx (forward), lidar_dy (left), lidar_dheading.")] = None,
    symmetric: Annotated[bool, typer.Option("--symmetric/--one-way", help="The CNN estimates each pair both ways "
                                            "(a -> b and b -> a, inverted) and takes the mean: twice the network "
                                            "time, less error.")] = True,
    fp32: Annotated[bool, typer.Option("--fp32", help="Run the CNN in float32 only (by default it also tries "
                                       "bf16 and keeps it where it is faster here and agrees with float32 to 1% of the "
                                       "target scale, a few mm).")] = False,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing --out file.")] = False,
    as_json: Annotated[bool, typer.Option("--json")] = False,
    quiet: Quiet = False,
) -> None:
    """Estimate the motion between consecutive sweeps; with ground truth in the manifest, report the errors."""
    _setup(quiet)
    from placerec.odometry.lidar import format_odometry_report, run_odometry

    rep = run_odometry(model, sequences, out, icp=icp, symmetric=symmetric, fp32=fp32, overwrite=overwrite)
    typer.echo(dumps(rep) if as_json else format_odometry_report(rep))
