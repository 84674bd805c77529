"""``placerec query``, ``evaluate``, ``track`` and ``serve``: answers, reports, tracks and a query service
for any target (an index, a checkpoint, a sensor model or index; :mod:`placerec.apps.targets`)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Any, Optional

import typer
import typer.core

from placerec.cli.common import (
    Backend,
    Batch,
    Bf16,
    EngineOpt,
    Every,
    Features,
    Foxglove,
    Fps,
    GpusPerWorker,
    K,
    NoCache,
    QueryGeometry,
    Quiet,
    RayAddress,
    Rerun,
    SearchParams,
    SkipBad,
    Split,
    UseSensors,
    Workers,
    app,
    echo_table,
    embed_options,
    given,
    or_default,
    parse_geometry,
    setup,
    user_errors,
)
from placerec.core.errors import OptionError
from placerec.core.io import dumps

# SeqConfig.length (not imported: the tracking modules load torch); tests/test_track.py checks they agree
SEQ_LENGTH = 20


@app.command("query")
@user_errors
def query(
    target: Annotated[Path, typer.Argument(help="An index directory, a classify/regress checkpoint, a sensor model or "
                                           "an index of sensor embeddings.")],
    images: Annotated[list[str], typer.Argument(help="Query image(s) or video file(s), or one camera (a device "
                                                 "index such as 0, or a stream URL: answered frame by frame "
                                                 "until Ctrl-C); for a sensor model or index, manifest(s) of "
                                                 "sensor readings.")],
    k: K = 5,
    threshold: Annotated[Optional[float], typer.Option(
        help="L2 distance above which the answer is 'unknown place'.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="One JSON object per image.")] = False,
    rotations: QueryRotations = None,
    search_params: SearchParams = None, geometry: QueryGeometry = None, sensors: UseSensors = None,
    skip_bad: Annotated[bool, typer.Option("--skip-bad", help="Answer the good images and skip (with a warning) "
                                           "those that cannot be used: unreadable, or another frame size. Sensor "
                                           "manifests: skip bad rows, and count bad readings as missing.")] = False,
    bf16: Bf16 = False, backend: Backend = "auto", every: Every = 1, fps: Fps = None,
    pairs: Annotated[Optional[Path], typer.Option(help="Also write hloc's retrieval pairs to FILE: one 'query "
                                                       "reference' line per shortlisted reference (--k of them), "
                                                       "names relative to each side's image root.")] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an earlier --pairs file.")] = False,
    quiet: Quiet = False,
) -> None:
    """Where was each IMAGE taken? Prints the neighbours and the voted answer (images cropped with
    --geometry, else the index's or checkpoint's recorded geometry). A video's frames are answered as
    images named VIDEO#t=SECONDS; a camera's as they come. A sensor model or an index of sensor
    embeddings takes manifests of sensor readings instead of images: one answer per row."""
    setup(quiet or as_json)
    from contextlib import ExitStack

    from placerec.apps.targets import open_localizer
    from placerec.data.video import check_thinning, is_camera, is_source, is_video

    check_thinning(every, fps)
    cameras = [p for p in images if is_camera(p)]  # a URL kept as typed: a Path would fold its '//'
    paths = [Path(p) for p in images if not is_camera(p)]
    if cameras and len(images) > 1:
        raise OptionError(f"{cameras[0]}: a camera is answered alone, frame by frame; query it without other inputs")
    if pairs is not None and any(is_source(p) for p in images):
        raise OptionError("--pairs names image files for hloc to read: ingest the video first (placerec ingest VIDEO "
                          "--out DIR) and query its frames")
    pairs_out = _claim_pairs(pairs, [target, *paths], overwrite)
    loc = open_localizer(target, k=k, options=embed_options(0, 32, bf16, True, False, backend), threshold=threshold,
                         search_params=search_params, rotations=rotations, geometry=parse_geometry(geometry),
                         sensors=_use(sensors))
    if cameras:
        _stream(loc, cameras[0], every, fps, as_json, track=False, rotations=rotations)
        return
    with ExitStack() as stack:
        files: list[str | Path] = []
        names: dict[str, str] = {}
        for p in paths:
            if is_video(p):
                from placerec.apps.stream import video_frames

                manifest, frame_names, _ = stack.enter_context(video_frames(p, every, fps))
                files += [Path(f) for f in frame_names if Path(f).is_absolute()]
                names.update(frame_names)
            else:
                files.append(p)
        results = loc.query(files, skip_bad=skip_bad)
        if pairs_out is not None:
            from placerec.inference.pairs import write_pairs

            write_pairs(pairs_out, loc, results)
        for res in results:
            res.query = names.get(res.query, res.query)
    _wrote(None, pairs_out)
    if as_json:
        for res in results:
            typer.echo(dumps(res.to_dict()))
    elif loc.inputs == "readings":
        _print_readings(loc, results)
    else:
        _print_images(loc, results)


DEFAULT_VELOCITY = "0.5:2"


def _thinned_velocity(velocity: str | None, thinning: float) -> str:
    """Sequence matching's --velocity for frames thinned by ``thinning`` (source frames between kept ones):
    the default range scaled with it, since each kept frame is that many source frames along the route
    (logged); a range the user gave (``velocity`` not None) is theirs, as typed."""
    if velocity is not None:
        return velocity
    if thinning < 1.05:
        return DEFAULT_VELOCITY
    lo, hi = (float(v) * thinning for v in DEFAULT_VELOCITY.split(":"))
    scaled = f"{lo:.3g}:{hi:.3g}"
    import logging

    logging.getLogger("placerec").info("frames thinned %.3gx: sequence matching expects %s reference frames per "
                                       "frame (--velocity to choose)", thinning, scaled)
    return scaled


def _claim_pairs(pairs: Path | None, inputs: list[Path], overwrite: bool) -> Path | None:
    """--pairs FILE under the write rule, before anything is embedded."""
    if pairs is None:
        return None
    from placerec.inference.pairs import claim_pairs

    claim_pairs(pairs, inputs, overwrite)
    return pairs


def _stream(loc: Any, source: str | Path, every: int, fps: float | None, as_json: bool, track: bool,
            rotations: int | None = None, viewer: Any = None, **trackers: Any) -> None:
    """Answer a camera's (or, for serve, any source's) frames as they come, one line each, until it
    ends or Ctrl-C; a line is flushed at once so a pipe sees it."""
    from placerec.apps.serve import Server
    from placerec.apps.stream import stream

    srv = Server(loc, track=track, rotations=rotations, viewer=viewer, **trackers)
    n = 0
    try:
        for res in stream(srv, source, every, fps):
            n += 1
            if as_json or "error" in res:
                typer.echo(dumps(res), err="error" in res and not as_json)
                continue
            a = res["answer"]
            status = ("  lost" if a.get("lost") else "  tracking") if track else ""
            label = "unknown place" if a.get("unknown") else (a.get("label") or "")
            typer.echo(f"{res['query']}  {label}{_xy(a.get('x'), a.get('y'))}  "
                       f"confidence={_f(a.get('confidence'))}{status}  ({res['ms']:.0f} ms)")
    except KeyboardInterrupt:
        typer.echo(f"stopped by Ctrl-C after {n} frames", err=True)
        return
    typer.echo(f"{source}: {n} frames answered", err=True)


def _answer_text(a: Any) -> tuple[str, str]:
    label = "unknown place" if a.unknown else (a.label or "")
    return label, f"{a.confidence:.2f}" if a.confidence == a.confidence else "n/a"  # a regressor has none


def _print_images(loc: Any, results: list[Any]) -> None:
    for res in results:
        typer.echo(f"\n{res.query}")
        if loc.mode == "retrieval":
            ranked = any("local_matches" in n for n in res.neighbors)  # re-ranked: the order's own key
            rows = [[str(n["rank"]), str(n["path"]), f"{n['distance']:.4f}"]
                    + ([_f(n.get("local_matches"))] if ranked else [])
                    + [str(n.get("cell") or ""), str(n.get("section") or ""), _f(n["x"]), _f(n["y"])]
                    for n in res.neighbors]
            header = ["rank", "reference", "distance", *(["local matches"] if ranked else []), "cell", "section",
                      "x", "y"]
            place = ("cell", "section", "x", "y")  # shown where some candidate has one
            keep = [j for j, h in enumerate(header) if h not in place or any(r[j] for r in rows)]
            echo_table([[r[j] for j in keep] for r in rows], [header[j] for j in keep])
        elif res.neighbors:
            echo_table([[str(c["rank"]), c["label"], f"{c['probability']:.3f}", _f(c["x"]), _f(c["y"])]
                         for c in res.neighbors], ["rank", loc.label_kind, "probability", "x", "y"])
        label, conf = _answer_text(res.answer)
        a = res.answer
        heading = "" if a.heading is None else (
            f"  heading={a.heading:.1f}{' (relative to the reference)' if a.heading_relative else ''} "
            f"(confidence {a.heading_confidence:.2f})")
        typer.echo(f"answer: {label}{_xy(a.x, a.y)}  confidence={conf}{heading}")


def _print_readings(loc: Any, results: list[Any]) -> None:
    """One table per manifest of readings: a row's sensors used and its answer."""
    by_manifest: dict[str, list[list[str]]] = {}
    for res in results:
        label, conf = _answer_text(res.answer)
        by_manifest.setdefault(res.extra["manifest"], []).append(
            [res.query, "+".join(res.extra["used"]) or "none", label, _f(res.answer.x), _f(res.answer.y), conf])
    for m, rows in by_manifest.items():
        typer.echo(f"\n{m}")
        echo_table(rows, ["row", "sensors used", loc.label_kind if loc.mode != "regress" else "answer", "x", "y",
                           "confidence"])


