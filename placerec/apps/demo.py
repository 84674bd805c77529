"""``placerec demo``: the whole toolkit on the built-in warehouse, end to end.

Stages, each skipped when its output is already on disk (an interrupted demo resumes):

1. render the synthetic warehouse: 8 reference sweeps of the 438-cell aisle on the grid, and 3
   held-out days of robot queries at poses the references never had (anywhere in the aisle, both
   driving directions and turns, a bank of lights off, occluders, blur, tilt:
   :func:`placerec.synth.warehouse.query_poses`), unlabelled drives along the aisle;
2. pretrain a ResNet18 with the radial-patch task on the unlabelled images (3 patches, absolute
   labels under a rotation of at most a quarter slot: the drives keep the aisle's heading;
   docs/RESULTS.md §2e);
3. fine-tune cell classifiers (the thesis's task) from two of the thesis's inits: the pretext's first
   3 stages (the rest random) and ImageNet (EfficientNet-Lite0, whole; the random init, the third,
   runs over 3 seeds in ``benchmarks/transfer_study.py``); each classifier's backbone is also the
   embedding its index stores; adapt the ImageNet EfficientNet-Lite0 to the site from 6 unlabelled
   drives (``placerec adapt``: no position labels);
4. build indexes of the reference sweeps: the two fine-tuned embedders, off-the-shelf ImageNet
   EfficientNet-Lite0, the adapted one, and the untrained random ResNet18 as the control every
   trained row must beat;
5. evaluate each on the held-out queries (recall@k within 0.5, 1 and 2 m, voted cell accuracy) and
   write ``summary.md`` with the plots; track two held-out drives; the fused sensor model.

The default run is sized for 2 CPU cores (reduced input size and epochs); ``full`` uses the
published settings (224 px, 100 epochs) and takes hours on a CPU.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from placerec.core.cpus import cpu_count
from placerec.core.io import write_json, write_text
from placerec.core.outputs import Kind, claim, json_object
from placerec.data.manifest import read_manifest
from placerec.evaluation.evaluate import evaluate_checkpoint, evaluate_index
from placerec.inference.build import build_index
from placerec.inference.features import default_cache_dir
from placerec.inference.options import EmbedOptions
from placerec.models.embedder import read_checkpoint
from placerec.synth.scene import SceneConfig
from placerec.synth.warehouse import render_dataset
from placerec.training.adapt import AdaptSpec, adapt
from placerec.training.init import TrainSpec
from placerec.training.presets import preset
from placerec.training.pretext import RadialPatchTask, largest_rotation
from placerec.training.pretrain import pretrain
from placerec.training.train import train
from placerec.training.trainer import OptimConfig

log = logging.getLogger(__name__)


def stages_text(k: int) -> str:
    """ResNet18's first ``k`` backbone stages in words: ``stem`` (k = 1), ``stages 1-3`` (stem to layer2)."""
    return "stem" if k == 1 else f"stages 1-{k}"


