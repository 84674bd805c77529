"""Place models of other sensors and their fusion (``placerec train --sensors``, ``placerec evaluate``).

One model type serves every case: :class:`~placerec.models.sensors.FusionNet` with one encoder per
named sensor (one sensor: a per-sensor model; several: fusion with sensor dropout). Tasks:
``classify`` (cells or sections, cross-entropy), ``regress`` (x,y in metres, L1 on standardised
coordinates) and ``embed`` (an L2-normalised descriptor for an index of sensor readings,
:mod:`placerec.sensor_index`; losses as the image embedding's: ``ce``, a cosine classifier over places,
or ``triplet``, batch-hard triplets on batches of 4 samples per place). The training loop, log, plot
and resume are :func:`placerec.training.trainer.fit`'s.

Checkpoint (``torch.save`` of a dict, format ``placerec.sensor_model``): the sensors, task, label,
encoder settings, input shapes, classes with their mean x,y (classify) or the coordinate mean and
scale (regress), the frozen camera embedder's name and input size, the state dict (the cosine
classifier of an ``ce`` embedding apart, as ``classifier_state``) and the history.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from placerec.core.errors import OptionError, PlacerecError
from placerec.core.io import save_torch, write_json
from placerec.data.manifest import Manifest, place_labels, read_manifest
from placerec.models.sensors import FusionNet
from placerec.sensors.data import POINTS, SENSORS, SensorData, load_sensor_data, log_range
from placerec.training.tasks.embed import LOSSES, batch_hard_triplet, pk_order
from placerec.training.tasks.labelled import split_rows
from placerec.training.trainer import OptimConfig, RunFiles, Task, fit, resumed_state, seeded_order, settings_diff

log = logging.getLogger(__name__)

SENSOR_FORMAT = "placerec.sensor_model"
# range: a CNN on the range image; points: PointNet; scan: no network, each sweep matched to the training sweeps
# over every azimuth shift (placerec.sensors.scan): measured 66.2% against the CNN's 16.3% on robot revisits
LIDAR_ENCODERS = ("auto", "range", "points", "scan")  # auto: scan wherever it can answer (classify, alone or late)
# mlp: the frozen embedding into a trained network (the early fusion's input too); match: no network, each image
# at the index's yaw turns matched to the training rows' descriptors (placerec.sensors.match): on robot revisits
# 67.9% against the mlp's 10.6% (docs/RESULTS.md §13); auto: match wherever it can answer (classify, alone or late)
CAMERA_ENCODERS = ("auto", "mlp", "match")
# the frozen camera embedder's input side per encoder: match at the index's 224 (chosen on a tuning day: 57.3%
# against 56.8% at 128), mlp at 128 (its network learns on top; measured at 128 since issue #28)
CAMERA_SIZES = {"mlp": 128, "match": 224}
SENSOR_VERSION = 1
TASKS = ("classify", "regress", "embed")
BEFORE_MATCH = {"camera_encoder": "mlp", "camera_size": 128, "lidar_encoder": "range"}  # files written before


@dataclass(frozen=True)
class SensorSpec:
    """What a sensor model is (see the module docstring)."""

    sensors: tuple[str, ...] = ("uwb",)
    task: str = "classify"
    label: str = "cell"
    lidar_encoder: str = "auto"
    dim: int = 128
    drop: float = 0.5  # sensor dropout (early fusion only)
    fusion: str = "late"  # several sensors: late (a model per sensor, posteriors multiplied) or early (one net)
    camera_model: str = "efficientnet_lite0"
    camera_size: int = 0  # 0: the encoder's (CAMERA_SIZES)
    val_fraction: float = 0.1
    embed_loss: str = "ce"  # embed: ce (cosine classifier over places) or triplet
    embed_dim: int = 128  # embed: descriptor dimension
    lidar_points: int = POINTS  # points per sweep for the point encoder (a VLP-16 sweep has ~29k)
    camera_encoder: str = "auto"

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise OptionError(f"--task {self.task}: sensor models do {', '.join(TASKS)}")
        if self.task == "embed" and self.embed_loss not in LOSSES:
            raise OptionError(f"--embed-loss must be one of {', '.join(LOSSES)}, got {self.embed_loss!r}")
        if not 16 <= self.lidar_points <= 200_000:
            raise OptionError(f"--lidar-points must lie in [16, 200000], got {self.lidar_points}")
        if not 2 <= self.embed_dim <= 4096:
            raise OptionError(f"--proj-dim must lie in [2, 4096] for a sensor embedding, got {self.embed_dim}")
        if self.lidar_encoder not in LIDAR_ENCODERS:
            raise OptionError(f"--lidar-encoder must be auto, range, points or scan, got {self.lidar_encoder!r}")
        early = len(self.sensors) > 1 and self.fusion == "early"
        matchable = self.task == "classify" and not early  # a matcher answers place posteriors, never a feature
        if self.lidar_encoder == "auto":  # resolved here, so a model file names what it is
            object.__setattr__(self, "lidar_encoder", "scan" if matchable else "range")
        if self.lidar_encoder == "scan" and "lidar" in self.sensors and not matchable:
            raise OptionError("--lidar-encoder scan matches sweeps to references (no network): it answers --task "
                              "classify, alone or in a --fusion late")
        if self.camera_encoder not in CAMERA_ENCODERS:
            raise OptionError(f"--camera-encoder must be auto, mlp or match, got {self.camera_encoder!r}")
        if self.camera_encoder == "auto":
            object.__setattr__(self, "camera_encoder", "match" if matchable else "mlp")
        if self.camera_size == 0:
            object.__setattr__(self, "camera_size", CAMERA_SIZES[self.camera_encoder])
        if self.camera_encoder == "match" and "camera" in self.sensors and not matchable:
            raise OptionError("--camera-encoder match matches images to references (no network): it answers --task "
                              "classify, alone or in a --fusion late")
        if not 0 <= self.drop < 1:
            raise OptionError(f"--sensor-dropout must lie in [0, 1), got {self.drop}")
        if self.fusion not in ("late", "early"):
            raise OptionError(f"--fusion must be late or early, got {self.fusion!r}")
        if self.fusion == "late" and self.task != "classify" and len(self.sensors) > 1:
            raise OptionError(f"--fusion late combines class posteriors: --task {self.task} with several sensors "
                              "needs --fusion early (one network, one answer)")


def _tensors(data: SensorData, sensors: tuple[str, ...], idx: np.ndarray
             ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    inputs = {s: torch.from_numpy(np.ascontiguousarray(data.values[s][idx])) for s in sensors}
    present = torch.from_numpy(np.stack([data.present[s][idx] for s in sensors], 1))
    return inputs, present


@dataclass
class Targets:
    values: np.ndarray  # [N] class index (-1 unknown) or [N, 2] standardised x,y
    head: dict[str, Any] = field(default_factory=dict)


def make_targets(manifest: Manifest, spec: SensorSpec, tr: np.ndarray) -> Targets:
    xy = np.array([[number(r.get("x")), number(r.get("y"))] for r in manifest.rows], np.float64)
    if spec.task == "regress":  # classify and embed: places
        if not np.isfinite(xy[tr]).all():
            raise PlacerecError(f"{manifest.source}: regress needs finite x and y on every training row")
        mean, scale = xy[tr].mean(0), xy[tr].std(0) + 1e-6
        return Targets(((xy - mean) / scale).astype(np.float32), {"mean": mean.tolist(), "scale": scale.tolist()})
    labels = place_labels(manifest.rows, manifest.columns, spec.label, str(manifest.source))
    classes = sorted(set(labels[tr].tolist()), key=lambda c: (len(c), c))
    index = {c: i for i, c in enumerate(classes)}
    y = np.array([index.get(c, -1) for c in labels], np.int64)
    class_xy = [np.nanmean(xy[tr][labels[tr] == c], 0).tolist() if np.isfinite(xy).any() else [np.nan, np.nan]
                for c in classes]
    return Targets(y, {"classes": classes, "class_xy": class_xy})


def number(v: Any) -> float:
    """A manifest field as a float (NaN where empty or not a number)."""
    try:
        return float(v)
    except (TypeError, ValueError):
        return float("nan")


class SensorTask(Task):
    def __init__(self, net: FusionNet, data: SensorData, targets: Targets, tr: np.ndarray, va: np.ndarray,
                 spec: SensorSpec, optim: OptimConfig, meta: dict[str, Any]) -> None:
        from torch import nn

        from placerec.models.heads import CosineClassifier

        self.body, self.data, self.targets, self.tr, self.va = net, data, targets, tr, va
        self.spec, self.optim, self.meta = spec, optim, meta
        self.classifier = (CosineClassifier(spec.embed_dim, len(targets.head["classes"]))
                           if spec.task == "embed" and spec.embed_loss == "ce" else None)
        self.net = net if self.classifier is None else nn.ModuleDict({"body": net, "classifier": self.classifier})
        self.name = f"{spec.task} ({'+'.join(spec.sensors)})"
        self.monitor = {"classify": "val_acc", "regress": "val_l1_m", "embed": "val_recall1"}[spec.task]
        self.mode = "min" if spec.task == "regress" else "max"

    def batches(self, epoch: int) -> list[np.ndarray]:
        if self.spec.task == "embed" and self.spec.embed_loss == "triplet":  # 4 samples per place (positives)
            order = self.tr[pk_order(self.targets.values[self.tr], 4, self.optim.seed, epoch)]
        else:
            order = self.tr[seeded_order(len(self.tr), self.optim.seed, epoch)]
        b = self.optim.batch
        return [order[i:i + b] for i in range(0, len(order), b) if len(order[i:i + b]) > 1]

    def _loss(self, out: torch.Tensor, idx: np.ndarray) -> tuple[torch.Tensor, dict[str, float]]:
        y = torch.from_numpy(self.targets.values[idx])
        if self.spec.task == "embed":
            e = F.normalize(out.float(), dim=1)
            if self.classifier is None:
                return batch_hard_triplet(e, y), {"n": len(idx)}
            out = self.classifier(e)
        if self.spec.task in ("classify", "embed"):
            return F.cross_entropy(out, y), {"acc": float((out.argmax(1) == y).float().mean()), "n": len(idx)}
        scale = torch.tensor(self.targets.head["scale"], dtype=torch.float32)
        l1 = (out - y).abs()
        return l1.mean(), {"l1_m": float((l1.detach() * scale).mean()), "n": len(idx)}

    def step(self, batch: np.ndarray) -> tuple[torch.Tensor, dict[str, float]]:
        inputs, present = _tensors(self.data, self.spec.sensors, batch)
        return self._loss(self.body(inputs, present), batch)

    def _embed(self, idx: np.ndarray) -> torch.Tensor:
        outs = []
        for i in range(0, len(idx), 256):
            inputs, present = _tensors(self.data, self.spec.sensors, idx[i:i + 256])
            outs.append(F.normalize(self.body(inputs, present).float(), dim=1))
        return torch.cat(outs)

    def validate(self, epoch: int) -> dict[str, float]:
        if len(self.va) == 0:
            return {}
        if self.spec.task == "embed":  # recall@1 of the validation rows among the training rows
            y = self.targets.values[self.va]
            seen = y >= 0
            if not seen.any():
                return {}
            near = torch.cdist(self._embed(self.va[seen]), self._embed(self.tr)).argmin(1).numpy()
            return {"recall1": float(np.mean(self.targets.values[self.tr][near] == y[seen]))}
        inputs, present = _tensors(self.data, self.spec.sensors, self.va)
        _, m = self._loss(self.body(inputs, present), self.va)
        m.pop("n")
        return m

    def state(self) -> dict[str, Any]:
        return {}

    def save_run(self, files: RunFiles, state: dict[str, Any], history: list[dict[str, float]], is_best: bool) -> None:
        ck = self.checkpoint(history)
        save_torch(files.last, {**ck, "train_state": state})
        if is_best:
            save_torch(files.best, {**ck, "best_epoch": len(history)})
        write_json(files.config, self.meta)

    def checkpoint(self, history: list[dict[str, float]]) -> dict[str, Any]:
        return {"format": SENSOR_FORMAT, "version": SENSOR_VERSION, "spec": {**asdict(self.spec),
                "sensors": list(self.spec.sensors)}, "head": self.targets.head, "shapes": self.meta["shapes"],
                "state": {k: v.detach().cpu() for k, v in self.body.state_dict().items()},
                **({"classifier_state": {k: v.detach().cpu() for k, v in self.classifier.state_dict().items()}}
                   if self.classifier is not None else {}),
                "meta": {**self.meta, "history": history}}


def read_rows(path: str | Path, sensors: tuple[str, ...], skip_bad: bool = False) -> Manifest:
    """The manifest of sensor samples at ``path``: image files must exist where the camera is one of
    ``sensors``, unless ``skip_bad`` (then a bad image is a missing camera reading, like any bad reading)."""
    return read_manifest(path, images="camera" in sensors and not skip_bad, skip_bad=skip_bad)


def train_sensors(manifest_path: str | Path, out: str | Path, spec: SensorSpec = SensorSpec(),
                  optim: OptimConfig = OptimConfig(epochs=30, lr=1e-3, batch=64, optimizer="adam"),
                  resume: bool = False, skip_bad: bool = False, overwrite: bool = False) -> Path:
    """Train a sensor model on the non-test rows of a manifest; writes ``out`` (best by validation),
    ``<out>.last.pt`` (resumable), ``<out>.log.csv``, ``<out>.png`` and ``<out>.config.json``.

    Several sensors with ``fusion="late"``: one model per sensor (``<out>.<sensor>.pt`` and its run
    files), then ``out`` holds them all; its answer multiplies the class posteriors of the sensors a
    sample has (a product of experts), each calibrated on the validation rows (:func:`calibrate`).
    Measured on the built-in warehouse (benchmarks/sensors.py):
    camera + UWB + 60 GHz 75.0% against 58.9% for the early fusion with sensor dropout, and all four
    86.3% against 66.8%, where the best single sensor (LiDAR) had 76.4%.

    Rows with none of the model's readings are not trained on. ``skip_bad``: a bad reading counts as
    missing (:func:`placerec.sensors.data.load_sensor_data`) instead of stopping the run."""
    from placerec.core.outputs import SENSOR_MODEL, check_checkpoint_out

    out = Path(out)
    if len(spec.sensors) > 1 and spec.fusion == "late":
        return _train_late(manifest_path, out, spec, optim, resume, skip_bad, overwrite)
    manifest = read_rows(manifest_path, spec.sensors, skip_bad)
    manifest = manifest.trainable()
    check_checkpoint_out(out, [manifest_path], SENSOR_MODEL, resume, overwrite)
    tr, va = split_rows(manifest, spec.val_fraction, optim.seed)
    targets = make_targets(manifest, spec, tr)
    data = load_sensor_data(manifest, spec.sensors, spec.lidar_encoder, camera_config(spec), skip_bad=skip_bad,
                            points=spec.lidar_points)
    for s in spec.sensors:
        if not data.present[s][tr].any():
            raise PlacerecError(f"{manifest.source}: no training row has a {s} reading")
    some = np.any([data.present[s] for s in spec.sensors], 0)
    if not some[tr].all() or not some[va].all():
        log.info("%d row(s) without a %s reading are left out", int((~some[tr]).sum() + (~some[va]).sum()),
                 "/".join(spec.sensors))
    tr, va = tr[some[tr]], va[some[va]]
    if spec.task != "regress":  # validation rows of places no training row has cannot be scored
        va = va[targets.values[va] >= 0]
    if matcher_kind(spec):
        return _fit_matcher(out, spec, targets, tr, va, manifest_path, data, manifest, skip_bad)
    shapes = {s: tuple(int(d) for d in data.values[s].shape[1:]) for s in spec.sensors}
    n_out = _n_out(spec, targets.head)
    torch.manual_seed(optim.seed)
    net = FusionNet(spec.sensors, shapes, n_out, spec.lidar_encoder, spec.dim, spec.drop)
    from placerec.models.sensors import RadioEncoder

    for s in spec.sensors:
        enc = net.encoders[s]
        if isinstance(enc, RadioEncoder):
            enc.fit_scaling(torch.from_numpy(data.values[s][tr]))
    meta = {"data": str(Path(manifest_path).resolve()), "train_rows": int(len(tr)), "val_rows": int(len(va)),
            "shapes": {s: list(v) for s, v in shapes.items()}, "optim": asdict(optim)}
    task = SensorTask(net, data, targets, tr, va, spec, optim, meta)
    if len(va) == 0:
        task.monitor = None
    last = out.with_suffix(".last.pt")
    now = {**asdict(spec), "sensors": list(spec.sensors)}

    def same_data(ck: dict[str, Any]) -> str | None:
        prev = ck.get("meta") or {}
        here = (meta["data"], meta["train_rows"], meta["shapes"], targets.head.get("classes"))
        if (prev.get("data"), prev.get("train_rows"), prev.get("shapes"), ck["head"].get("classes")) == here:
            return None
        return (f"{prev.get('data')} ({prev.get('train_rows')} training rows, {len(ck['head'].get('classes') or [])} "
                f"places), not on {meta['data']} ({meta['train_rows']}, {len(targets.head.get('classes') or [])})")

    state = resumed_state(last, _read, lambda ck: settings_diff(ck["spec"], now), same_data, best=out,
                          optim=optim) if resume else None
    log.info("training %s on %s: %d rows (%d validation), %d outputs", spec.task, "+".join(spec.sensors), len(tr),
             len(va), n_out)
    fit(task, optim, RunFiles(best=out, last=last), state)
    if spec.task == "classify" and len(va):
        calibrate(out, data, targets.values, va)
    return out


TEMPERATURES = np.geomspace(0.25, 8.0, 41)


def camera_config(spec: SensorSpec, cache: bool = True, views: bool = False) -> dict[str, object]:
    """How the camera's images become inputs (:func:`placerec.sensors.data.load_sensor_data`): the frozen
    embedder, its input size, whether the embedding cache is used, and for the match encoder's queries
    (``views``) the yaw turns each image is embedded at (the index's, :data:`QUERY_ROTATIONS`)."""
    from placerec.inference.build import QUERY_ROTATIONS

    return {"model": spec.camera_model, "size": spec.camera_size, "cache": cache,
            "rotations": QUERY_ROTATIONS if views and spec.camera_encoder == "match" else 1}


def _camera_input(manifest: Manifest, spec: SensorSpec, skip_bad: bool, views: bool) -> tuple[np.ndarray, np.ndarray]:
    data = load_sensor_data(manifest, ("camera",), camera=camera_config(spec, views=views), skip_bad=skip_bad)
    return data.values["camera"], data.present["camera"]


def _matcher(kind: str, refs: np.ndarray, labels: np.ndarray, n_classes: int, scale: float = 1.0) -> Any:
    if kind == "scan":
        from placerec.sensors.scan import ScanMatcher

        return ScanMatcher(refs, labels, n_classes, scale)
    from placerec.sensors.match import ViewMatcher

    return ViewMatcher(refs, labels, n_classes, scale)


def matcher_kind(spec: SensorSpec) -> str | None:
    """``scan`` or ``match`` for a single-sensor model that matches references (no network), else None."""
    if spec.sensors == ("lidar",) and spec.lidar_encoder == "scan":
        return "scan"
    return "match" if spec.sensors == ("camera",) and spec.camera_encoder == "match" else None


def _fit_matcher(out: Path, spec: SensorSpec, targets: Targets, tr: np.ndarray, va: np.ndarray,
                 manifest_path: str | Path, data: SensorData, manifest: Manifest, skip_bad: bool) -> Path:
    if matcher_kind(spec) == "scan":
        sweeps = data.values["lidar"]
        return _fit_refs(out, spec, targets, tr, va, manifest_path, "scan", lambda i: log_range(sweeps[i, 0]),
                         lambda i: log_range(sweeps[i, 0]))
    return _fit_refs(out, spec, targets, tr, va, manifest_path, "match", lambda i: data.values["camera"][i],
                     lambda i: _camera_input(manifest.subset(i), spec, skip_bad, True)[0])  # queries: every turn


def _fit_refs(out: Path, spec: SensorSpec, targets: Targets, tr: np.ndarray, va: np.ndarray,
              manifest_path: str | Path, kind: str, refs_of: Callable[[np.ndarray], np.ndarray],
              queries_of: Callable[[np.ndarray], np.ndarray]) -> Path:
    """A model with no network (the ``scan`` LiDAR, the ``match`` camera): the training rows' inputs
    (``refs_of(rows)``) as references and their places (the training rows' places, as a network's: a late
    fusion's members must know the same ones); the distance scale and temperature fitted on the validation rows
    (of those places; their negative log-likelihood, inputs ``queries_of(rows)``), as the networks' temperature
    is, so that a late fusion weighs it by how sure it really is (without validation rows: the scale of the
    references' distances to other places, temperature 1). Then the validation rows join the references
    (float16): a matcher is only as good as the days it keeps, and nothing was fitted on them but two numbers."""
    head = {**targets.head, "temperature": 1.0}
    refs = refs_of(tr)
    matcher = _matcher(kind, refs, targets.values[tr], len(head["classes"]))
    own = matcher.distances(refs)  # no validation rows: the scale is each reference's distance to another place
    own[np.arange(len(tr)), targets.values[tr]] = np.inf
    finite = own.min(1)[np.isfinite(own.min(1))]
    head["scale"] = float(np.median(finite)) if len(finite) else 1.0
    if len(va):
        d = matcher.distances(queries_of(va))
        scale = float(np.median(d.min(1))) or head["scale"]
        target = torch.from_numpy(targets.values[va])
        nll = [float(F.cross_entropy(torch.from_numpy(-d / (scale * t)), target)) for t in TEMPERATURES]
        head.update(scale=scale, temperature=float(TEMPERATURES[int(np.argmin(nll))]))
        log.info("%s: %d references (%d training and %d validation rows); validation accuracy %.1f%%, temperature "
                 "%.2f", out.name, len(tr) + len(va), len(tr), len(va),
                 100 * float((d.argmin(1) == targets.values[va]).mean()), head["temperature"])
    sensor = spec.sensors[0]
    shapes = {sensor: list(refs.shape[1:]) if kind == "match" else [2, *refs.shape[1:]]}
    kept = np.concatenate([tr, va])
    save_torch(out, {"format": SENSOR_FORMAT, "version": SENSOR_VERSION, "spec": {**asdict(spec),
                     "sensors": list(spec.sensors)}, "head": head, "shapes": shapes,
                     kind: {"refs": torch.from_numpy(np.concatenate([refs, refs_of(va)]).astype(np.float16)),
                            "labels": torch.from_numpy(targets.values[kept])}, "state": {},
                     "meta": {"data": str(Path(manifest_path).resolve()), "train_rows": int(len(tr)),
                              "val_rows": int(len(va)), "references": int(len(kept)), "history": []}})
    return out


def calibrate(path: Path, data: SensorData, y: np.ndarray, va: np.ndarray) -> float:
    """Temperature scaling (Guo et al., "On Calibration of Modern Neural Networks", 2017): the T in
    :data:`TEMPERATURES` that minimises the negative log-likelihood of softmax(logits / T) on the
    validation rows, stored in the best checkpoint's head. Late fusion multiplies the members'
    posteriors, so each must say how sure it really is: an over-confident weak sensor would outvote a
    good one."""
    ck = _read(path)
    model = SensorModel(path, ck)
    with torch.inference_mode():
        inputs, present = _tensors(data, model.spec.sensors, va)
        logits = model.net(inputs, present).double()
    target = torch.from_numpy(y[va])
    nll = [float(F.cross_entropy(logits / t, target)) for t in TEMPERATURES]
    best = float(TEMPERATURES[int(np.argmin(nll))])
    ck["head"]["temperature"] = best
    save_torch(path, ck)
    log.info("%s: temperature %.2f (validation NLL %.3f at T = 1, %.3f calibrated)", path.name, best,
             float(F.cross_entropy(logits, target)), min(nll))
    return best


def _n_out(spec: SensorSpec, head: dict[str, Any]) -> int:
    return {"classify": len(head.get("classes", [])), "regress": 2, "embed": spec.embed_dim}[spec.task]


def combine_late(parts: dict[str, Path], out: str | Path, manifest_path: str | Path | None = None,
                 skip_bad: bool = False) -> Path:
    """One late-fusion model file from single-sensor classifiers trained on the same rows; with a manifest that
    has ``split=tune`` rows, each member's weight and floor in the fusion are fitted on them (:func:`fit_weights`)."""
    members = {s: _read(p) for s, p in parts.items()}
    for s, m in members.items():
        if m.get("fusion") == "late" or len(m["spec"]["sensors"]) != 1 or m["spec"]["task"] != "classify":
            raise PlacerecError(f"{parts[s]}: late fusion needs single-sensor classify models")
    if len({tuple(m["head"]["classes"]) for m in members.values()}) != 1:
        raise PlacerecError("the per-sensor models know different places; train them on the same rows")
    first = next(iter(members.values()))["spec"]
    sensors = [s for s in SENSORS if s in members]
    ck = {"format": SENSOR_FORMAT, "version": SENSOR_VERSION, "fusion": "late",
          "spec": {**first, "sensors": sensors, "fusion": "late"}, "members": members}
    tune = _tuning_rows(manifest_path, tuple(sensors), skip_bad) if manifest_path is not None else None
    if tune is not None:
        ck["weights"], ck["floors"], ck["calibration"] = fit_weights(SensorModel(out, ck), tune, skip_bad)
    elif manifest_path is not None:
        log.info("%s: no split=tune rows; the fusion weighs its members by their temperatures from the validation "
                 "rows (held-out days of references: sure where the queries' days are not). Add tuning rows "
                 "(synth warehouse --tuning-days, or split=tune rows of other days) to calibrate it", manifest_path)
    save_torch(out, ck)
    return Path(out)


def _tuning_rows(manifest_path: str | Path, sensors: tuple[str, ...], skip_bad: bool) -> Manifest | None:
    man = read_rows(manifest_path, sensors, skip_bad)
    if "split" not in man.columns or not any(r["split"] == "tune" for r in man.rows):
        return None
    return man.split("tune")


def fit_weights(model: SensorModel, tune: Manifest, skip_bad: bool = False
                ) -> tuple[dict[str, float], dict[str, float], dict[str, Any]]:
    """Each member's weight and floor in a late fusion, fitted jointly on tuning rows (days apart from the
    references and from the queries reported): the answer is softmax(sum over the sensors a row has of
    w_s log((1 - e_s) p_s + e_s / C)), and the weights w_s >= 0 and floors e_s in [0, 1) minimise its negative
    log-likelihood there. A weight is a temperature per sensor, fitted together (Guo et al. 2017 fit one per
    model alone), so a sensor that is sure and wrong on new days is turned down and one that helps is turned up;
    a floor mixes a member's posterior with the uniform one, so a member sure of a wrong place on one row can
    lower the right place by at most w_s log(C / e_s) instead of vetoing it (a robust product of experts).
    Returns the weights, the floors and what they were fitted on."""
    data = model.read(tune, skip_bad)
    index = {c: i for i, c in enumerate(model.head["classes"])}
    y = np.array([index.get(c, -1) for c in place_labels(tune.rows, tune.columns, model.spec.label,
                                                         str(tune.source))], np.int64)
    names = list(model.members)
    keep = y >= 0
    if not keep.any():
        raise PlacerecError(f"{tune.source}: none of its split=tune rows is a place the models know; tune on "
                            "queries of the mapped places")
    if not keep.all():
        log.warning("%s: %d of %d split=tune rows are at places the models do not know: the fusion is fitted on the "
                    "other %d", tune.source, int((~keep).sum()), len(keep), int(keep.sum()))
    unseen = [s for s in names if not data.present[s][keep].any()]
    if unseen:
        log.warning("%s: no split=tune row has a %s reading: %s weight and floor stay at the fit's start (1 and "
                    "0.018), not fitted", tune.source, ", ".join(unseen), "its" if len(unseen) == 1 else "their")
    stacked = torch.from_numpy(member_log_probs(model, data)[keep])  # [N, S, C]
    target = torch.from_numpy(y[keep])
    w, e = fusion_minimising_nll(stacked, target)
    fused = fuse_log_probs(stacked, w, e)
    before, after = float(F.cross_entropy(stacked.sum(1), target)), float(F.cross_entropy(fused, target))
    weights = {s: round(float(v), 4) for s, v in zip(names, w)}
    floors = {s: round(float(v), 4) for s, v in zip(names, e)}
    acc = float((fused.argmax(1) == target).double().mean())
    log.info("fusion on %d tuning rows of %s: weights %s, floors %s (NLL %.3f at weight 1, %.3f fitted; "
             "accuracy %.1f%%)", int(keep.sum()), tune.source, ", ".join(f"{s} {v:.2f}" for s, v in weights.items()),
             ", ".join(f"{s} {v:.2f}" for s, v in floors.items()), before, after, 100 * acc)
    return weights, floors, {"split": "tune", "rows": int(keep.sum()), "data": str(Path(tune.source).resolve()),
                             "nll_unweighted": before, "nll": after}


def member_log_probs(model: SensorModel, data: SensorData) -> np.ndarray:
    """``[N, S, C]`` each member's log posterior of a late fusion on ``data``'s rows (0 where a row lacks it)."""
    return np.stack([np.where(data.present[s][:, None], m.predict(data, (s,))["log_prob"], 0.0)
                     for s, m in model.members.items()], 1)


def fuse_log_probs(stacked: torch.Tensor, w: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
    """``[N, C]`` fused logits sum_s w_s log((1 - e_s) p_s + e_s / C) of the members' log posteriors ``stacked``
    ``[N, S, C]``, weights ``w`` and floors ``e`` ``[S]``. A member a row lacks (its log posterior 0 on every
    place) adds the same to every place, so it changes nothing."""
    e = e.to(stacked.dtype)
    return _fused(stacked, w.to(stacked.dtype), torch.log(e), torch.log1p(-e))  # e = 0: log e = -inf, log p


def _fused(stacked: torch.Tensor, w: torch.Tensor, log_e: torch.Tensor, log_kept: torch.Tensor) -> torch.Tensor:
    """:func:`fuse_log_probs` from each floor's log e and log(1 - e) (``[S]``; the fit passes them from a logit,
    finite where e is near 0)."""
    floored = torch.logaddexp(log_kept[None, :, None] + stacked, log_e[None, :, None] - float(np.log(stacked.shape[2])))
    return (floored * w[None, :, None]).sum(1)


PRIOR_SIGMA = 2.0  # the spread of the fit's Gaussian prior on each log weight and floor logit, about its start


def fusion_minimising_nll(stacked: torch.Tensor, target: torch.Tensor, floors: bool = True
                          ) -> tuple[torch.Tensor, torch.Tensor]:
    """``[S]`` weights w >= 0 (from 1) and floors e in [0, 1) (from 0.018) of the members' log posteriors
    ``stacked`` ``[N, S, C]`` maximising the posterior: the likelihood of ``target`` under :func:`fuse_log_probs`
    times a Gaussian prior on log w and logit e about their starts (sigma :data:`PRIOR_SIGMA`). A few tuning
    rows that the members already answer all right would otherwise drive the weights to millions (the
    likelihood alone has no finite optimum there: a new user's 12 rows did, and lost half the test answers);
    a thousand rows barely feel the prior. ``floors=False``: the weights alone, every floor 0 (the fusion
    before floors)."""
    theta = torch.zeros(stacked.shape[1], dtype=torch.float64, requires_grad=True)  # w = exp(theta)
    phi0 = -4.0
    phi = torch.full((stacked.shape[1],), phi0, dtype=torch.float64, requires_grad=floors)  # e = sigmoid(phi)
    opt = torch.optim.LBFGS([theta, phi] if floors else [theta], lr=0.5, max_iter=300, line_search_fn="strong_wolfe")
    prior = 1.0 / (2 * PRIOR_SIGMA ** 2 * len(target))

    def nll() -> torch.Tensor:
        opt.zero_grad()
        fused = (_fused(stacked, theta.exp(), F.logsigmoid(phi), F.logsigmoid(-phi)) if floors
                 else (stacked * theta.exp()[None, :, None]).sum(1))
        loss = F.cross_entropy(fused, target)
        loss = loss + prior * ((theta ** 2).sum() + ((phi - phi0) ** 2).sum() * floors)
        loss.backward()
        return loss

    opt.step(nll)
    return theta.detach().exp(), torch.sigmoid(phi.detach()) if floors else torch.zeros_like(phi.detach())


def _train_late(manifest_path: str | Path, out: Path, spec: SensorSpec, optim: OptimConfig, resume: bool,
                skip_bad: bool, overwrite: bool) -> Path:
    """Late fusion: one model per sensor (``<out>.<sensor>.pt``), then ``out`` holds them all."""
    from placerec.core.outputs import SENSOR_MODEL, check_checkpoint_out

    check_checkpoint_out(out, [manifest_path], SENSOR_MODEL, resume, overwrite)
    for s in spec.sensors:  # every member's files before the first member trains
        check_checkpoint_out(out.with_suffix(f".{s}.pt"), [manifest_path], SENSOR_MODEL, resume, overwrite)
    man = read_rows(manifest_path, spec.sensors, skip_bad)
    if not skip_bad:  # every reading readable before the first model trains
        load_sensor_data(man, tuple(x for x in spec.sensors if x != "camera"), spec.lidar_encoder)
    tune = _tuning_rows(manifest_path, spec.sensors, skip_bad)
    if tune is not None:  # the weights must have rows to be fitted on, before any member trains
        known = set(place_labels(man.trainable().rows, man.columns, spec.label, str(man.source)).tolist())
        if not known & set(place_labels(tune.rows, tune.columns, spec.label, str(tune.source)).tolist()):
            raise PlacerecError(f"{manifest_path}: none of its split=tune rows is at a place of the training rows; "
                                "the fusion's weights are fitted on queries of the mapped places (fix their "
                                f"{spec.label}, or drop split=tune)")
    parts = {}
    for s in spec.sensors:
        parts[s] = out.with_suffix(f".{s}.pt")
        log.info("late fusion: the %s model (%s)", s, parts[s])
        train_sensors(manifest_path, parts[s], replace(spec, sensors=(s,)), optim, resume=resume,
                      skip_bad=skip_bad, overwrite=overwrite)
    return combine_late(parts, out, manifest_path, skip_bad)


def _read(path: str | Path) -> dict[str, Any]:
    from placerec.core.io import load_torch

    return load_torch(path, SENSOR_FORMAT, "sensor model", "", "train it again with placerec train --sensors", "")


def trained_epochs(path: str | Path, spec: SensorSpec) -> int:
    """Epochs a sensor model was trained for with ``spec``'s sensors and fusion; 0 when it is missing,
    unreadable or made otherwise (other sensors, fusion or encoders). A late fusion file is written once its
    members are trained: their epochs (the least, over the members that train); otherwise the run's
    ``<path>.last.pt`` history (the best file stops at the best epoch); :data:`NOTHING_TO_TRAIN` for a model of
    matchers alone (the ``scan`` LiDAR, the ``match`` camera: no epochs, complete when written)."""
    try:
        ck = _read(path)
        if ck["spec"].get("sensors") != list(spec.sensors) or ck["spec"].get("fusion", "early") != spec.fusion:
            return 0
        members = list(ck["members"].values()) if ck.get("fusion") == "late" else [ck]
        for m in members:  # each sensor encoded as spec says (files before the camera encoder: mlp)
            sp = {**BEFORE_MATCH, **m["spec"]}
            if ("camera" in sp["sensors"] and sp["camera_encoder"] != spec.camera_encoder) or (
                    "lidar" in sp["sensors"] and sp["lidar_encoder"] != spec.lidar_encoder):
                return 0
        trained = [m for m in members if "scan" not in m and "match" not in m]  # matchers train nothing
        if not trained:
            return NOTHING_TO_TRAIN
        if ck.get("fusion") == "late":
            return min(int(m["meta"]["optim"]["epochs"]) for m in trained)
        return len(_read(Path(path).with_suffix(".last.pt"))["meta"].get("history", []))
    except (PlacerecError, KeyError):
        return 0


NOTHING_TO_TRAIN = 2**31 - 1  # trained_epochs of a model of matchers: done whenever it is written


def is_sensor_model(path: str | Path) -> bool:
    try:
        return Path(path).is_file() and _read(path) is not None
    except PlacerecError:
        return False


class SensorModel:
    """A trained sensor model: answers for the rows of a manifest from any subset of its sensors."""

    head: dict[str, Any]
    shapes: dict[str, tuple[int, ...]]

    @classmethod
    def from_bytes(cls, data: bytes, where: str) -> SensorModel:
        """A sensor model from a file's bytes (the copy an index of sensor embeddings keeps)."""
        from placerec.core.io import load_torch

        return cls(where, load_torch(where, SENSOR_FORMAT, "sensor model", unreadable="rebuild the index",
                                     foreign="; rebuild the index", data=data))

    def __init__(self, path: str | Path, checkpoint: dict[str, Any] | None = None) -> None:
        ck = checkpoint if checkpoint is not None else _read(path)
        sp = ck["spec"]
        self.path = Path(path)
        self.members: dict[str, SensorModel] = {}
        if ck.get("fusion") == "late":
            self.spec = SensorSpec(**{**BEFORE_MATCH, **sp, "sensors": tuple(sp["sensors"])})
            self.members = {s: SensorModel(path, m) for s, m in ck["members"].items()}
            self.weights = {s: float((ck.get("weights") or {}).get(s, 1.0)) for s in self.members}  # fit_weights
            self.floors = {s: float((ck.get("floors") or {}).get(s, 0.0)) for s in self.members}  # 0: before them
            self.calibration: dict[str, Any] | None = ck.get("calibration")  # the rows they were fitted on
            first = next(iter(self.members.values()))
            self.trained_on: str | None = first.trained_on
            self.head, self.shapes = first.head, {k: v for m in self.members.values() for k, v in m.shapes.items()}
            return
        self.spec = SensorSpec(**{**BEFORE_MATCH, **sp, "sensors": tuple(sp["sensors"])})
        self.trained_on = (ck.get("meta") or {}).get("data")  # the manifest its rows came from
        self.head = ck["head"]
        self.shapes = {s: tuple(v) for s, v in ck["shapes"].items()}
        self.matcher = None
        for kind in ("scan", "match"):  # --lidar-encoder scan, --camera-encoder match: references, no network
            if kind in ck:
                self.matcher = _matcher(kind, ck[kind]["refs"].float().numpy(), ck[kind]["labels"].numpy(),
                                        len(self.head["classes"]), self.head.get("scale", 1.0))
                return
        n_out = _n_out(self.spec, self.head)
        self.net = FusionNet(self.spec.sensors, self.shapes, n_out, self.spec.lidar_encoder, self.spec.dim)
        self.net.load_state_dict(ck["state"])
        self.net.eval()

    def read(self, manifest: Manifest, skip_bad: bool = False, use: tuple[str, ...] | None = None,
             cache: bool = True) -> SensorData:
        """The readings of the model's sensors for every row: only those in ``use`` (default all) are read,
        the others count as absent; ``skip_bad``: bad ones count as missing; ``cache``: the camera's
        embeddings go through the embedding cache (a query leaves it alone)."""
        use = self.spec.sensors if use is None else use
        if self.members:
            parts = [m.read(manifest, skip_bad, None, cache) for s, m in self.members.items() if s in use]
            return SensorData({k: v for d in parts for k, v in d.values.items()},
                              {k: v for d in parts for k, v in d.present.items()})
        lid = self.shapes.get("lidar")
        rng = lid is not None and self.spec.lidar_encoder in ("range", "scan")
        shape = (int(lid[-2]), int(lid[-1])) if lid is not None and rng else None
        points = int(lid[0]) if lid is not None and not rng else POINTS  # the point count it was trained with
        read = tuple(s for s in self.spec.sensors if s in use)
        widths = {s: int(self.shapes[s][0]) for s in read if s in ("uwb", "mmwave")}
        data = load_sensor_data(manifest, read, self.spec.lidar_encoder,
                                camera_config(self.spec, cache, views=self.matcher is not None), shape, skip_bad,
                                points, widths)
        n = len(manifest.rows)
        for s in self.spec.sensors:
            if s not in read:  # not asked for: absent on every row
                data.values[s] = np.zeros((n, *self.shapes[s]), np.float32)
                data.present[s] = np.zeros(n, bool)
        return data

    def predict(self, data: SensorData, use: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        """Answers for every row, from the sensors in ``use`` (default all of the model's) that each row
        has: ``label``, ``confidence`` and ``log_prob`` (classify), ``x``/``y`` (classify, regress),
        ``embedding`` (embed: L2-normalised) and ``used`` (the sensors each answer used, "" for none)."""
        use = self.spec.sensors if use is None else use
        if self.members:
            return self._late(data, use)
        if self.matcher is not None:
            return self._matched(data, use)
        n = len(data)
        outs = []
        present_all = np.zeros((n, len(self.spec.sensors)), bool)
        with torch.inference_mode():
            for i in range(0, n, 256):
                idx = np.arange(i, min(n, i + 256))
                inputs, present = _tensors(data, self.spec.sensors, idx)
                keep = torch.tensor([s in use for s in self.spec.sensors])
                present = present & keep[None, :]
                present_all[idx] = present.numpy()
                outs.append(self.net(inputs, present))
        out = torch.cat(outs)
        used = np.array(["+".join(s for s, p in zip(self.spec.sensors, row) if p) for row in present_all], object)
        if self.spec.task == "embed":
            return {"embedding": F.normalize(out.float(), dim=1).numpy(), "used": used}
        if self.spec.task == "classify":
            out = out / float(self.head.get("temperature", 1.0))  # calibrated at training (:func:`calibrate`)
            prob = out.softmax(1)
            conf, k = prob.max(1)
            classes = np.array(self.head["classes"], object)
            cxy = np.array(self.head["class_xy"], np.float64)
            return {"label": classes[k.numpy()], "confidence": conf.numpy(), "x": cxy[k.numpy(), 0],
                    "y": cxy[k.numpy(), 1], "used": used, "log_prob": out.log_softmax(1).numpy()}
        xy = out.numpy() * np.array(self.head["scale"]) + np.array(self.head["mean"])
        return {"x": xy[:, 0], "y": xy[:, 1], "used": used}

    def _matched(self, data: SensorData, use: tuple[str, ...]) -> dict[str, np.ndarray]:
        """A model of references' answers (the ``scan`` LiDAR, the ``match`` camera): rows without its reading (or
        with its sensor not in ``use``) get the uniform posterior and "" as the sensors used."""
        assert self.matcher is not None
        sensor = self.spec.sensors[0]
        n, k = len(data), len(self.head["classes"])
        have = data.present[sensor] & (sensor in use)
        logits = np.zeros((n, k))
        if have.any():
            x = data.values[sensor][have]
            logits[have] = self.matcher.logits(log_range(x[:, 0]) if sensor == "lidar" else x,
                                               float(self.head.get("temperature", 1.0)))
        lp = torch.from_numpy(logits).log_softmax(1).numpy()
        j = lp.argmax(1)
        classes = np.array(self.head["classes"], object)
        cxy = np.array(self.head["class_xy"], np.float64)
        return {"label": classes[j], "confidence": np.exp(lp.max(1)), "x": cxy[j, 0], "y": cxy[j, 1],
                "used": np.where(have, sensor, "").astype(object), "log_prob": lp}

    def _late(self, data: SensorData, use: tuple[str, ...]) -> dict[str, np.ndarray]:
        """Late fusion: the sum of the (floored) log posteriors of the members in ``use`` that each row has, each
        times its weight (:func:`fit_weights`, :func:`fuse_log_probs`; weight 1 and no floor in a fusion without
        tuning rows)."""
        n = len(data)
        total = np.zeros((n, len(self.head["classes"])))
        used: list[list[str]] = [[] for _ in range(n)]
        for s, m in self.members.items():
            if s not in use:
                continue
            lp = torch.from_numpy(m.predict(data, (s,))["log_prob"])
            have = data.present[s]
            total[have] += fuse_log_probs(lp[have][:, None], torch.tensor([self.weights[s]]),
                                          torch.tensor([self.floors[s]])).numpy()
            for i in np.flatnonzero(have):
                used[i].append(s)
        prob = np.exp(total - total.max(1, keepdims=True))
        prob /= prob.sum(1, keepdims=True)
        k = prob.argmax(1)
        classes = np.array(self.head["classes"], object)
        cxy = np.array(self.head["class_xy"], np.float64)
        return {"label": classes[k], "confidence": prob.max(1), "x": cxy[k, 0], "y": cxy[k, 1],
                "used": np.array(["+".join(u) for u in used], object), "log_prob": np.log(np.maximum(prob, 1e-300))}


__all__ = ["SENSORS", "SensorModel", "SensorSpec", "combine_late", "is_sensor_model", "train_sensors",
           "trained_epochs"]