def _use(sensors: str | None) -> tuple[str, ...] | None:
    from placerec.sensors.data import parse_sensors

    return None if sensors is None else parse_sensors(sensors)


def _wrote(rerun: str | None, also: Path | None = None) -> None:
    """Say where a --rerun FILE.rrd and another file (--pairs, --foxglove) went (on stderr: stdout may be a
    JSON stream)."""
    if rerun is not None and str(rerun).endswith(".rrd"):
        typer.echo(f"wrote {rerun}", err=True)
    if also is not None:
        typer.echo(f"wrote {also}", err=True)


def _f(v: float | None) -> str:
    return "" if v is None or v != v else f"{v:.3f}"


def _xy(x: float | None, y: float | None) -> str:
    """``  x=.. y=..`` of an answer, nothing where its places have no position (cells or sections only)."""
    return "" if not _f(x) and not _f(y) else f"  x={_f(x)} y={_f(y)}"


def _check_evaluate_modes(engine: str, compare: str | None, track: bool, tune: Path | None) -> None:
    """Refuse option mixes evaluate cannot run, before anything loads."""
    if engine != "local" and (compare is not None or track):
        raise OptionError(f"--engine {engine} embeds the queries of a plain evaluate; --compare and --track run "
                          "locally (drop --engine)")
    if tune is not None and compare is None:
        raise OptionError("--tune chooses among --compare's variants; add --compare KEY=V1,V2 or drop --tune")


