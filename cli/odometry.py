"""``placerec odometry train|run``: LiDAR odometry."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer
import typer.core

from placerec.cli.common import OverwriteRun, Quiet, Rerun, config_option, odometry_app, setup, user_errors
from placerec.core.errors import OptionError
from placerec.core.io import dumps


def _ints(text: str, name: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise OptionError(f"--{name} must be comma-separated whole numbers, got {text!r}") from None


OdometryTrainConfig = config_option("odometry.train", "step", "gamma", "gaps", "reverse", "conv", "fc",
                                    "autoencoder_epochs", "align", "calibrate",
                                    "turn_weight")


@odometry_app.command("train")
@user_errors
def odometry_train(
    sequences: Annotated[Path, typer.Argument(help="Sequence manifest with lidar, x, y, heading (and sequence, "
                                              "timestamp).")],
    out: Annotated[Path, typer.Option("--out", help="Model to write (best by validation; OUT.last.pt resumable).")],
    val: Annotated[Optional[Path], typer.Option(help="Validation sequences (default: the last tenth of the drives, "
                                                     "at least one; one drive: its last tenth).")
                   ] = None,
    epochs: Annotated[int, typer.Option(min=1)] = 20,
    batch: Annotated[int, typer.Option(min=2)] = 32,
    lr: Annotated[float, typer.Option(help="Adam learning rate.")] = 1e-3,
    step: Annotated[int, typer.Option(
        hidden=True, min=0, help="Epochs between learning-rate decays by --gamma (0.3: measured "
                                 "better than a constant rate, RESULTS section 6); 0: none, the paper's "
                                 "constant rate.")] = 7,
    gamma: Annotated[float, typer.Option(
        hidden=True, min=0.0, max=1.0, help="Learning-rate factor at each --step.")
                     ] = 0.3,
    bf16: Annotated[bool, typer.Option("--bf16/--fp32", help="bf16 autocast in the forward passes: on CPUs with bf16 "
                                       "units (AVX-512 BF16, AMX) measured 1.9x faster per batch; elsewhere slower. "
                                       "placerec bench does not measure training: try both.")] = False,
    gaps: Annotated[str, typer.Option(
        hidden=True, help="Pair each sweep with these next ones (the paper: 1,2,3).")] = "1,2,3",
    reverse: Annotated[bool, typer.Option(
        hidden=True, help="Also every pair in reverse order (the inverse motion).")] = True,
    conv: Annotated[str, typer.Option(hidden=True, help="Widths of the 4 convolutions.")] = "32,32,64,64",
    fc: Annotated[str, typer.Option(
        hidden=True, help="Fully connected widths (the paper: 256,128,32 or 128,64,16).")
                  ] = "256,128,32",
    autoencoder_epochs: Annotated[int, typer.Option(
        hidden=True, min=0, help="Pretrain the convolutions as an autoencoder "
                                 "first, this many epochs.")] = 0,
    align: Annotated[bool, typer.Option(
        hidden=True, help="Not in the paper: turn the second sweep onto the first by "
                          "cross-correlation over azimuth; the network learns the translation and the "
                          "rest of the turn (--no-align --no-calibrate: the paper's).")] = True,
    calibrate: Annotated[bool, typer.Option(
        hidden=True, help="Not in the paper: rescale the predicted dx, dy by factors fitted "
                          "on the validation pairs (a squared loss learns steps that are too "
                          "short where the sweeps hide them).")] = True,
    turn_weight: Annotated[float, typer.Option(
        hidden=True, min=0.0, help="Not in the paper: the turn's weight in the loss "
                                   "(dx, dy: 1; RESULTS section 6).")] = 0.1,
    seed: Annotated[int, typer.Option()] = 0,
    resume: Annotated[bool, typer.Option(help="Continue the interrupted run (OUT.last.pt).")] = False,
    overwrite: OverwriteRun = False,
    quiet: Quiet = False,
    config: Annotated[Optional[list[Path]], OdometryTrainConfig] = None,
) -> None:
    """Train the odometry CNN on pairs of consecutive LiDAR sweeps with ground-truth poses."""
    setup(quiet)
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
    model: Annotated[Optional[Path], typer.Option(help="Odometry model (placerec odometry train), for "
                                                  "--method cnn.")] = None,
    method: Annotated[Optional[str], typer.Option(
        "--method", help="cnn (needs --model), icp (2-D point-to-line ICP on the level channels) or kiss-icp "
                         "(KISS-ICP on the 3-D sweep; the [kiss] extra), several comma-separated to compare them "
                         "(default: cnn with --model, else icp). --out and --tum take the first.")] = None,
    out: Annotated[Optional[Path], typer.Option("--out", help="Write the manifest again with the LiDAR odometry "
                                                "(the first --method's) as x_odom,y_odom,heading_odom "
                                                "(replacing any wheel odometry; placerec track uses it) and the "
                                                "steps lidar_dx (forward), lidar_dy (left), lidar_dheading.")] = None,
    symmetric: Annotated[bool, typer.Option("--symmetric/--one-way", help="The CNN estimates each pair both ways "
                                            "(a -> b and b -> a, inverted) and takes the mean: twice the network "
                                            "time, less error.")] = True,
    fp32: Annotated[bool, typer.Option("--fp32", help="Run the CNN in float32 only (by default it also tries "
                                       "bf16 and keeps it where it is faster here and agrees with float32 to 1% of the "
                                       "target scale, a few mm).")] = False,
    tum: Annotated[Optional[Path], typer.Option(
        "--tum", help="Also write the integrated trajectory as a TUM file (evo's format) and the ground truth "
                      "beside it as NAME.truth.tum where the manifest has x,y,heading; NAME.SEQ.tum per sequence "
                      "when there are several.")] = None,
    rerun: Rerun = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing --out, --tum or --rerun file.")] = False,
    as_json: Annotated[bool, typer.Option("--json")] = False,
    quiet: Quiet = False,
) -> None:
    """Estimate the motion between consecutive sweeps; with ground truth in the manifest, report the errors."""
    setup(quiet)
    from placerec.evaluation.viewer import ViewerTarget
    from placerec.odometry.lidar import format_odometry_report, run_odometry

    methods = [m.strip() for m in method.split(",") if m.strip()] if method else None
    rep = run_odometry(model, sequences, out, methods, symmetric=symmetric, fp32=fp32, overwrite=overwrite, tum=tum,
                       rerun=ViewerTarget.parse(rerun))
    typer.echo(dumps(rep) if as_json else format_odometry_report(rep))