@dataclass(frozen=True)
class DemoConfig:
    """Sizes of the demo run (from :data:`placerec.training.presets.PRESETS`: ``demo``, or ``full``)."""

    image_size: int = 128
    sweeps: int = 11
    unlabelled: int = 800
    input_size: int = 64
    pretrain_epochs: int = 10  # 1000 images / batch 32 = 31 steps an epoch: ~310 Adam steps
    pretrain_optimizer: str = "adam"  # SGD at lr 0.01 stays at chance at this budget
    pretrain_lr: float = 1e-3
    train_epochs: int = 3
    # 3 patches, absolute labels: the pretext leaves chance on every seed within the demo's ~310 steps
    # (4 patches stayed at chance for one seed in three). Its stem alone is what pays (issue #43, the
    # 3-seed ablation, benchmarks/results/pretext_ablation.md, on warehouses of seeds 1-3, not the demo's):
    # fine-tuned from the stem +3.1 [-5.9, +9.7] recall@1 within 1 m and +4.4 [+2.8, +6.2] cell accuracy
    # against the random init, where stages 1-3 (the demo's before) lost on every seed (-5.0 [-12.2, -0.7])
    patches: int = 3
    pretrain_labels: str = "absolute"
    pretrain_max_rotation: float = 30.0  # a quarter slot of 3 patches: absolute labels stay identifiable
    init_stages: int = 1  # backbone stages taken from the pretext: the stem (conv1, bn1)
    batch: int = 32
    step: int | None = None
    samples_per_image: int = 1
    sequences: int = 2  # continuous held-out drives with odometry, tracked with the fine-tuned embedder
    sequence_frames: int = 300
    sensors: str = "camera,uwb,mmwave"  # rendered beside the images (LiDAR: benchmarks/sensors.py, minutes more)
    sensor_epochs: int = 30
    adapt_drives: int = 6  # unlabelled continuous drives on the training days, for placerec adapt
    queries: str = "robot"  # held-out queries (SceneConfig.queries); "grid": the old near-duplicate sweeps
    queries_per_day: int = 219  # robot queries per held-out day (half the grid: 657 in all, the budget)
    tuning_days: int = 1  # a day of robot queries apart from the test days (split=tune): the sensor fusion's weights

    @classmethod
    def from_preset(cls, name: str) -> DemoConfig:
        p = preset(name)
        return cls(image_size=p.image_size, unlabelled=p.unlabelled, input_size=p.input_size,
                   pretrain_epochs=p.pretrain_epochs, train_epochs=p.train_epochs, batch=p.batch, step=p.step,
                   samples_per_image=p.samples_per_image, patches=p.patches,
                   pretrain_max_rotation=largest_rotation(p.patches, "absolute"))

    @classmethod
    def full(cls) -> DemoConfig:
        return cls.from_preset("full")


def _complete(ckpt: Path, epochs: int, expect: dict[str, Any] | None = None, rows: int | None = None) -> bool:
    """A finished stage: ``epochs`` epochs done with the settings ``expect`` (meta keys) and, where ``rows``
    is given, on that many labelled rows (its training plus validation rows), else redone."""
    if not ckpt.is_file():
        return False
    try:
        meta = read_checkpoint(ckpt)["meta"]
    except Exception:
        return False
    if any(meta.get(k) != v for k, v in (expect or {}).items()):
        return False
    if rows is not None and int(meta.get("train_rows", -1)) + int(meta.get("val_rows", 0)) != rows:
        return False  # re-rendered data at the same path: another data set
    return len(meta.get("history", [])) >= epochs


def _rendered(data: Path, scene: SceneConfig, counts: dict[str, int]) -> bool:
    """The data set in ``data`` is complete and was rendered with exactly these settings."""
    try:
        meta = json.loads((data / "scene.json").read_text())
    except (OSError, ValueError):
        return False
    want = {**json.loads(json.dumps(asdict(scene))), **counts}
    return all(meta.get(k) == v for k, v in want.items()) and all(
        (data / f / "manifest.csv").is_file() for f in (".", "sequences", "drives"))


def _other_scene(data: Path, scene: SceneConfig, counts: dict[str, int]) -> bool:
    """``data`` holds a data set of other settings (the demo replaces it), not an unfinished one of these."""
    meta = json_object(data / "scene.json")
    want = {**json.loads(json.dumps(asdict(scene))), **counts}
    return meta is not None and any(meta.get(k) != v for k, v in want.items())


def _is_demo(path: Path) -> str | None:
    """None when ``path`` is a demo's folder: its ``demo.json`` (written first), or an older demo's summary."""
    if (json_object(path / "demo.json") or {}).get("format") == "placerec.demo" or isinstance(
            (json_object(path / "summary.json") or {}).get("results"), list):
        return None
    return "no demo.json"


DEMO = Kind("demo", True, _is_demo, ("demo.json", "warehouse", "pretext.*", "embedder*", "adapted*", "fused_sensors*",
                                     "index_*", "report_*", "track_report", "sensors_report", "summary.json",
                                     "summary.md", ".index_*"))  # .index_N.lock: each index's writers' lock


def _train_workers(workers: int) -> int:
    """Loader processes for the fine-tunings: none on 2 cores or fewer, where decoding a 128 px image
    costs a seventh of its share of a training step and worker processes would take the cores from
    torch's threads (one ResNet18 epoch, 3,329 images: 34.4 s in-process, 39.4 s with 2 workers)."""
    return 0 if cpu_count() <= 2 else workers