@app.command("evaluate")
@user_errors
def evaluate(
    target: Annotated[Path, typer.Argument(help="An index directory, a classify/regress checkpoint, a sensor model or "
                                           "an index of sensor embeddings.")],
    query_manifest: Annotated[Path, typer.Argument(help="Manifest CSV of labelled query images, or a benchmark "
                                                   "folder: VPR-Bench (positives: its ground_truth_new.npy) or "
                                                   "VPR-methods (positives: radius:25).")],
    positives: Annotated[Optional[str], typer.Option(help="cell, section, grid:SIZE or radius:R (metres) (default: "
                                                   "a benchmark folder's own ground truth; else the label the index, "
                                                   "checkpoint or sensor model votes on).")] = None,
    k: Annotated[Optional[int], typer.Option("--k", min=1, help="Neighbours that vote (default 5; 10 with --track).")
                 ] = None,
    out: Annotated[Optional[Path], typer.Option("--out", help="Report folder (JSON, CSV, PNG plots): a new folder, "
                                                "or an earlier report with --overwrite.")] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace the earlier report in --out.")] = False,
    threshold: Annotated[Optional[float], typer.Option(help="Unknown-place L2 distance threshold.")] = None,
    latency_samples: Annotated[Optional[int], typer.Option(
        min=0, help="Queries timed one by one at batch 1 (default 20).")] = None,
    rotations: QueryRotations = None,
    track: Annotated[bool, typer.Option("--track", help="QUERY_MANIFEST holds sequences of frames: track them "
                                        "(placerec track) and report per-frame accuracy, error percentiles, "
                                        "first fix, kidnap recovery and a trajectory plot.")] = False,
    method: Method = "auto", particles: Particles = 1000, length: SeqLength = SEQ_LENGTH, velocity: Velocity = None,
    causal: Annotated[bool, typer.Option("--causal", help="--track with seqslam: score the answers a robot gets "
                                         "online (from the frames up to each one) instead of the smoothed ones "
                                         "(which use the frames after it too).")] = False,
    no_odometry: NoOdometry = False, rate: Rate = 10.0,
    search_params: SearchParams = None,
    split: Split = None,
    workers: Workers = 2, batch: Batch = 32, bf16: Bf16 = False, no_cache: NoCache = False,
    skip_bad: SkipBad = False, backend: Backend = "auto", features: Features = None, geometry: QueryGeometry = None,
    sensors: UseSensors = None, rerun: Rerun = None, quiet: Quiet = False,
    engine: EngineOpt = "local", ray_address: RayAddress = None, gpus_per_worker: GpusPerWorker = 0.0,
    pairs: Annotated[Optional[Path], typer.Option(help="Also write hloc's retrieval pairs of every query to FILE "
                                                       "(as query --pairs; query names relative to the query "
                                                       "manifest's folder).")] = None,
    compare: Annotated[Optional[str], typer.Option(
        help="Compare preprocessing choices on these queries: KEY=V1,V2[;KEY=...] with KEY model, pooling "
             "(avg, gem), descriptor (e.g. mb5+mb6:3x3,global), photometric (e.g. model,imagenet,standardise,clahe), "
             "size (pixels), rerank (candidates re-ranked by local matches, 0: none) or geometry "
             "(circle|frame|equirect|perspective|catadioptric, '|' between values); an index of the same "
             "references is built for each (at most 8) and the best is named.")
                       ] = None,
    tune: Annotated[Optional[Path], typer.Option(
        help="With --compare: choose the best on these other labelled queries (a manifest: its split=tune rows "
             "where it has a split column, else all), and only score QUERY_MANIFEST. Without it the best is "
             "chosen on the queries it is scored on, which flatters it.")] = None,
) -> None:
    """recall@k, voted accuracy, metric error and latency of QUERY_MANIFEST against INDEX_DIR (queries cropped
    with --geometry, else camera.json beside the query manifest, else the index's or checkpoint's geometry)."""
    setup(quiet)
    from placerec.evaluation.evaluate import format_summary

    _check_evaluate_modes(engine, compare, track, tune)
    if compare is not None:
        from placerec.evaluation.compare import compare as run_compare
        from placerec.evaluation.compare import format_compare

        flags = given(track=track, out=out is not None, geometry=geometry is not None, rerun=rerun is not None,
                      features=features is not None, threshold=threshold is not None, pairs=pairs is not None,
                      rotations=rotations is not None, sensors=sensors is not None,
                      search_params=search_params is not None, latency_samples=latency_samples is not None)
        if target.is_file():
            raise OptionError(f"--compare varies an image index: {target} is a checkpoint; build an index of it "
                              f"(placerec index build MANIFEST --model {target} --out INDEX) and compare that")
        if flags:
            raise OptionError(f"--compare ranks its variants by recall alone (no report folder, timing, tracking or "
                              f"sensors): drop {', '.join(flags)}")
        rows = run_compare(target, query_manifest, compare, split=split, k=or_default(k, 5), positives=positives,
                           options=embed_options(workers, batch, bf16, no_cache, skip_bad, backend), tune=tune)
        typer.echo(format_compare(rows))
        return

    if track:
        from placerec.apps.targets import open_localizer
        from placerec.evaluation.viewer import ViewerTarget
        from placerec.tracking.report import format_track_summary
        from placerec.tracking.track import TRACK_ROTATIONS, evaluate_track

        flags = given(split=split is not None, features=features is not None, threshold=threshold is not None,
                      positives=positives is not None, latency_samples=latency_samples is not None,
                      sensors=sensors is not None, pairs=pairs is not None)
        if flags:  # a track report scores the frames' positions; it times and filters nothing of these
            raise OptionError(f"{', '.join(flags)} {'does' if len(flags) == 1 else 'do'} not apply to --track")
        loc = open_localizer(target, k=or_default(k, 10), search_params=search_params,
                             options=embed_options(workers, batch, bf16, no_cache, skip_bad, backend),
                             geometry=parse_geometry(geometry))
        report = evaluate_track(loc, query_manifest, method, out, geometry is not None, overwrite=overwrite,
                                rotations=rotations or TRACK_ROTATIONS, use_odometry=not no_odometry,
                                rerun=ViewerTarget.parse(rerun),
                                **_trackers(particles, length, rate, velocity or DEFAULT_VELOCITY, offline=not causal))
        typer.echo(format_track_summary(report))
        if out is not None:
            typer.echo(f"report: {out}")
        _wrote(rerun)
        return
    from placerec.apps.targets import evaluate_target
    from placerec.evaluation.viewer import ViewerTarget
    from placerec.sensors.query import format_sensor_report

    report = evaluate_target(target, query_manifest, embed_options(workers, batch, bf16, no_cache, skip_bad, backend,
                                                                 features, engine, ray_address, gpus_per_worker),
                             positives=positives, k=or_default(k, 5), out_dir=out, overwrite=overwrite,
                             latency_samples=or_default(latency_samples, 20), split=split, threshold=threshold,
                             search_params=search_params, geometry=parse_geometry(geometry), rotations=rotations,
                             sensors=_use(sensors), rerun=ViewerTarget.parse(rerun), pairs=pairs)
    typer.echo(format_sensor_report(report) if "cases" in report else format_summary(report))
    if out is not None:
        typer.echo(f"report: {out}")
    _wrote(rerun, pairs)


