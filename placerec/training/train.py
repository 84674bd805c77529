"""Stage: train the target task (``placerec train``).

Three tasks on labelled omnidirectional images, from a random, ImageNet or self-supervised
(radial-patch) initialisation:

- ``classify``: one output per place (cell or section), cross-entropy (the warehouse thesis);
- ``regress``: a two-layer MLP to x,y in metres, SmoothL1 (the thesis's regression head);
- ``embed``: a retrieval embedding, trained either through a classifier over places with the
  embedding taken before it (the embedded-system paper), or with a batch-hard triplet loss
  (positives: same place) as the metric-learning option.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from placerec.core.errors import OptionError
from placerec.core.outputs import check_checkpoint_out, check_run_name, path_inputs
from placerec.data.augment import AugmentConfig, yaw_from_headings
from placerec.data.camera import resolve_geometry
from placerec.data.manifest import Manifest, read_manifest, sample_folders
from placerec.data.omni import MAX_SIZE, CameraGeometry
from placerec.inference.embed import scan_images
from placerec.models.embedder import read_checkpoint
from placerec.models.heads import TaskNet
from placerec.training.init import TrainSpec, init_embedder, with_pretext_stages
from placerec.training.tasks import LABELLED
from placerec.training.tasks.embed import LOSSES as EMBED_LOSSES
from placerec.training.tasks.labelled import LabelledData, LabelledTask, split_rows
from placerec.training.trainer import OptimConfig, RunFiles, fit, resumed_state, settings_diff

log = logging.getLogger(__name__)

TASKS = tuple(LABELLED)


def _check_spec(spec: TrainSpec, workers: int) -> None:
    """Refuse settings out of range before anything is read."""
    if spec.task not in LABELLED:
        raise OptionError(f"unknown task {spec.task!r}; known: {', '.join(TASKS)}")
    if spec.embed_loss not in EMBED_LOSSES:
        raise OptionError(f"unknown embedding loss {spec.embed_loss!r}; known: {', '.join(EMBED_LOSSES)}")
    if not 0 <= spec.val_fraction < 1:
        raise OptionError(f"--val-fraction must lie in [0, 1), got {spec.val_fraction}")
    if not 32 <= spec.size <= MAX_SIZE:
        raise OptionError(f"--size must lie in [32, {MAX_SIZE}] pixels, got {spec.size}")
    if spec.proj_dim is not None and spec.proj_dim < 1:
        raise OptionError(f"--proj-dim must be >= 1, got {spec.proj_dim}")
    if workers < 0:
        raise OptionError(f"--workers must be >= 0, got {workers}")


def _resume(last: Path, out: Path, spec: TrainSpec, augment_cfg: AugmentConfig | None, manifest_path: str | Path,
            train_rows: int, optim: OptimConfig) -> dict[str, Any]:
    """The train state of the run in ``last`` (:func:`placerec.training.trainer.resumed_state`): same spec, same
    augmentation as resolved (a measured yaw included), same data."""
    def changes(ck: dict[str, Any]) -> list[str]:
        prev = ck.get("meta") or {}
        prev_spec = {**asdict(TrainSpec()), **(prev.get("spec") or {})}  # fields added later: their defaults
        now_aug = asdict(augment_cfg) if augment_cfg else None
        prev_aug = ({**asdict(AugmentConfig()), **prev["augment"]} if isinstance(prev.get("augment"), dict)
                    else prev.get("augment", now_aug))
        diff = settings_diff(prev_spec, asdict(spec))
        if prev_aug and now_aug:
            diff += settings_diff(prev_aug, now_aug, {k: f"augment {k}" for k in now_aug})
        elif bool(prev_aug) != bool(now_aug):
            diff.append(f"augmentation {'on' if prev_aug else 'off'} (now {'on' if now_aug else 'off'})")
        return diff

    def data(ck: dict[str, Any]) -> str | None:
        prev, here = ck.get("meta") or {}, str(Path(manifest_path).resolve())
        if prev.get("data") == here and prev.get("train_rows") == train_rows:
            return None
        return f"{prev.get('data')} ({prev.get('train_rows')} training rows), not on {here} ({train_rows})"

    return resumed_state(last, read_checkpoint, changes, data, best=out, optim=optim)


def _task_net(spec: TrainSpec, seed: int, task_cls: type[LabelledTask], n_out: int) -> TaskNet:
    """The network to train: the embedder at its init and the task's head, channels-last, with batch norm
    that follows small CPU batches quickly."""
    emb = init_embedder(spec, seed, task_cls.pooling)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed + 3)
        net = TaskNet(emb, spec.task, n_out, spec.embed_loss)
    net.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    for m in net.modules():  # small CPU batches: let running statistics follow the new data quickly
        if isinstance(m, nn.BatchNorm2d):
            m.momentum = 0.1
    return net


def resolve_yaw(aug: AugmentConfig | None, manifest: Manifest, label: str, rows: np.ndarray
                ) -> AugmentConfig | None:
    """``aug`` with its yaw augmentation measured from the training rows' headings when unset."""
    if aug is None:
        return aug
    if aug.max_yaw_deg is not None:
        log.info("yaw augmentation: %s (set by --max-yaw)",
                 f"+-{aug.max_yaw_deg:g} degrees" if aug.max_yaw_deg else "none")
        return aug
    if "heading" in manifest.columns:
        headings = np.array([float(h) if h else np.nan for h in manifest.column("heading")], dtype=np.float64)[rows]
        yaw = yaw_from_headings(headings, manifest.labels(label)[rows])
    else:
        yaw = None
    if yaw is None:
        why = ("the manifest has no headings" if "heading" not in manifest.columns else
               "too few headings per place to measure their spread")
        log.info("yaw augmentation: the full circle (%s; --max-yaw bounds it)", why)
        yaw = 180.0
    else:
        log.info("yaw augmentation: +-%.0f degrees, measured from the headings of each place (--max-yaw sets it)",
                 yaw)
    return replace(aug, max_yaw_deg=yaw)