def _pretext_stage(cfg: DemoConfig, data: Path, pt: Path, model: str, init: str, workers: int) -> None:
    """Radial-patch pretraining of ``model`` from ``init`` on the unlabelled drives into ``pt``
    (skipped when finished with these settings, redone when they changed)."""
    task = RadialPatchTask(cfg.patches, out_size=cfg.input_size, labels=cfg.pretrain_labels,
                           max_rotation_deg=cfg.pretrain_max_rotation)
    expect = {"task": asdict(task), "model": model, "init": init}
    if _complete(pt, cfg.pretrain_epochs, expect):
        return
    log.info("[2/5] radial-patch pretraining (%s from %s, %d patches, %s labels, %d px, %d epochs)", model, init,
             cfg.patches, cfg.pretrain_labels, cfg.input_size, cfg.pretrain_epochs)
    if pt.is_file() and not _complete(pt, 0, expect):
        pt.unlink()  # an earlier demo's pretext with other settings: start afresh
    pretrain(data / "unlabelled", pt, task, model=model, init=init,
             optim=OptimConfig(epochs=cfg.pretrain_epochs, batch=cfg.batch, lr=cfg.pretrain_lr,
                               optimizer=cfg.pretrain_optimizer),
             samples_per_image=cfg.samples_per_image, workers=workers, resume=pt.is_file(), overwrite=not pt.is_file())


def run_demo(out: str | Path = "placerec-demo", full: bool = False, workers: int = 2,
             cfg: DemoConfig | None = None) -> dict[str, Any]:
    """Run every stage (skipping finished ones) and return the summary rows.

    Args:
        cfg: the sizes (default: the ``demo`` preset, or ``full``); ``benchmarks/demo_budget.py`` runs
            smaller ones to find the budget at which the demo's goal rows still hold.
    """
    cfg = cfg or DemoConfig.from_preset("full" if full else "demo")
    out = Path(out)
    claim(out, DEMO, continues=True)  # a new or empty folder, or a demo's: its finished stages are kept
    out.mkdir(parents=True, exist_ok=True)
    if not (out / "demo.json").is_file():  # first: the folder is a demo's from now on
        write_json(out / "demo.json", {"format": "placerec.demo", "config": cfg.__dict__})
    timings: dict[str, float] = {}
    data, pt, adapted = out / "warehouse", out / "pretext.pt", out / "adapted.pt"
    with _timed(timings, "render"):
        _render_stage(cfg, data, workers)
    with _timed(timings, "pretrain"):
        _pretext_stage(cfg, data, pt, "resnet18", "random", workers)
    embedders = _embedders(cfg, out, pt)
    for stage, (emb, model, init, stages) in embedders.items():
        with _timed(timings, stage):
            _train_stage(cfg, data, emb, model, init, stages, workers)
    with _timed(timings, "adapt"):
        _adapt_stage(cfg, data, adapted, workers)
    opts = EmbedOptions(workers=workers, cache_dir=default_cache_dir())
    rows = _retrieval_stage(cfg, out, data, embedders, adapted, opts)
    with _timed(timings, "track"):
        tracking = _track_stage(out, data, rows, opts)
    with _timed(timings, "sensors"):
        sensors = _sensor_stage(cfg, data, out)
    summary = {"config": cfg.__dict__, "timings_s": timings, "results": rows, "control_gap": control_gap(rows),
               "tracking": tracking, "sensors": sensors}
    write_json(out / "summary.json", summary)
    write_text(out / "summary.md", summary_markdown(summary))
    return summary


@contextmanager
def _timed(timings: dict[str, float], stage: str) -> Iterator[None]:
    """Seconds of the block, into ``timings[stage]``."""
    t = time.perf_counter()
    yield
    timings[stage] = time.perf_counter() - t


def _render_stage(cfg: DemoConfig, data: Path, workers: int) -> None:
    """[1/5] The warehouse: reference sweeps, held-out queries, unlabelled images, drives (kept when done)."""
    scene = SceneConfig(size=cfg.image_size, sensors=cfg.sensors, queries=cfg.queries,
                        query_count=cfg.queries_per_day if cfg.queries == "robot" else 0)
    counts = {"sweeps": cfg.sweeps, "unlabelled": cfg.unlabelled, "sequences": cfg.sequences,
              "sequence_frames": cfg.sequence_frames, "adapt_drives": cfg.adapt_drives,
              **({"tuning_days": cfg.tuning_days} if cfg.tuning_days else {})}
    if _rendered(data, scene, counts):
        return
    log.info("[1/5] rendering the synthetic warehouse (%d sweeps x 438 cells, %s queries, %d px, %d drives, %s)",
             cfg.sweeps, cfg.queries, cfg.image_size, cfg.sequences, cfg.sensors)
    render_dataset(data, scene, sweeps=cfg.sweeps, unlabelled=cfg.unlabelled, workers=workers,
                   sequences=cfg.sequences, sequence_frames=cfg.sequence_frames, adapt_drives=cfg.adapt_drives,
                   tuning_days=cfg.tuning_days, overwrite=_other_scene(data, scene, counts))  # another demo's: anew