Method = Annotated[str, typer.Option(help="auto (the filter where the frames have odometry; without, seqslam "
                                          "along an index of a recorded route, else the filter's speed prior), filter "
                                          "(particle filter over x,y,heading) or seqslam (sequence matching, no "
                                          "odometry: along the route where the references are one, else over "
                                          "the places).")]


TrackRotations = Annotated[Optional[int], typer.Option(
    "--rotations", min=1, max=36, help="Yaw rotations each frame is matched at (default 8: the robot drives both ways "
                                       "and turns while the references face one way).")]
QueryRotations = Annotated[Optional[int], typer.Option(
    "--rotations", min=1, max=36, help="Yaw views of each query (default: an index's own, from meta.json; 1 for a "
                                       "checkpoint; with --track 8). An index keeps each reference's nearest view "
                                       "(its turn is the heading); a classifier or regressor averages its outputs "
                                       "over the views (it has no heading to find).")]


Tum = Annotated[Optional[Path], typer.Option(
    "--tum", help="Also write the trajectory as a TUM file (evo's format: timestamp x y z qx qy qz qw; lost frames "
                  "left out) and the ground truth beside it as NAME.truth.tum where the frames have x,y; one file "
                  "per sequence (NAME.SEQ.tum) when there are several.")]


Particles = Annotated[int, typer.Option(min=10, help="Particles of the filter.")]


