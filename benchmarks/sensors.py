"""Per-sensor place models and their fusion on the built-in warehouse (issue: other sensors).

    python benchmarks/sensors.py                 # 438 cells, 11 sweeps (8 train, 3 held out)
    python benchmarks/sensors.py --sweeps 6 --epochs 20   # quicker

Renders the warehouse with camera, UWB, 60 GHz and LiDAR for the same poses, trains a cell
classifier per sensor (camera: a frozen EfficientNet-Lite0 ImageNet embedding at 128 px with a
trained MLP; LiDAR: the range-image CNN and PointNet) and two fusions with sensor dropout
(camera + UWB + 60 GHz, as published; and all four), then evaluates every model on the held-out
sweeps, the fusions also with each sensor missing and each alone.

Writes benchmarks/results/sensors.{json,md}.

    python benchmarks/sensors.py --embed --sweeps 6   # retrieval: --task embed models and their indexes

trains retrieval embeddings (UWB, LiDAR range image, the early fusion of all four with sensor
dropout), indexes the training sweeps' embeddings and queries the held-out sweeps (recall@k, voted
cell accuracy, latency per query at batch 1); writes benchmarks/results/sensors_embed.{json,md}.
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
from placerec.sensors.query import evaluate_sensors  # noqa: E402
from placerec.sensors.training import SensorSpec, combine_late, train_sensors  # noqa: E402
from placerec.synth.scene import SceneConfig
from placerec.synth.warehouse import render_dataset
from placerec.training.trainer import OptimConfig  # noqa: E402

PUBLISHED = {"camera": 92.6, "uwb": 59.0, "mmwave": 24.7, "camera+uwb+mmwave, early fusion with sensor dropout": 90.7,
             "lidar (points)": 46.4}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sweeps", type=int, default=11)
    ap.add_argument("--rows", type=int, default=73)
    ap.add_argument("--epochs", type=int, default=30)
    ap.add_argument("--lidar-bins", type=int, default=360)
    ap.add_argument("--data", type=Path, default=None, help="reuse a rendered data set")
    ap.add_argument("--reuse", action="store_true", help="keep single-sensor models already trained in --data's folder")
    ap.add_argument("--embed", action="store_true", help="the retrieval embeddings and their indexes instead")
    ap.add_argument("--name", default=None, help="results file name (default sensors, or sensors_embed)")
    ap.add_argument("--lidar-scan", action="store_true", help="only the single-sensor models (with --reuse: those "
                    "already trained), the LiDAR scan matcher and the late fusions with either LiDAR")
    ap.add_argument("--tuning-days", type=int, default=1, help="days of robot queries (split=tune) the late "
                    "fusions' weights are fitted on (0: the members' validation temperatures alone)")
    ap.add_argument("--camera-match", action="store_true", help="also the camera matched to the training images "
                    "over the index's yaw turns (--camera-encoder match), alone and in a late fusion with the LiDAR "
                    "scan matcher")
    ap.add_argument("--camera-index", action="store_true", help="also the camera index's voted cell accuracy on "
                    "the same queries (the training sweeps' default image index, yaw-searched)")
    args = ap.parse_args()
    t0 = time.time()
    data = args.data or Path(tempfile.mkdtemp(prefix="placerec-sensors-")) / "wh"
    cfg = SceneConfig(rows=args.rows, sensors="camera,uwb,mmwave,lidar", lidar_bins=args.lidar_bins)
    t = time.time()
    render_dataset(data, cfg, sweeps=args.sweeps, unlabelled=0, workers=cpu_count(), tuning_days=args.tuning_days)
    render_s = time.time() - t
    man = data / "manifest.csv"
    if args.embed:
        return embed_runs(args, data, man, render_s, t0)
    three, four = ("camera", "uwb", "mmwave"), ("camera", "uwb", "mmwave", "lidar")
    runs = [("uwb", ("uwb",), "range", "late"), ("mmwave", ("mmwave",), "range", "late"),
            ("lidar (range image)", ("lidar",), "range", "late"), ("lidar (points)", ("lidar",), "points", "late"),
            ("camera", ("camera",), "range", "late"),
            ("camera+uwb+mmwave, early fusion with sensor dropout", three, "range", "early"),
            ("camera+uwb+mmwave, late fusion", three, "range", "combine"),
            ("camera+uwb+mmwave+lidar, early fusion with sensor dropout", four, "range", "early"),
            ("camera+uwb+mmwave+lidar, late fusion", four, "range", "combine")]
    if args.lidar_scan:  # the LiDAR matched over azimuth shifts (placerec.sensors.scan), alone and fused
        runs = [r for r in runs if r[3] != "early"]
        runs.insert(4, ("lidar (scan: matched over every azimuth shift, nothing learnt)", ("lidar",), "scan", "late"))
        runs.append(("camera+uwb+mmwave+lidar (scan), late fusion", four, "scan", "combine"))
    if args.camera_match:  # the camera matched as an index does (placerec.sensors.match), alone and fused
        runs.insert(6, ("camera (match: the index's yaw-searched descriptors, nothing learnt)", ("camera",), "match",
                        "late"))
        runs.append(("camera (match)+uwb+mmwave+lidar (scan), late fusion", four, "scan+match", "combine"))
    res: dict = {"machine": machine(), "command": "python benchmarks/sensors.py " + " ".join(sys.argv[1:]),
                 "render_s": render_s, "rows": []}
    lines = ["| model | held-out cell accuracy | median error m | within 0.5 m | published (438 cells) | train s |",
             "|---|---|---|---|---|---|"]
    missing_lines = ["| fusion | case | accuracy | median error m |", "|---|---|---|---|"]
    single: dict[tuple[str, str], Path] = {}  # (sensor, its encoder) -> its model

    def member(s: str, enc: str) -> tuple[str, str]:  # the single-sensor model a fusion of encoders enc uses
        encs = enc.split("+")
        return (s, "match" if "match" in encs else "mlp") if s == "camera" else (
            s, next((e for e in encs if e in ("scan", "points")), "range") if s == "lidar" else "range")

    for name, sensors, enc, fusion in runs:
        out = data.parent / (name.replace(",", "").replace(" ", "_").replace("(", "").replace(")", "")
                             .replace("+", "_") + ".pt")
        t = time.time()
        reused = fusion == "combine" or (args.reuse and len(sensors) == 1 and out.is_file())
        if fusion == "combine":  # late fusion: the single-sensor models above, combined (weights: the tuning day)
            combine_late({s: single[member(s, enc)] for s in sensors}, out, man)
        elif not (args.reuse and len(sensors) == 1 and out.is_file()):
            for f in data.parent.glob(out.stem + ".*"):
                f.unlink()
            train_sensors(man, out, SensorSpec(sensors=sensors, lidar_encoder=member("lidar", enc)[1],
                                               camera_encoder=member("camera", enc)[1], fusion=fusion),
                          OptimConfig(epochs=args.epochs, lr=1e-3, batch=64, optimizer="adam"), overwrite=True)
        if len(sensors) == 1:
            single[member(sensors[0], enc)] = out
        train_s = time.time() - t
        rep = evaluate_sensors(out, man, split="test")
        c = rep["cases"]["all"]
        res["rows"].append({"model": name, "sensors": list(sensors), "lidar_encoder": enc,
                            "train_s": None if reused else train_s,
                            "cases": rep["cases"]})
        pub = PUBLISHED.get(name)
        lines.append(f"| {name} | {100 * c['accuracy']:.1f}% | {c['error_median_m']:.3f} | "
                     f"{100 * c['within_0.5m']:.1f}% | {f'{pub:.1f}%' if pub else '-'} | "
                     f"{'reused' if reused else f'{train_s:.0f}'} |")
        if len(sensors) > 1:
            for case, r in rep["cases"].items():
                missing_lines.append(f"| {name} | {case} | {100 * r['accuracy']:.1f}% | {r['error_median_m']:.3f} |")
        if fusion == "combine" and len(sensors) == 4 and args.tuning_days:  # every subset of three, weighed alone
            res["rows"][-1]["subsets"] = {}
            for drop in sensors:
                sub = tuple(s for s in sensors if s != drop)
                part = out.with_name(out.stem + f"_without_{drop}.pt")
                combine_late({s: single[member(s, enc)] for s in sub}, part, man)
                r = evaluate_sensors(part, man, split="test", latency_samples=0)["cases"]["all"]
                res["rows"][-1]["subsets"]["+".join(sub)] = r
                missing_lines.append(f"| {name} | {'+'.join(sub)}, its own weights from the tuning day | "
                                     f"{100 * r['accuracy']:.1f}% | {r['error_median_m']:.3f} |")
    if args.camera_index:
        lines.append(camera_index_row(res, data, man))
        lines.append(camera_index_row(res, data, man, control=True))
    res["elapsed_s"] = time.time() - t0
    n_test = res["rows"][0]["cases"]["all"]["queries"]
    write(args.name or "sensors", res, "\n".join(lines) + "\n\n" + "\n".join(missing_lines)
          + f"\n\n{args.rows * 6} cells, {args.sweeps} sweeps ({n_test} held-out queries), {args.epochs} epochs each "
          f"(Adam 1e-3, batch 64, sensor dropout 0.5 for the early fusions; the late fusions combine the single-sensor "
          f"models above, LiDAR: the range-image CNN unless named, "
          + (f"each member weighed by a weight fitted on {args.tuning_days} tuning day(s) of robot queries, split=tune"
             if args.tuning_days else "each member by its validation temperature") +
          f"), LiDAR {args.lidar_bins} azimuth bins. Rendering "
          f"{render_s:.0f} s; total {res['elapsed_s'] / 60:.1f} min.")


def camera_index_row(res: dict, data: Path, man: Path, control: bool = False) -> str:
    """The camera index the issue's bar names: the training sweeps' default image index (placerec index build
    --split train), evaluated on the same held-out queries (yaw search and kNN vote, as evaluate does); with
    ``control``, the same index of an untrained ResNet18 (random weights): what the camera gives with nothing
    learnt."""
    import shutil

    from placerec.evaluation.evaluate import evaluate_index
    from placerec.inference.build import build_index

    idx = data.parent / ("camera_index_control" if control else "camera_index")
    shutil.rmtree(idx, ignore_errors=True)
    t = time.time()
    build_index(man, idx, split="train", overwrite=True, **({"model": "resnet18", "weights": "random"} if control
                                                             else {}))
    rep = evaluate_index(idx, man, split="test", latency_samples=0)
    took = time.time() - t
    res["camera_index_control" if control else "camera_index"] = {"accuracy": rep["accuracy"], "recall": rep["recall"],
                                                                  "error": rep["error"], "s": took}
    name = ("control: camera index of an untrained ResNet18 (random weights; chance is 1 / cells)" if control
            else "camera index (default descriptor, yaw-searched, k-NN vote; not a sensor model)")
    return f"| {name} | {100 * rep['accuracy']:.1f}% | {rep['error']['median_m']:.3f} | - | - | {took:.0f} |"


def embed_runs(args: argparse.Namespace, data: Path, man: Path, render_s: float, t0: float) -> None:
    from placerec.sensors.query import build_sensor_index

    four = ("camera", "uwb", "mmwave", "lidar")
    runs = [("uwb", ("uwb",)), ("lidar (range image)", ("lidar",)),
            ("camera+uwb+mmwave+lidar, early fusion with sensor dropout", four)]
    res: dict = {"machine": machine(), "command": "python benchmarks/sensors.py " + " ".join(sys.argv[1:]),
                 "render_s": render_s, "rows": []}
    lines = ["| embedding | recall@1 | recall@5 | voted cell accuracy | median error m | p50 ms per query | train s |"
             " build s |", "|---|---|---|---|---|---|---|---|"]
    missing = ["| embedding | case | recall@1 | voted accuracy |", "|---|---|---|---|"]
    for name, sensors in runs:
        stem = "embed_" + "_".join(sensors)
        out, idx = data.parent / f"{stem}.pt", data.parent / f"{stem}_index"
        for f in data.parent.glob(stem + ".*"):
            f.unlink()
        t = time.time()
        train_sensors(man, out, SensorSpec(sensors=sensors, task="embed", fusion="early"),
                      OptimConfig(epochs=args.epochs, lr=1e-3, batch=64, optimizer="adam"), overwrite=True)
        train_s = time.time() - t
        t = time.time()
        import shutil

        shutil.rmtree(idx, ignore_errors=True)
        build_sensor_index(out, man, idx, split="train", overwrite=True)
        build_s = time.time() - t
        rep = evaluate_sensors(idx, man, split="test")
        c = rep["cases"]["all"]
        res["rows"].append({"model": name, "sensors": list(sensors), "train_s": train_s, "build_s": build_s,
                            "cases": rep["cases"], "latency": rep["latency"]})
        lines.append(f"| {name} | {100 * c['recall']['1']:.1f}% | {100 * c['recall']['5']:.1f}% | "
                     f"{100 * c['accuracy']:.1f}% | {c['error_median_m']:.3f} | "
                     f"{rep['latency']['total']['p50_ms']:.2f} | {train_s:.0f} | {build_s:.0f} |")
        if len(sensors) > 1:
            for case, r in rep["cases"].items():
                missing.append(f"| {name} | {case} | {100 * r['recall']['1']:.1f}% | {100 * r['accuracy']:.1f}% |")
    res["elapsed_s"] = time.time() - t0
    n_test = res["rows"][0]["cases"]["all"]["queries"]
    write(args.name or "sensors_embed", res, "\n".join(lines) + "\n\n" + "\n".join(missing)
          + f"\n\n{args.rows * 6} cells, {args.sweeps} sweeps ({n_test} held-out queries against the training "
          f"sweeps' index, Flat), {args.epochs} epochs each (Adam 1e-3, batch 64, cosine-classifier loss, 128-d, "
          f"k = 5 inverse-distance vote), LiDAR {args.lidar_bins} azimuth bins; latency: encoders + search + vote "
          f"of one row (files already read). Total {res['elapsed_s'] / 60:.1f} min.")


if __name__ == "__main__":
    main()
