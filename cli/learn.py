"""``placerec train``, ``adapt`` and ``pretrain``: the commands that train a model."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated, Any, Optional

import typer
import typer.core

from placerec.cli.common import (
    Geometry,
    Overwrite,
    OverwriteRun,
    PresetOpt,
    Quiet,
    SkipBad,
    Step,
    TrainBf16,
    Workers,
    app,
    config_option,
    given,
    or_default,
    parse_geometry,
    pretrain_app,
    setup,
    user_errors,
)
from placerec.core.errors import OptionError


class Task(str, Enum):
    classify = "classify"
    regress = "regress"
    embed = "embed"


TrainConfig = config_option("train", "step", "init_stages", "val_fraction", "max_yaw", "lighting", "blur", "jitter",
                            "lidar_points", "sensor_dropout")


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
        hidden=True, min=1, help="Take only the first K backbone stages from --init (resnet18: 5, stem first), "
                                 "the rest random (default: all; a resnet18 pretext checkpoint: 1, its stem).")
                      ] = None,
    preset: PresetOpt = "cpu",
    embed_loss: Annotated[str, typer.Option(help="embed task: ce (classifier over places) or triplet.")] = "ce",
    proj_dim: Annotated[Optional[int], typer.Option(help="embed task: projection dimension.")] = None,
    val_fraction: Annotated[float, typer.Option(
        hidden=True, help="Held-out share of training rows if no split=val.")] = 0.1,
    max_yaw: Annotated[Optional[float], typer.Option(
        hidden=True, help="Yaw augmentation up to +-this many degrees, 0 for none (default: measured, the spread "
                          "of headings among the images of each place plus 5; 180 without a heading column).")] = None,
    lighting: Annotated[bool, typer.Option(hidden=True, help="Augment: brightness, gamma, lights off.")] = True,
    blur: Annotated[bool, typer.Option(hidden=True, help="Augment: Gaussian blur.")] = True,
    jitter: Annotated[bool, typer.Option(hidden=True, help="Augment: small centre jitter.")] = True,
    seed: Annotated[int, typer.Option(help="Seed of initialisation, order and augmentation.")] = 0,
    resume: Annotated[bool, typer.Option(help="Continue the interrupted run (OUT.last.pt).")] = False,
    overwrite: OverwriteRun = False,
    sensors: Annotated[Optional[str], typer.Option(
        help="Train a place model of other sensors instead of an image CNN: a comma list of uwb, mmwave, lidar "
             "and camera (see --camera-encoder and --lidar-encoder: by default the camera and LiDAR are matched to "
             "the training rows, nothing trained); several = fused (see --fusion; weighed on split=tune rows "
             "where there are any). A trained model uses "
             "--epochs (default 30), --batch (64), --lr (Adam, default 0.001 here), --label, --val-fraction, "
             "--seed, --resume; --task embed also --embed-loss and --proj-dim (default 128), for an index of "
             "sensor embeddings (placerec index build ROWS.csv --model OUT).")] = None,
    lidar_encoder: Annotated[str, typer.Option(help="--sensors lidar: scan (no network: each sweep matched to the "
                                               "training sweeps over every azimuth shift, so a turn does not fool "
                                               "it; classify only), range (2-D CNN on the range image), points "
                                               "(PointNet) or auto (scan where it can answer, else range).")
                     ] = "auto",
    camera_encoder: Annotated[str, typer.Option(help="--sensors camera: match (no network: each image at the "
                                                "index's yaw turns matched to the training images at 224 px, as "
                                                "an index does; classify only), mlp (a network on the frozen "
                                                "128 px embedding; the early fusion's input) or auto (match where "
                                                "it can answer, else mlp).")] = "auto",
    lidar_points: Annotated[int, typer.Option(
        hidden=True, help="--lidar-encoder points: points sampled per sweep (the "
                          "published PointNet++ saw a whole VLP-16 sweep, ~29k).")] = 512,
    fusion: Annotated[Optional[str], typer.Option(
        help="--sensors with several: late (a model per sensor, their class posteriors multiplied; measured best; "
             "the default for classify) or early (one network over all, with sensor dropout; the default and only "
             "choice for regress and embed).")] = None,
    sensor_dropout: Annotated[float, typer.Option(
        hidden=True, help="--fusion early: chance each sensor of a training "
                          "sample is dropped (never all).")] = 0.5,
    geometry: Geometry = None,
    workers: Annotated[int, typer.Option(help="Image-decoding worker processes for an image CNN (0: in the main "
                                              "process); not used with --sensors.")] = 2,
    bf16: TrainBf16 = False, skip_bad: SkipBad = False,
    quiet: Quiet = False,
    config: Annotated[Optional[list[Path]], TrainConfig] = None,
) -> None:
    """Train a classifier, a regressor or a retrieval embedding. Every image is decoded once before
    the first epoch: a bad one stops the run at once (or is skipped with --skip-bad)."""
    setup(quiet)
    image_only = given(model=model != "resnet18", init=init != "random", size=size is not None,
                       step=step is not None, init_stages=init_stages is not None, preset=preset != "cpu",
                       max_yaw=max_yaw is not None, no_lighting=not lighting, no_blur=not blur, no_jitter=not jitter,
                       geometry=geometry is not None, workers=workers != 2, bf16=bf16)
    sensor_only = given(lidar_encoder=lidar_encoder != "auto", camera_encoder=camera_encoder != "auto",
                        lidar_points=lidar_points != 512,
                        fusion=fusion is not None, sensor_dropout=sensor_dropout != 0.5)
    if sensors is not None and image_only:  # a sensor model has no image CNN to size, augment or initialise
        raise OptionError(f"{', '.join(image_only)}: for an image CNN; with --sensors they do not apply (drop them)")
    if sensors is None and sensor_only:
        raise OptionError(f"{', '.join(sensor_only)}: for a sensor model; add --sensors (e.g. --sensors lidar) or "
                          "drop them")
    if sensors is not None:
        from placerec.sensors.data import parse_sensors
        from placerec.sensors.training import SensorSpec

        spec_s = SensorSpec(sensors=parse_sensors(sensors), task=task.value, label=label,
                            lidar_encoder=lidar_encoder, camera_encoder=camera_encoder, drop=sensor_dropout,
                            val_fraction=val_fraction,
                            fusion=fusion or ("late" if task.value == "classify" else "early"),
                            embed_loss=embed_loss, embed_dim=proj_dim or 128, lidar_points=lidar_points)
        _train_sensor_model(manifest, out, spec_s, epochs, lr, batch, seed, resume, skip_bad, overwrite)
        return
    from placerec.data.augment import AugmentConfig
    from placerec.training.init import TrainSpec
    from placerec.training.train import train
    from placerec.training.trainer import OptimConfig

    p = _preset(preset)
    size, epochs, step = or_default(size, p.input_size), or_default(epochs, p.train_epochs), or_default(step, p.step)
    batch = or_default(batch, p.batch)
    aug = AugmentConfig(max_yaw_deg=max_yaw, brightness=0.25 if lighting else 0.0,
                        gamma=0.25 if lighting else 0.0, lights_off=0.3 if lighting else 0.0, blur=0.3 if blur else 0.0,
                        center_jitter=0.02 if jitter else 0.0)
    spec = TrainSpec(task=task.value, model=model, init=init, label=label, size=size, embed_loss=embed_loss,
                     proj_dim=proj_dim, val_fraction=val_fraction, init_stages=init_stages)
    optim = OptimConfig(epochs=epochs, lr=or_default(lr, 0.01), step=step, batch=batch, seed=seed, bf16=bf16)
    train(manifest, out, spec, optim, aug, workers=workers, geometry=parse_geometry(geometry), resume=resume,
          skip_bad=skip_bad, overwrite=overwrite)
    typer.echo(f"{out}: best {task.value} checkpoint; log {out.with_suffix('.log.csv')}, "
               f"plot {out.with_suffix('.png')}")


def _train_sensor_model(manifest: Path, out: Path, spec_s: Any, epochs: int | None, lr: float | None,
                        batch: int | None, seed: int, resume: bool, skip_bad: bool, overwrite: bool) -> None:
    """train --sensors: the model, then one line of what was written (a fusion's weights and what they came from)."""
    from dataclasses import replace

    from placerec.sensors.training import SensorModel, matcher_kind, train_sensors
    from placerec.training.trainer import OptimConfig as _Optim

    schedule = given(epochs=epochs is not None, lr=lr is not None, batch=batch is not None)
    if schedule and all(matcher_kind(replace(spec_s, sensors=(x,))) for x in spec_s.sensors):
        cam = spec_s.sensors[0] == "camera"
        raise OptionError(f"{', '.join(schedule)}: the {spec_s.sensors[0]} is matched to references (--"
                          f"{'camera' if cam else 'lidar'}-encoder "
                          f"{spec_s.camera_encoder if cam else spec_s.lidar_encoder}): nothing is trained; drop "
                          f"{'it' if len(schedule) == 1 else 'them'}, or choose a trained encoder "
                          f"(--{'camera-encoder mlp' if cam else 'lidar-encoder range'})")
    optim_s = _Optim(epochs=or_default(epochs, 30), lr=or_default(lr, 1e-3), batch=or_default(batch, 64), seed=seed,
                     optimizer="adam")
    train_sensors(manifest, out, spec_s, optim_s, resume=resume, skip_bad=skip_bad, overwrite=overwrite)
    if len(spec_s.sensors) > 1 and spec_s.fusion == "late":
        fused = SensorModel(out)
        weighed = (f"weights and floors fitted on {fused.calibration['rows']} split=tune rows: "
                   + ", ".join(f"{x} {v:.2f} (floor {fused.floors[x]:.2f})" for x, v in fused.weights.items())
                   if fused.calibration
                   else "no split=tune rows: each member weighs 1, as calibrated on its validation rows alone")
        logs = [x for x in spec_s.sensors if out.with_suffix(f".{x}.log.csv").exists()]
        typer.echo(f"{out}: late fusion of {', '.join(str(out.with_suffix(f'.{x}.pt')) for x in spec_s.sensors)} "
                   f"({'the ' + ', '.join(logs) + ' model(s) with a log and plot each; ' if logs else ''}{weighed})")
    else:
        sides = [f"{k} {f}" for k, f in (("log", out.with_suffix(".log.csv")), ("plot", out.with_suffix(".png")))
                 if f.exists()]
        typer.echo(f"{out}: best {spec_s.task} model of {'+'.join(spec_s.sensors)}"
                   + (f"; {', '.join(sides)}" if sides else " (its readings matched to the training rows' "
                                                         "references: nothing trained, no log)"))



AdaptConfig = config_option("adapt", "groups", "per_group", "pos_m", "neg_m", "pos_s", "neg_s", "max_turn", "max_yaw",
                            "revisits")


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
                                        "whitening alone, measured best on the built-in warehouse's tuning day).")] = 0,
    lr: Annotated[float, typer.Option(help="Adam learning rate.")] = 1e-4,
    size: Annotated[int, typer.Option(help="Network input side in pixels.")] = 64,
    groups: Annotated[int, typer.Option(
        hidden=True, help="Places per batch (pairwise different places of one drive).")] = 8,
    per_group: Annotated[int, typer.Option(hidden=True, help="Frames per place in a batch.")] = 4,
    pos_m: Annotated[float, typer.Option(
        hidden=True, help="With odometry: frames this close (m) are the same place.")] = 0.3,
    neg_m: Annotated[float, typer.Option(
        hidden=True, help="With odometry: frames this far apart (m) are different places.")
                     ] = 1.0,
    pos_s: Annotated[float, typer.Option(
        hidden=True, help="Without odometry: frames this close in time (s) are the same "
                          "place.")] = 0.5,
    neg_s: Annotated[float, typer.Option(
        hidden=True, help="Without odometry: frames this far apart in time (s) are different "
                          "places.")] = 10.0,
    max_turn: Annotated[float, typer.Option(
        hidden=True, help="With an odometry heading: positives face within this many "
                          "degrees of each other.")] = 45.0,
    max_yaw: Annotated[float, typer.Option(hidden=True, help="Yaw augmentation up to +-this many degrees.")] = 10.0,
    val_drives: Annotated[int, typer.Option(min=0, help="Last drives held out for the validation loss.")] = 1,
    revisits: Annotated[bool, typer.Option(
        hidden=True, help="Mine the places two training drives share (sequence matching in "
                          "the initial embedding) as positives across days.")] = True,
    whiten: Annotated[int, typer.Option(min=0, help="Then fit a whitening of this many dimensions on the drives' "
                                        "embeddings as the embedder's projection (0: none).")] = 512,
    whitening: Annotated[str, typer.Option(help="pairs (learnt from frames of one place: close in the drives' order "
                                           "or odometry, or revisits across drives) or pca.")] = "pairs",
    seed: Annotated[int, typer.Option(help="Seed of batches and augmentation.")] = 0,
    resume: Annotated[bool, typer.Option(help="Continue the interrupted run (OUT.last.pt).")] = False,
    overwrite: OverwriteRun = False,
    geometry: Geometry = None, workers: Workers = 2, skip_bad: SkipBad = False, quiet: Quiet = False,
    config: Annotated[Optional[list[Path]], AdaptConfig] = None,
) -> None:
    """Adapt an embedding to a site from its unlabelled drives, no position label used: a
    whitening learnt from the drives (default: what varies between frames of one place is shrunk),
    after --epochs N of metric learning where
    frames close in time or odometry are positives, frames of one drive far apart negatives (hard
    ones mined in the current embedding), and places two drives share, found by sequence matching,
    positives across days. Then: placerec index build REFS.csv --model OUT."""
    setup(quiet)
    from placerec.data.augment import AugmentConfig
    from placerec.training.adapt import AdaptSpec, adapt
    from placerec.training.tasks.adapt import PairRules
    from placerec.training.trainer import OptimConfig

    rules = PairRules(pos_m=pos_m, neg_m=neg_m, pos_s=pos_s, neg_s=neg_s, max_turn_deg=max_turn)
    spec = AdaptSpec(model=model, init=init, size=size, loss=loss, groups=groups, per_group=per_group, rules=rules,
                     val_drives=val_drives, revisits=revisits, whiten=whiten,
                     whitening=whitening, fine_tune=epochs > 0)
    optim = OptimConfig(epochs=max(1, epochs), lr=lr, batch=groups * per_group, seed=seed, optimizer="adam")
    adapt(frames, out, spec, optim, AugmentConfig(max_yaw_deg=max_yaw), workers=workers,
          geometry=parse_geometry(geometry), resume=resume, skip_bad=skip_bad, overwrite=overwrite)
    from placerec.models.embedder import read_checkpoint

    white = read_checkpoint(out)["meta"].get("whitening")
    runs = (f"; log {out.with_suffix('.log.csv')}, plot {out.with_suffix('.png')}, resume state "
            f"{out.with_suffix('.last.pt')} (not for indexing{': it has no whitening' if white else ''})"
            if epochs > 0 else "")
    how = f"{white['method']} whitening, {white['dim']} dimensions" if white else "no whitening"
    typer.echo(f"{out}: adapted {model} embedding ({'metric learning, ' if epochs > 0 else ''}{how}){runs}; "
               f"next: placerec index build REFS.csv --model {out}")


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