SeqLength = Annotated[int, typer.Option("--length", min=1, help="seqslam over places: frames matched (L); along "
                                                               "a route the matcher keeps its whole past instead.")]
Velocity = Annotated[Optional[str], typer.Option(
    "--velocity", help="seqslam along a route: slowest and fastest speed, MIN:MAX reference frames per frame "
                       "(0: standing still; a query driven at half the references' speed is 0.5). Default 0.5:2, "
                       "scaled by the thinning of --every/--fps.")]


NoOdometry = Annotated[bool, typer.Option("--no-odometry", help="Ignore odometry columns (the filter keeps a "
                                                                "speed prior; --method auto matches sequences along "
                                                                "an index of a recorded route).")]


Rate = Annotated[float, typer.Option(min=0.001, help="Frames per second where the manifest has no timestamp.")]


def _trackers(particles: int, length: int, rate: float, velocity: str = "0.5:2",  # type: ignore[no-untyped-def]
              offline: bool = False):
    from placerec.tracking.filter import FilterConfig
    from placerec.tracking.seqmatch import SeqConfig

    lo, sep, hi = velocity.partition(":")
    try:
        ratios = (float(lo), float(hi if sep else lo))
    except ValueError:
        raise OptionError(f"--velocity {velocity!r}: expected MIN:MAX reference frames per frame, e.g. 0.5:2") from None
    seq_cfg = SeqConfig(length=length, rate=rate, ratios=ratios, offline=offline)
    seq_cfg.check()  # whichever tracker runs: a bad --velocity is refused before anything is embedded
    return {"filter_cfg": FilterConfig(particles=particles), "seq_cfg": seq_cfg, "rate": rate}