def _embedders(cfg: DemoConfig, out: Path, pt: Path) -> dict[str, tuple[Path, str, str, int | None]]:
    """The fine-tuned classifiers: stage -> (checkpoint, backbone, init, init stages).

    Two of the thesis's inits: radial-patch (the ResNet18's first stages) and ImageNet (the
    EfficientNet-Lite0 whose weights ship offline, fine-tuned whole); the random init, the third, is left
    to benchmarks/transfer_study.py, which runs it over 3 seeds (one seed cannot tell it from the pretext,
    docs/RESULTS.md, and it costs 2.3 minutes)."""
    return {"train": (out / "embedder.pt", "resnet18", str(pt), cfg.init_stages),
            "train_imagenet": (out / "embedder_imagenet.pt", "efficientnet_lite0", "imagenet", None)}


def _train_stage(cfg: DemoConfig, data: Path, emb: Path, model: str, init: str, stages: int | None,
                 workers: int) -> None:
    """[3/5] One cell classifier, fine-tuned (continued where an earlier demo stopped).

    The classifier protocol of results-history §2e, to the option (there, on the near-duplicate split, the
    pretext's gain over random init held on every seed; on robot revisits it loses: docs/RESULTS.md §0); the
    ``embed`` task at this budget moved recall@1 by less than its seed noise
    (benchmarks/results/demo_budget_embed.md)."""
    spec = TrainSpec(task="classify", model=model, init=init, label="cell", size=cfg.input_size,
                     val_fraction=0.1, init_stages=stages)
    last = emb.with_suffix(".last.pt")
    manifest = data / "manifest.csv"
    rows = sum(1 for r in read_manifest(manifest).rows if r.get("split") != "test")
    expect = {"spec": asdict(spec), "data": str(manifest.resolve())}
    if _complete(last, cfg.train_epochs, expect, rows):
        return
    start = {"random": "a random init", "imagenet": "ImageNet"}.get(init, "the pretext weights")
    log.info("[3/5] fine-tuning the %s cell classifier from %s (%d epochs)", model, start, cfg.train_epochs)
    resume = _complete(last, 0, expect, rows)
    train(data / "manifest.csv", emb, spec, OptimConfig(epochs=cfg.train_epochs, batch=cfg.batch, step=cfg.step),
          workers=_train_workers(workers), resume=resume, overwrite=not resume)


def _adapt_stage(cfg: DemoConfig, data: Path, adapted: Path, workers: int) -> None:
    """[3/5] EfficientNet-Lite0 adapted to the site from its unlabelled drives (a whitening, no labels)."""
    aspec = AdaptSpec(size=cfg.input_size)
    meta = read_checkpoint(adapted)["meta"] if adapted.is_file() else {}
    white = meta.get("whitening") or {}
    drives = data / "drives" / "manifest.csv"
    if (white.get("dim") == aspec.whiten and white.get("method", "pca") == aspec.whitening
            and meta.get("adapt") == {**asdict(aspec), "rules": asdict(aspec.rules)}
            and meta.get("data") == str(drives.resolve())):  # its size and the drives too: a --full demo redoes it
        return
    log.info("[3/5] adapting EfficientNet-Lite0 to the site from %d unlabelled drives (a whitening, no labels)",
             cfg.adapt_drives)
    adapt(data / "drives" / "manifest.csv", adapted, aspec, workers=workers, overwrite=True)


