"""LiDAR odometry on the synthetic drives: the CNN against ICP, beside the paper's figures, and
tracking with LiDAR odometry against wheel odometry (issue: LiDAR odometry).

    python benchmarks/odometry.py --drives 10 --frames 250 --held-out 4,5 --train-drives 8 --data /tmp/bench_odo10 --bf16
        # 8 training drives, seq04 and seq05 held out, 5 Hz (~30 min on 2 cores; --data reuses a rendering)
    python benchmarks/odometry.py --drives 10 --frames 250 --held-out 4,5 --train-drives 4 ...   # 4 training drives
    python benchmarks/odometry.py --drives 6 --frames 250 --bf16   # the 6 drives of the rows before 2026-12-20 (4 train, 2 test)
    python benchmarks/odometry.py ... --no-align --no-calibrate --turn-weight 1 --step 0 --epochs 8   # the paper's CNN, as before

Renders continuous drives with VLP-16 sweeps (16 x --bins range images) at 5 Hz like the paper's
scans, trains the odometry CNN (the paper's architecture, pairs with the 1st-3rd next sweep and
reversed; with the alignment and calibration, 20 epochs, the learning rate x0.3 every 7: the
defaults of ``placerec odometry train``) on the training drives, and on the held-out drives reports
for the CNN (both ways, the default, and one way), for our ICP and for KISS-ICP: mean
and max translation error per consecutive pair, the same relative to the step, heading error,
evo's APE of the integrated trajectory and its RPE over 10 m per metre (drift), and milliseconds per
estimate (batch 1, 2 cores). Then it tracks the held-out drives with an index of the labelled sweeps
(off-the-shelf EfficientNet-Lite0): with the wheel odometry, with each LiDAR odometry, and with none.

Writes benchmarks/results/odometry.{json,md}.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402

from placerec.core.cpus import cpu_count  # noqa: E402
from placerec.data.manifest import read_manifest, write_manifest  # noqa: E402
from placerec.inference.build import build_index  # noqa: E402
from placerec.inference.options import EmbedOptions
from placerec.odometry.lidar import OdometrySpec, run_odometry, train_odometry  # noqa: E402
from placerec.synth.scene import SceneConfig
from placerec.synth.warehouse import render_dataset
from placerec.training.trainer import OptimConfig  # noqa: E402

PAPER = {"trans_err_mean_m": 0.0763, "trans_err_max_m": 0.611, "ms_per_estimate": 4.58}


def split_drives(seq_manifest: Path, out: Path, n_test: int, held_out: list[int] | None = None,
                 n_train: int | None = None, n_val: int = 0) -> tuple[Path, Path, Path | None]:
    """Training, test and (with ``n_val``) validation manifests of the rendered drives: the test
    drives are ``held_out`` (drive numbers), else the last ``n_test``; of the rest, the first
    ``n_train`` (default all) train, the last ``n_val`` of those validate."""
    man = read_manifest(seq_manifest, images=False)
    rows = [{**r, "path": str(f), "lidar": str((seq_manifest.parent / r["lidar"]).resolve())}
            for r, f in zip(man.rows, man.files)]
    seqs = sorted({r["sequence"] for r in rows})
    test = [seqs[i] for i in held_out] if held_out else seqs[-n_test:]
    rest = [s for s in seqs if s not in test][:n_train]
    val = rest[len(rest) - n_val:] if n_val else []
    for name, keep in (("train", [s for s in rest if s not in val]), ("test", test), ("val", val)):
        if keep:
            write_manifest(out / f"{name}.csv", [r for r in rows if r["sequence"] in keep], man.columns)
    return out / "train.csv", out / "test.csv", (out / "val.csv" if val else None)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--drives", type=int, default=8)
    ap.add_argument("--test-drives", type=int, default=2)
    ap.add_argument("--held-out", default="", help="test drives by number, e.g. 4,5 (default: the last --test-drives)")
    ap.add_argument("--train-drives", type=int, default=None, help="train on the first N other drives (default all)")
    ap.add_argument("--val-drives", type=int, default=0,
                    help="validate on the last N training drives (default 0: odometry train's own, the last tenth of the drives by name)")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--bins", type=int, default=360)
    ap.add_argument("--rate", type=float, default=5.0)
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument("--rows", type=int, default=73)
    ap.add_argument("--sweeps", type=int, default=4, help="labelled sweeps (the index of the tracking rows)")
    ap.add_argument("--data", type=Path, default=None)
    ap.add_argument("--no-cnn", action="store_true", help="ICP only (no CNN training); tracking uses ICP odometry")
    ap.add_argument("--align", action=argparse.BooleanOptionalAction, default=True,
                    help="OdometrySpec.align (not in the paper; default since 2026-12-16)")
    ap.add_argument("--calibrate", action=argparse.BooleanOptionalAction, default=True,
                    help="OdometrySpec.calibrate (not in the paper; default since 2026-12-16)")
    ap.add_argument("--turn-weight", type=float, default=OdometrySpec.turn_weight,
                    help="OdometrySpec.turn_weight: the turn's weight in the loss (dx, dy: 1)")
    ap.add_argument("--speed-jitter", type=float, default=0.0,
                    help="SceneConfig.drive_speed_jitter: drives that speed up and slow down (0: steady)")
    ap.add_argument("--bf16", action="store_true", help="bf16 autocast in training (OptimConfig.bf16)")
    ap.add_argument("--seed", type=int, default=0, help="OptimConfig.seed: initial weights and pair order")
    ap.add_argument("--step", type=int, default=7, help="epochs between x0.3 learning-rate decays (0: none)")
    ap.add_argument("--name", default="odometry", help="results file name")
    ap.add_argument("--reuse-model", action="store_true",
                    help="use the model an earlier run of these arguments trained in --data (odo.pt) instead of "
                         "training again (train_s is then not measured)")
    args = ap.parse_args()
    t0 = time.time()
    base = args.data or Path(tempfile.mkdtemp(prefix="placerec-odometry-"))
    cfg = SceneConfig(rows=args.rows, size=128, sensors="camera,lidar", lidar_bins=args.bins, drive_rate=args.rate,
                      drive_speed_jitter=args.speed_jitter)
    t = time.time()
    data = render_dataset(base / "wh", cfg, sweeps=args.sweeps, unlabelled=0, workers=cpu_count(), sequences=args.drives,
                          sequence_frames=args.frames)
    render_s = time.time() - t
    held_out = [int(i) for i in args.held_out.split(",") if i.strip()]
    train_csv, test_csv, val_csv = split_drives(data / "sequences" / "manifest.csv", base, args.test_drives, held_out,
                                                args.train_drives, args.val_drives)
    model: Path | None = base / "odo.pt"
    t = time.time()
    if args.no_cnn:
        model = None
    elif args.reuse_model and model.is_file():
        print(f"reusing {model} (trained by an earlier run; its settings: {model.with_suffix('.config.json')})")
    else:
        for f in (model, model.with_suffix(".last.pt")):
            f.unlink(missing_ok=True)
        spec = OdometrySpec(align=args.align, calibrate=args.calibrate, turn_weight=args.turn_weight)
        train_odometry(train_csv, model, spec, OptimConfig(epochs=args.epochs, lr=1e-3, batch=32, optimizer="adam",
                                                           bf16=args.bf16, step=args.step or None, gamma=0.3,
                                                           seed=args.seed),
                       val_sequences=val_csv, overwrite=True)
    train_s = time.time() - t
    if args.reuse_model and model is not None:  # the earlier run's training time, from its log
        import csv

        train_s = sum(float(r["seconds"]) for r in csv.DictReader(model.with_suffix(".log.csv").open()))
    methods = ["icp", "kiss-icp"] if model is None else ["cnn", "icp", "kiss-icp"]
    rep = run_odometry(model, test_csv, base / "test_lidar_odometry.csv", methods=methods, overwrite=True)
    if model is not None:  # the CNN also one way (a -> b only), beside its default estimate both ways
        one_way = run_odometry(model, test_csv, symmetric=False)["methods"]["cnn"]
        rep["methods"] = {"cnn (both ways)": rep["methods"]["cnn"], "cnn (one way)": one_way,
                          **{m: rep["methods"][m] for m in methods[1:]}}
    written = [(f"LiDAR odometry ({rep['written']['method'].upper()})", base / "test_lidar_odometry.csv")]
    for m in methods[1:]:  # the other methods' poses too, to track with each
        run_odometry(None, test_csv, base / f"test_{m}_odometry.csv", methods=[m], overwrite=True)
        written.append((f"LiDAR odometry ({m.upper()})", base / f"test_{m}_odometry.csv"))
    res = {"machine": machine(), "command": "python benchmarks/odometry.py " + " ".join(sys.argv[1:]),
           "render_s": render_s, "train_s": train_s, "odometry": rep, "paper": PAPER}
    lines = ["| method | mean translation error | relative to the step | max | heading error mean / max "
             "| evo APE rmse | evo RPE over 10 m, per m (drift) | ms per estimate |",
             "|---|---|---|---|---|---|---|---|"]
    for name, r in rep["methods"].items():
        lines.append(f"| {name} | {100 * r['trans_err_mean_m']:.2f} cm | {100 * r['trans_err_relative']:.1f}% of "
                     f"{100 * r['mean_step_m']:.1f} cm | {100 * r['trans_err_max_m']:.1f} cm | "
                     f"{r['heading_err_mean_deg']:.2f} / {r['heading_err_max_deg']:.1f} deg | "
                     f"{r['evo']['ape_m']['rmse']:.2f} m | {100 * r['drift_per_m']:.1f}% | "
                     f"{r['ms_per_estimate']:.2f} |")
    lines.append("| paper (CNN, real VLP-16, GPU) | 7.63 cm | about 30% | 61.1 cm | - | - | - | 4.58 (GPU) |")
    # tracking with wheel, LiDAR and no odometry
    idx = base / "index"
    if not (idx / "meta.json").is_file():
        build_index(data / "manifest.csv", idx, split="train", input_size=128,
                    options=EmbedOptions(workers=cpu_count()), overwrite=True)
    from placerec.inference.query import IndexLocalizer
    from placerec.tracking.track import evaluate_track

    loc = IndexLocalizer(idx, k=10, options=EmbedOptions(workers=0))
    track_rows = ["| motion model | frames within 0.5 m | median error | p95 error | evo APE rmse (frames not lost) |",
                  "|---|---|---|---|---|"]
    res["tracking"] = {}
    runs = [("wheel odometry", test_csv, True), *[(n, p, True) for n, p in written], ("none", test_csv, False)]
    for name, manifest, use in runs:
        tr = evaluate_track(loc, manifest, "filter", use_odometry=use)
        e = tr["tracker"]
        res["tracking"][name] = e
        res["tracking"][name]["evo"] = tr["trajectory"]
        track_rows.append(f"| {name} | {100 * e['within_fix_radius']:.1f}% | {e['error_m']['p50']:.3f} m | "
                          f"{e['error_m']['p95']:.3f} m | {tr['trajectory']['ape_m']['rmse']:.2f} m |")
    res["elapsed_s"] = time.time() - t0
    n_pairs = rep["pairs"]
    drives = {n: sorted({r["sequence"] for r in read_manifest(f, images=False).rows}) if f else []
              for n, f in (("train", train_csv), ("test", test_csv), ("val", val_csv))}
    res["drives"] = drives
    val_text = f", {len(drives['val'])} more validate" if drives["val"] else ""
    write(args.name, res, "\n".join(lines) + "\n\n" + "\n".join(track_rows) + f"\n\n{len(drives['train'])} "
          f"training drives{val_text}, held out {', '.join(drives['test'])} ({n_pairs} consecutive pairs), {args.frames} sweeps each at "
          f"{args.rate:g} Hz{f', speed jitter {args.speed_jitter:g}' if args.speed_jitter else ''}, 16 x {args.bins} range images, {args.epochs} epochs{', bf16' if args.bf16 else ''}{f', seed {args.seed}' if args.seed else ''}"
          f"{f', learning rate x0.3 every {args.step} epochs' if args.step else ''} (train {train_s:.0f} s). Rendering "
          f"{render_s:.0f} s; total {res['elapsed_s'] / 60:.1f} min.")


if __name__ == "__main__":
    main()