@app.command("track")
@user_errors
def track_cmd(
    target: Annotated[Path, typer.Argument(help="An index directory of images, or a classify checkpoint.")],
    frames: Annotated[str, typer.Argument(help="Manifest CSV of frames in order (sequence, timestamp and "
                                                "odometry columns used where present), an image folder, a video "
                                                "file, or a camera (a device index such as 0, or a stream URL: "
                                                "tracked live until Ctrl-C).")],
    method: Method = "auto", k: Annotated[int, typer.Option("--k", min=1, help="Candidates per frame.")] = 10,
    rotations: TrackRotations = None, particles: Particles = 1000, length: SeqLength = SEQ_LENGTH,
    velocity: Velocity = None, no_odometry: NoOdometry = False, rate: Rate = 10.0,
    as_json: Annotated[bool, typer.Option("--json", help="One JSON object per frame.")] = False,
    tum: Tum = None, rerun: Rerun = None,
    overwrite: Annotated[bool, typer.Option(help="Replace earlier --tum, --rerun or --foxglove files.")] = False,
    geometry: QueryGeometry = None, skip_bad: SkipBad = False, bf16: Bf16 = False, backend: Backend = "auto",
    every: Every = 1, fps: Fps = None, foxglove: Foxglove = None, quiet: Quiet = False,
) -> None:
    """Localise a robot over FRAMES: per frame the tracked place, x, y, confidence and whether it is lost,
    beside the single-image answer. A video's frames are tracked with the container's times (named
    VIDEO#t=SECONDS); a camera's as they come, by serve --track's causal tracker."""
    setup(quiet or as_json)
    from contextlib import ExitStack

    from placerec.apps.targets import open_localizer
    from placerec.data.video import check_thinning, is_camera, is_video
    from placerec.evaluation.foxglove import FoxgloveTarget
    from placerec.evaluation.viewer import ViewerTarget, open_viewer
    from placerec.tracking.track import TRACK_ROTATIONS, track_frames

    check_thinning(every, fps)
    view, fox = ViewerTarget.parse(rerun), FoxgloveTarget.parse(foxglove)
    loc = open_localizer(target, k=k, options=embed_options(0, 32, bf16, True, False, backend),
                         geometry=parse_geometry(geometry))
    if is_camera(frames):
        trackers = _trackers(particles, length, rate, _thinned_velocity(velocity, every))
        if tum is not None:
            raise OptionError("--tum writes a finished track: record the camera to a video (or placerec ingest it) "
                              "and track that, or use --rerun FILE.rrd to keep a live run")
        for v in (view, fox):
            if v is not None:
                v.claim([target], overwrite)
        with open_viewer(view, f"placerec track {frames}", fox) as viewer:
            _stream(loc, frames, every, fps, as_json, track=True, rotations=rotations, viewer=viewer, method=method,
                    **trackers)
        _wrote(rerun, fox.file if fox is not None else None)
        return
    names: dict[str, str] = {}
    source: str | Path = Path(frames)
    with ExitStack() as stack:
        thinning = 1.0
        if is_video(frames):
            from placerec.apps.stream import video_frames

            source, names, summary = stack.enter_context(video_frames(frames, every, fps))
            thinning = summary["spacing"]
        elif every != 1 or fps is not None:
            raise OptionError("--every and --fps thin a video's or a camera's frames; thin a manifest's rows "
                              "before tracking it")
        trackers = _trackers(particles, length, rate, _thinned_velocity(velocity, thinning))
        results, written = track_frames(loc, source, method, geometry is not None, skip_bad, tum, view, overwrite,
                                        fox, rotations=rotations or TRACK_ROTATIONS, use_odometry=not no_odometry,
                                        title=f"placerec track {frames}", **trackers)
    for r in results:
        r.query = names.get(r.query, r.query)
    rows = []
    for r in results:
        if as_json:
            typer.echo(dumps(r.to_dict()))
            continue
        f = r.fix
        rows.append([r.sequence, r.query, f.label or "", _f(f.x), _f(f.y), _f(f.heading), f"{f.confidence:.2f}",
                     "lost" if f.lost else "tracking", str(r.single.get("label") or "")])
    if not as_json:
        echo_table(rows, ["sequence", "frame", loc.label_kind, "x", "y", "heading", "confidence", "status",
                          "single image"])
    for out in written:
        typer.echo(f"wrote {out}", err=True)