def _retrieval_stage(cfg: DemoConfig, out: Path, data: Path, embedders: dict[str, tuple[Path, str, str, int | None]],
                     adapted: Path, opts: EmbedOptions) -> list[dict[str, Any]]:
    """[4/5] and [5/5]: an index of the training sweeps per embedder, evaluated on the held-out queries;
    the untrained control is the row every trained one must beat."""
    methods: dict[str, dict[str, Any]] = {
        f"radial-patch pretrained ResNet18 ({stages_text(cfg.init_stages)}), fine-tuned":
            dict(model=str(embedders["train"][0])),
        "ImageNet EfficientNet-Lite0, fine-tuned": dict(model=str(embedders["train_imagenet"][0])),
        "ImageNet EfficientNet-Lite0, off the shelf": dict(model="efficientnet_lite0", input_size=cfg.input_size),
        f"ImageNet EfficientNet-Lite0 adapted from {cfg.adapt_drives} unlabelled drives (placerec adapt)":
            dict(model=str(adapted)),
        "untrained ResNet18 (random weights, control)": dict(model="resnet18", weights="random",
                                                              input_size=cfg.input_size),
    }
    trained = {str(e[0]) for e in embedders.values()}  # rows whose model is one of the fine-tuned classifiers
    rows = []
    for i, (name, kw) in enumerate(methods.items()):
        idx = out / f"index_{i}"
        t = time.perf_counter()
        log.info("[4/5] index of the training sweeps: %s", name)
        build_index(data / "manifest.csv", idx, split="train", options=opts, overwrite=True, **kw)
        t_build = time.perf_counter() - t
        log.info("[5/5] evaluating on the held-out sweeps: %s", name)
        t = time.perf_counter()
        rep = evaluate_index(idx, data / "manifest.csv", split="test", out_dir=out / f"report_{i}", options=opts,
                             overwrite=True)
        row = {"method": name, "report": f"report_{i}", "build_s": t_build, "evaluate_s": time.perf_counter() - t,
               **_row(rep), "classifier_accuracy": None}
        if kw["model"] in trained:  # the thesis's measure: the classifier's own top-1 cell
            row["classifier_accuracy"] = evaluate_checkpoint(kw["model"], data / "manifest.csv", split="test",
                                                             options=opts, latency_samples=0)["accuracy"]
        rows.append(row)
    return rows


def _track_stage(out: Path, data: Path, rows: list[dict[str, Any]], opts: EmbedOptions) -> dict[str, Any]:
    """[5/5] The held-out drives tracked with the index of the pipeline's own product (the radial-patch
    initialised, fine-tuned embedder: row 0)."""
    from placerec.inference.query import IndexLocalizer
    from placerec.tracking.track import evaluate_track

    best = 0
    log.info("[5/5] tracking the held-out drives with the index of: %s", rows[best]["method"])
    loc = IndexLocalizer(out / f"index_{best}", k=10, options=replace(opts, workers=0))
    trk = evaluate_track(loc, data / "sequences" / "manifest.csv", out_dir=out / "track_report", overwrite=True)
    return {"method": rows[best]["method"], "report": "track_report", "tracker": trk["tracker"],
            "single_image": trk["single_image"], "first_fix_frame": trk["first_fix_frame"],
            "kidnaps": trk["kidnaps"], "latency_ms": trk["latency_ms"], "frames": trk["frames"]}


def _sensor_stage(cfg: DemoConfig, data: Path, out: Path) -> dict[str, Any]:
    """The fused camera + UWB + 60 GHz cell classifier (late fusion, the default; its weights fitted on the tuning
    day), evaluated with every sensor, each missing and each alone (the camera: the off-the-shelf
    EfficientNet-Lite0 descriptors of the training images, matched at the index's yaw turns, at the demo's input
    size so the index's embedding cache serves it)."""
    from placerec.sensors.data import parse_sensors
    from placerec.sensors.query import evaluate_sensors
    from placerec.sensors.training import SensorSpec, train_sensors, trained_epochs

    spec = SensorSpec(sensors=parse_sensors(cfg.sensors), camera_size=cfg.input_size)
    model = out / "fused_sensors.pt"
    if trained_epochs(model, spec) < cfg.sensor_epochs:  # a late fusion has no .last.pt: its members' histories
        model.unlink(missing_ok=True)
        log.info("[5/5] fused sensor model (%s, %s fusion, %d epochs)", "+".join(spec.sensors), spec.fusion,
                 cfg.sensor_epochs)
        train_sensors(data / "manifest.csv", model, spec,
                      OptimConfig(epochs=cfg.sensor_epochs, lr=1e-3, batch=64, optimizer="adam"), overwrite=True)
    rep = evaluate_sensors(model, data / "manifest.csv", split="test", out_dir=out / "sensors_report", overwrite=True)
    return {"model": model.name, "report": "sensors_report", "cases": rep["cases"]}