PretrainConfig = config_option("pretrain", "optimizer", "step", "labels", "max_rotation", "samples_per_image")


@pretrain_app.command("run", hidden=True, cls=_DefaultCommand)
@user_errors
def pretrain_run(
    unlabelled: Annotated[Path, typer.Argument(help="Folder of unlabelled images or a manifest CSV.")],
    out: Annotated[Path, typer.Option("--out", help="Checkpoint to write (every epoch).")],
    patches: Annotated[Optional[int], typer.Option(
        help="Radial patches N (2..10; default: 3, or the preset's: full takes the seed's best, 4; 3 with "
             "absolute labels learns on every seed at a CPU budget, docs/RESULTS.md §2e).")] = None,
    model: Annotated[str, typer.Option(help="Backbone: resnet18 or efficientnet_lite0.")] = "resnet18",
    init: Annotated[str, typer.Option(help="random, imagenet or a state-dict file.")] = "random",
    epochs: Annotated[Optional[int], typer.Option(help="Epochs (default: 10, or the preset's) (the seed: 100).")
                      ] = None,
    optimizer: Annotated[str, typer.Option(
        hidden=True, help="adam (leaves chance at a CPU budget, see "
                          "benchmarks/results/pretext_learning.md) or sgd (the seed's).")
                         ] = "adam",
    lr: Annotated[float, typer.Option(help="Learning rate (the seed: SGD 0.01).")] = 1e-3,
    step: Step = None,
    batch: Annotated[int, typer.Option(help="Batch size.")] = 32,
    size: Annotated[Optional[int], typer.Option(
        help="Network input side (default: 64, as train and the demo: the cheapest side where the pretext "
             "learns on 2 CPU cores; the seed: 224).")] = None,
    preset: PresetOpt = "cpu",
    labels: Annotated[str, typer.Option(
        hidden=True, help="absolute (the seed's: slot j names its patch; needs images "
                          "with a consistent heading, e.g. drives along aisles, and --max-rotation "
                          "<= slot/4) or relative (offset to slot 0's patch; learnable under any "
                          "rotation, for images at any heading).")] = "absolute",
    max_rotation: Annotated[Optional[float], typer.Option(
        hidden=True, help="Random rotation of the image first, up to +-this "
                          "many degrees (default: a quarter slot, 90/N, for "
                          "absolute labels; 180 = uniform for relative).")
                            ] = None,
    samples_per_image: Annotated[Optional[int], typer.Option(
        hidden=True, help="Pretext samples per image per epoch (default: 1, or the preset's) (seed: 2).")] = None,
    loss: Annotated[str, typer.Option(help="ce (per-slot cross-entropy) or bce (the seed's multi-hot BCE).")
                    ] = "ce",
    seed: Annotated[int, typer.Option(help="Seed of initialisation and sampling.")] = 0,
    resume: Annotated[bool, typer.Option(help="Continue the interrupted run in --out.")] = False,
    overwrite: OverwriteRun = False,
    geometry: Geometry = None, workers: Workers = 2, bf16: TrainBf16 = False, skip_bad: SkipBad = False,
    quiet: Quiet = False,
    config: Annotated[Optional[list[Path]], PretrainConfig] = None,
) -> None:
    """Pretrain a backbone on the radial-patch task (placerec pretrain UNLABELLED --out CKPT).

    Also: placerec pretrain preview IMAGE --out PNG draws the patch layout and a shuffled sample."""
    setup(quiet)
    from placerec.training.pretrain import pretrain
    from placerec.training.trainer import OptimConfig

    p = _preset(preset)
    size, epochs, step = or_default(size, p.input_size), or_default(epochs, p.pretrain_epochs), or_default(step, p.step)
    samples_per_image = or_default(samples_per_image, p.samples_per_image)
    patches = or_default(patches, p.patches)

    optim = OptimConfig(epochs=epochs, lr=lr, step=step, batch=batch, seed=seed, bf16=bf16, optimizer=optimizer)
    task = _task(patches, size, labels, max_rotation)
    pretrain(unlabelled, out, task, model=model, init=init, optim=optim,
             samples_per_image=samples_per_image, loss=loss, workers=workers, geometry=parse_geometry(geometry),
             resume=resume, skip_bad=skip_bad, overwrite=overwrite)
    from placerec.models.embedder import read_checkpoint
    from placerec.training.pretext import checkpoint_at_chance

    meta = read_checkpoint(out)["meta"]
    last = (meta.get("history") or [{}])[-1]  # the held-out images' accuracy where there are any: what it learned
    acc = float(last.get("val_slot_acc", last.get("train_slot_acc", float("nan"))))
    which = "held-out slot accuracy" if "val_slot_acc" in last else "slot accuracy"
    then = "retrain it (see the warning)" if checkpoint_at_chance(meta) else next_train_command(out, model)
    typer.echo(f"{out}: pretext checkpoint ({model}, {patches} patches), {which} {acc:.2f} (chance "
               f"{task.chance:.2f}); log {out.with_suffix('.log.csv')}; next: {then}")


def next_train_command(pretext: Path, model: str) -> str:
    """What to run after a pretext that learned: a cell classifier from its early stages (ResNet18: the stem,
    the only transfer depth that beat a random init on robot revisits, 2 seeds of 3, and lifted the cell
    accuracy on all 3: docs/RESULTS.md §0, issue #43's ablation; EfficientNet-Lite0 from ImageNet: whole)."""
    stages = " --init-stages 1" if model == "resnet18" else ""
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
    setup(True)
    from placerec.training.pretrain import preview

    task = _task(patches, size, labels, max_rotation)
    typer.echo(str(preview(image, out, task, seed=seed, geometry=parse_geometry(geometry), overwrite=overwrite)))