@app.command("serve")
@user_errors
def serve_cmd(
    target: Annotated[Path, typer.Argument(help="An index directory of images, or a classify checkpoint.")],
    track: Annotated[bool, typer.Option("--track", help="Keep a tracker between requests (--method; odometry "
                                        "dx,dy,dheading in each JSON request for the filter).")] = False,
    method: Annotated[str, typer.Option(help="With --track: auto (seqslam for an index of a recorded route, its "
                                             "requests' odometry unused; else the filter: the requests' "
                                             "dx/dy/dheading where given, else its speed prior), filter or "
                                             "seqslam.")] = "auto",
    velocity: Velocity = None, length: SeqLength = SEQ_LENGTH,
    k: Annotated[Optional[int], typer.Option("--k", min=1, help="Neighbours that vote (default 5, as query) or, "
                                             "with --track, candidates per frame (default 10).")] = None,
    rotations: QueryRotations = None, particles: Particles = 1000, rate: Rate = 10.0,
    geometry: QueryGeometry = None, bf16: Bf16 = False, backend: Backend = "auto",
    rerun: Annotated[Optional[str], typer.Option(
        "--rerun", help="With --track: record every tracked frame for the Rerun viewer (the [viz] extra): FILE.rrd "
                        "(written when standard input ends), spawn, or a running viewer's "
                        "rerun+http://HOST:PORT/proxy to watch the robot live.")] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an earlier --rerun or --foxglove file.")] = False,
    quiet: Quiet = False,
    engine: Annotated[str, typer.Option(
        "--engine", help="local, or ray: the index's shards (index build --engine ray) held one per Ray actor, "
                         "their top-k merged, for a map too big for one machine's memory.")] = "local",
    ray_address: RayAddress = None,
    frames: Annotated[Optional[str], typer.Option(
        "--frames", help="Answer the frames of a video file or a camera (a device index such as 0, or a stream "
                         "URL) as they are decoded, instead of requests on standard input.")] = None,
    every: Every = 1, fps: Fps = None, foxglove: Foxglove = None,
) -> None:
    """Answer image paths (or JSON requests) from standard input, one JSON line each on standard output,
    with the model and index loaded once: for a robot that asks many times a second. With --frames, the
    frames of a video or camera instead (dt from their times). Notes (which tracker runs) go to standard
    error."""
    setup(quiet)
    from placerec.apps.serve import Server
    from placerec.apps.targets import open_localizer
    from placerec.core.engine import session
    from placerec.evaluation.viewer import ViewerTarget, open_viewer

    options = embed_options(0, 1, bf16, True, False, backend, engine=engine, ray_address=ray_address)
    if options.engine.is_ray:
        from placerec.index.store import recorded_shards

        if not recorded_shards(target):
            raise OptionError(f"{target}: has no shards to serve on Ray (built in one process, or not an index "
                              "directory); rebuild it with placerec index build --engine ray, or drop --engine")
    from placerec.evaluation.foxglove import FoxgloveTarget

    view, fox = ViewerTarget.parse(rerun), FoxgloveTarget.parse(foxglove)
    if (view is not None or fox is not None) and not track:
        raise OptionError(f"{'--rerun' if view is not None else '--foxglove'} records a tracked robot: add --track "
                          "(placerec evaluate --rerun records single images)")
    if method != "auto" and not track:
        raise OptionError(f"--method {method} chooses a tracker: add --track, or drop --method (without --track "
                          "each request is answered alone)")
    from placerec.data.video import check_thinning, is_source

    check_thinning(every, fps)
    if frames is not None and not is_source(frames):
        raise OptionError(f"--frames {frames}: not a video file (.mp4, .mkv, .avi, ...) or a camera (a device index "
                          "or a stream URL); send image paths on standard input instead")
    if frames is None and (every != 1 or fps is not None):
        raise OptionError("--every and --fps thin the frames of --frames VIDEO_OR_CAMERA: add it, or drop them")
    for v in (view, fox):
        if v is not None:
            v.claim([target], overwrite)
    with session(options.engine), open_viewer(view, f"placerec serve --track {target}", fox) as viewer:
        loc = open_localizer(target, k=k or (10 if track else 5), options=options, geometry=parse_geometry(geometry))
        trackers = _trackers(particles, length, rate, _thinned_velocity(velocity, every))
        if frames is not None:
            _stream(loc, Path(frames) if not frames.isdigit() and "://" not in frames else frames,  # type: ignore[arg-type]
                    every, fps, True, track=track, rotations=rotations, viewer=viewer, method=method, **trackers)
        else:
            srv = Server(loc, track=track, rotations=rotations, rate=rate,
                         filter_cfg=trackers["filter_cfg"], method=method, seq_cfg=trackers["seq_cfg"], viewer=viewer)
            srv.run(sys.stdin, sys.stdout)
    _wrote(rerun, fox.file if fox is not None else None)