def _row(rep: dict[str, Any]) -> dict[str, float]:
    r, e, lat = rep["recall"], rep["error"], rep["latency"]
    rad = rep.get("recall_radius") or {}
    return {"recall@1": r["1"], "recall@5": r["5"], "recall@10": r["10"], "accuracy": rep["accuracy"],
            **{f"recall@1_{d}m": rad[d]["1"] for d in ("0.5", "1", "2") if d in rad},
            **{f"recall@5_{d}m": rad[d]["5"] for d in ("1",) if d in rad},
            "median_m": e["median_m"], "p95_m": e["p95_m"], "within_1m": e["within_1m"],
            "latency_p50_ms": lat["total"]["p50_ms"], "queries": rep["queries"]}


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.1f}%"


def summary_table(rows: list[dict[str, Any]]) -> str:
    head = ("| method | classifier cell accuracy | recall@1 <= 0.5 m | recall@1 <= 1 m | recall@1 <= 2 m "
            "| recall@5 <= 1 m | voted cell accuracy | median error | p95 error | query p50 |")
    lines = [head, "|" + "---|" * 10]
    for r in rows:
        lines.append(
            f"| {r['method']} | {_pct(r.get('classifier_accuracy'))} | {_pct(r.get('recall@1_0.5m'))} "
            f"| {_pct(r.get('recall@1_1m'))} | {_pct(r.get('recall@1_2m'))} | {_pct(r.get('recall@5_1m'))} "
            f"| {_pct(r['accuracy'])} | {r['median_m']:.2f} m | {r['p95_m']:.2f} m | {r['latency_p50_ms']:.1f} ms |")
    return "\n".join(lines)


def control_gap(rows: list[dict[str, Any]], key: str = "recall@1_1m") -> dict[str, Any] | None:
    """How far the best trained row's ``key`` lies above the untrained control's (points); a benchmark
    where it is small does not need learning."""
    ctrl = [r for r in rows if "control" in r["method"] and r.get(key) is not None]
    rest = [r for r in rows if "control" not in r["method"] and r.get(key) is not None]
    if not ctrl or not rest:
        return None
    best = max(rest, key=lambda r: r[key])
    return {"measure": key, "best": best["method"], "best_value": best[key], "control_value": ctrl[0][key],
            "gap_points": 100 * (best[key] - ctrl[0][key])}