# ------------------------------------------------------------------------------------ training


def train(
    manifest_path: str | Path,
    out: str | Path,
    spec: TrainSpec = TrainSpec(),
    optim: OptimConfig = OptimConfig(),
    augment_cfg: AugmentConfig | None = AugmentConfig(),
    workers: int = 2,
    geometry: CameraGeometry | None = None,
    resume: bool = False,
    skip_bad: bool = False,
    overwrite: bool = False,
) -> Path:
    """Train a task; write the best checkpoint to ``out`` (by validation metric), the last epoch's
    (resumable) to ``<out>.last.pt``, a log ``<out>.log.csv`` and a plot ``<out>.png``.

    Every training and validation image is decoded once before the first epoch, so a bad image
    stops the run at once with its manifest line (or, with ``skip_bad``, is dropped with a
    warning) instead of failing inside a DataLoader worker hours later.
    """
    _check_spec(spec, workers)
    spec = with_pretext_stages(spec)  # a pretext given without --init-stages: its stem (issue #43)
    out = check_run_name(out)
    last = out.with_suffix(".last.pt")
    manifest = read_manifest(manifest_path, require=LABELLED[spec.task].required_columns, skip_bad=skip_bad)
    manifest = manifest.trainable()  # never read, never checked
    geo = resolve_geometry(manifest, geometry, skip_bad=skip_bad)
    check_checkpoint_out(out, [manifest_path, *manifest.files, *sample_folders(manifest_path), *path_inputs(spec.init)],
                         resume=resume, overwrite=overwrite, run="train")
    manifest = scan_images(manifest, geo, spec.size, workers, skip_bad)
    tr, va = split_rows(manifest, spec.val_fraction, optim.seed)
    task_cls = LABELLED[spec.task]
    targets = task_cls.make_targets(manifest, spec, tr, va)
    if augment_cfg is not None and geo.yaw == "none" and augment_cfg.max_yaw_deg != 0:
        log.info("the camera does not turn with the robot (%s): no yaw augmentation", geo.yaw_reason())
        augment_cfg = replace(augment_cfg, max_yaw_deg=0.0)
    augment_cfg = resolve_yaw(augment_cfg, manifest, spec.label, tr)
    resume_state = _resume(last, out, spec, augment_cfg, manifest_path, len(tr), optim) if resume else None
    net = _task_net(spec, optim.seed, task_cls, targets.n_out)
    emb = net.embedder
    meta = {"spec": asdict(spec), "optim": asdict(optim), "augment": asdict(augment_cfg) if augment_cfg else None,
            "train_rows": int(len(tr)), "val_rows": int(len(va)), "data": str(Path(manifest_path).resolve()),
            "init": emb.config.init}
    data = LabelledData(manifest.files, targets, tr, va, geo, augment_cfg, str(manifest.source))
    task = task_cls(net, data, optim, workers, meta)
    if len(va) == 0:
        task.monitor = None  # nothing to choose by: the last epoch is the best
    log.info("training %s on %d images (%d validation), %d outputs, init %s", spec.task, len(tr), len(va),
             targets.n_out, emb.config.init)
    fit(task, optim, RunFiles(best=out, last=last), resume_state)
    return out
