"""``placerec synth``, ``ingest`` and ``embed``: the built-in data, other formats in, embeddings out."""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer
import typer.core

from placerec.cli.common import (
    Backend,
    Batch,
    Bf16,
    EngineOpt,
    Geometry,
    GpusPerWorker,
    Overwrite,
    Quiet,
    RayAddress,
    SkipBad,
    Split,
    Workers,
    app,
    embed_app,
    embed_options,
    parse_geometry,
    setup,
    synth_app,
    user_errors,
)
from placerec.core.errors import OptionError
from placerec.core.io import dumps


@app.command("ingest")
@user_errors
def ingest_cmd(
    source: Annotated[Path, typer.Argument(help="A ROS 1 bag (.bag) or ROS 2 bag folder; a video file (.mp4, .mkv, "
                                                ".avi, ...); or a COLMAP sparse model (images.txt/.bin, or its "
                                                "project with sparse/0) or a kapture folder, for reference poses.")],
    out: Annotated[Path, typer.Option("--out", help="New folder for manifest.csv (and frames/ of a bag or video).")],
    image_topic: Annotated[Optional[str], typer.Option(help="A bag's sensor_msgs/Image or CompressedImage "
                                                            "topic (required for a bag).")] = None,
    odom_topic: Annotated[Optional[str], typer.Option(help="A bag's nav_msgs/Odometry topic (x_odom, y_odom, "
                                                           "heading_odom per frame).")] = None,
    every: Annotated[int, typer.Option(min=1, help="A bag or video: keep every N-th frame.")] = 1,
    fps: Annotated[Optional[float], typer.Option(min=0.001, help="A video: keep F frames a second of its clock "
                                                 "(instead of --every).")] = None,
    sequence: Annotated[Optional[str], typer.Option(help="Sequence name (default: the bag's or video's name).")] = None,
    images: Annotated[Optional[Path], typer.Option(help="A COLMAP model or kapture folder: the folder its image "
                                                        "names are relative to (default: the project's images/; "
                                                        "kapture's sensors/records_data/).")] = None,
    up: Annotated[str, typer.Option(help="A COLMAP or kapture model: its up axis (+z, -y, ...), or auto: the "
                                         "plane through the camera centres.")] = "auto",
    overwrite: Annotated[bool, typer.Option(help="Replace an earlier ingest in --out.")] = False,
    quiet: Quiet = False,
) -> None:
    """Other formats in, as a manifest: a bag's or a video's frames (with times and odometry) that placerec
    track reads, or a 6-DoF model's posed images (x, y, heading on the plane the robot drives) that placerec
    index build takes as references."""
    setup(quiet)
    from placerec.data import ingest as I
    from placerec.data.poses import colmap_model_dir, is_kapture
    from placerec.data.video import is_video

    given = [n for n, v in (("--image-topic", image_topic), ("--odom-topic", odom_topic)) if v is not None]
    if is_video(source) or colmap_model_dir(source) is not None or is_kapture(source):
        if given:
            raise OptionError(f"{given[0]} is for a ROS bag; {source} is a "
                              f"{'video' if is_video(source) else 'reconstruction'}: drop it")
    if is_video(source):
        s = I.ingest_video(source, out, every=every, fps=fps, sequence=sequence, overwrite=overwrite)
        typer.echo(f"{out}: {s['frames']} frames over {s['seconds']:.1f} s (manifest.csv)")
        return
    if fps is not None:
        raise OptionError(f"--fps thins a video's frames; {source} is not a video file (use --every for a bag)")
    if colmap_model_dir(source) is not None or is_kapture(source):
        s = I.ingest_poses(source, out, images=images, up=up, overwrite=overwrite)
        m = s["map_frame"]
        typer.echo(f"{out}: {s['frames']} posed images of the {s['kind']} model (manifest.csv); up: {m['how']['up']}; "
                   f"heading from {m['heading_from']} (ingest.json)")
        return
    if image_topic is None:
        raise OptionError(f"{source}: a ROS bag needs --image-topic (a video, a COLMAP model or a kapture folder "
                          "need none)")
    s = I.ingest(source, out, image_topic, odom_topic, every=every, sequence=sequence, overwrite=overwrite)
    odo = f", odometry from {s['odometry_messages']} messages" if odom_topic else ""
    typer.echo(f"{out}: {s['frames']} frames over {s['seconds']:.1f} s{odo} (manifest.csv)")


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
    engine: EngineOpt = "local", ray_address: RayAddress = None, gpus_per_worker: GpusPerWorker = 0.0,
) -> None:
    """Embed the images of MANIFEST into the features folder OUT: images already there (same file content)
    are reused, the rest embedded and appended as a new shard. index build, index add and evaluate read
    it with --features."""
    setup(quiet)
    from placerec.inference.embed import write_features

    r = write_features(manifest, out, model=model, options=embed_options(workers, batch, bf16, True, skip_bad, backend,
                                                                       engine=engine, ray_address=ray_address,
                                                                       gpus_per_worker=gpus_per_worker),
                       geometry=parse_geometry(geometry), weights=weights, input_size=size, split=split)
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
    setup(True)
    from placerec.inference.features import FeatureStore

    s = FeatureStore.open(features).info()
    if as_json:
        typer.echo(dumps(s, indent=2))
        return
    for k, v in s.items():
        typer.echo(f"{k:18s} {json.dumps(v) if isinstance(v, dict) else v}")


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
    tuning_days: Annotated[int, typer.Option(min=0, help="Days of robot queries apart from the test sweeps "
                                             "(split=tune, tune_TT/; with --sequences, as many drives on them in "
                                             "tune_sequences/): to choose defaults and calibrate a fusion on "
                                             "(train --sensors, evaluate --compare --tune).")] = 0,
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
    setup(quiet)
    from placerec.synth.scene import SceneConfig
    from placerec.synth.warehouse import render_dataset

    if not 0 <= box_change <= 1:
        raise OptionError(f"--box-change must lie in [0, 1], got {box_change}")
    if min(sweeps, size, rows, cols, aisles) < 1 or size < 32:
        raise OptionError("--sweeps, --rows, --cols and --aisles must be >= 1 and --size >= 32")
    cfg = SceneConfig(aisles=aisles, rows=rows, cols=cols, camera=camera.value, size=size, seed=seed,
                      box_change=box_change, queries=queries, drives=drives, sensors=sensors, lidar_bins=lidar_bins,
                      drive_rate=drive_rate, drive_speed_jitter=speed_jitter)
    render_dataset(out_dir, cfg, sweeps=sweeps, unlabelled=unlabelled, workers=workers, overwrite=overwrite,
                   sequences=sequences, sequence_frames=sequence_frames, adapt_drives=adapt_drives,
                   tuning_days=tuning_days)
    n = sweeps * aisles * rows * cols
    seq = f", {sequences} drives x {sequence_frames} frames (sequences/)" if sequences else ""
    seq += (f", {tuning_days * aisles * rows * cols} tuning queries on {tuning_days} day(s) (split=tune in "
            f"manifest.csv{', and drives on them in tune_sequences/' if sequences else ''})" if tuning_days else "")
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
    setup(True)
    from placerec.synth.preview import preview

    typer.echo(str(preview(dataset, out, overwrite=overwrite)))