def summary_markdown(summary: dict[str, Any]) -> str:
    """The demo's summary.md: the setup, the table, stage times, tracking, sensors and each row's plots."""
    cfg = summary["config"]
    t = summary["timings_s"]
    rows = summary["results"]
    parts = [
        "# placerec demo",
        "",
        f"Synthetic warehouse aisle, 438 cells (1 ft grid), {cfg['sweeps']} sweeps at {cfg['image_size']} px; "
        f"index = the reference sweeps (grid poses), queries = {rows[0]['queries'] if rows else 0} images of the "
        "held-out days" + (" at robot poses the references never had (anywhere in the aisle, both driving "
                           "directions and turns; a bank of lights off, moved boxes, occluders, blur, tilt, "
                           "exposure)" if cfg.get("queries", "robot") == "robot" else
                           " on the grid poses again (the near-duplicate split)") +
        f". Network input {cfg['input_size']} px; radial-patch pretraining ({cfg['patches']} patches, "
        f"{cfg['pretrain_labels']} labels) {cfg['pretrain_epochs']} epoch(s) on {cfg['unlabelled']} unlabelled "
        f"images; 438-cell classifiers (the thesis's task) fine-tuned {cfg['train_epochs']} epoch(s) from its "
        f"{stages_text(cfg['init_stages'])} and from ImageNet (random init against both, over 3 seeds: "
        "docs/RESULTS.md §2); each classifier's backbone "
        "is the embedding its index stores. Classifier cell accuracy: the classifier's own top-1 cell (thesis "
        "Table 4.2's measure); recall@k: a reference within the radius of the query's true position among the "
        "index's k nearest; voted cell accuracy: 5 neighbours vote on the cell.",
        "",
        summary_table(rows),
        "",
    ]
    gap = control_gap(rows)
    if gap:
        parts += [f"Best trained row ({gap['best']}) against the untrained control, recall@1 within 1 m: "
                  f"{100 * gap['best_value']:.1f}% vs {100 * gap['control_value']:.1f}%, "
                  f"{gap['gap_points']:+.1f} points" + (" (under 15 points: the benchmark barely needs learning)"
                                                         if gap["gap_points"] < 15 else "") + ".", ""]
    parts += [
        f"Stage times: render {t.get('render', 0):.0f} s, pretrain {t.get('pretrain', 0):.0f} s, "
        f"fine-tune {t.get('train', 0):.0f} s"
        + (f" (from ImageNet: {t['train_imagenet']:.0f} s)" if "train_imagenet" in t else "") + ", "
        + (f"adapt {t['adapt']:.0f} s, " if "adapt" in t else "") + "index+evaluate "
        + ", ".join(f"{r['build_s'] + r['evaluate_s']:.0f} s" for r in rows)
        + (f", tracking {t['track']:.0f} s" if "track" in t else "")
        + (f", sensors {t['sensors']:.0f} s" if "sensors" in t else "") + " (0 s: already on disk).",
        "",
        "The untrained row is the control: a trained row below it learned nothing at this budget that the "
        "place task needs.",
        "",
        "Reduced settings for 2 CPU cores; `placerec demo --full` runs the published ones (224 px, 100 epochs).",
        "",
    ]
    parts += _tracking_markdown(summary.get("tracking")) + _sensors_markdown(summary.get("sensors"))
    for r in rows:
        parts += [f"## {r['method']}", "", f"![recall]({r['report']}/recall_at_k.png) "
                  f"![error]({r['report']}/error_histogram.png)", "",
                  f"Worst queries: ![worst]({r['report']}/worst_queries.png)", ""]
    return "\n".join(parts)


def _tracking_markdown(tr: dict[str, Any] | None) -> list[str]:
    from placerec.tracking.track import TRACK_ROTATIONS

    if not tr:
        return []
    a, b = tr["tracker"], tr["single_image"]
    return [
            "## Tracking the held-out drives",
            "",
            f"{tr['frames']} frames of continuous drives with wheel odometry and one kidnap each, index: "
            f"{tr['method']}; particle filter (placerec track), {TRACK_ROTATIONS} yaw rotations per frame.",
            "",
            "| | cell accuracy | within 0.5 m | error p50 / p95 | kidnap recovery (frames) |",
            "|---|---|---|---|---|",
            f"| tracker | {100 * a['accuracy']:.1f}% | {100 * a['within_fix_radius']:.1f}% | "
            f"{a['error_m']['p50']:.2f} / {a['error_m']['p95']:.2f} m | "
            + ", ".join(str(k["frames_to_recover"]) for k in tr["kidnaps"]) + " |",
            f"| single image | {100 * b['accuracy']:.1f}% | | {b['error_m']['p50']:.2f} / "
            f"{b['error_m']['p95']:.2f} m | |",
            "",
            f"![trajectory]({tr['report']}/trajectory.png)",
            "",
        ]


def _sensors_markdown(sens: dict[str, Any] | None) -> list[str]:
    if not sens:
        return []
    parts = ["## Other sensors: camera, UWB and 60 GHz, fused", "",
                  "A cell classifier per sensor of the same samples (the camera: the off-the-shelf EfficientNet-Lite0 "
                  "descriptors of the training images, each query matched to them at the index's 8 yaw turns; "
                  "the 32-slot UWB ranges and the 10 RSSI values: a trained MLP each), fused late: their class "
                  "posteriors multiplied over the sensors a query has, each raised to a weight and mixed with the "
                  "uniform posterior by a floor, both fitted on the tuning day (split=tune), so it answers from "
                  "any subset. "
                  "Published (438 cells, early fusion with sensor dropout): camera 92.6%, UWB 59.0%, 60 GHz 24.7%, "
                  "fused 90.7%.", "",
                  "| sensors used | cell accuracy | median error | within 0.5 m |", "|---|---|---|---|"]
    for name, c in sens["cases"].items():
        parts.append(f"| {name} | {100 * c['accuracy']:.1f}% | {c['error_median_m']:.2f} m | "
                     f"{100 * c['within_0.5m']:.1f}% |")
    parts.append("")
    return parts
