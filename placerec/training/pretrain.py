"""Stage: self-supervised pretraining with the radial-patch task (``placerec pretrain``)."""

from __future__ import annotations

import logging
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from placerec.core.errors import OptionError, PlacerecError
from placerec.core.io import write_image
from placerec.core.outputs import check_checkpoint_out, check_image_out, path_inputs
from placerec.data.camera import resolve_geometry
from placerec.data.manifest import read_manifest, sample_folders
from placerec.data.omni import CameraGeometry, crop_circle, read_image
from placerec.inference.embed import scan_images
from placerec.models.embedder import read_checkpoint
from placerec.models.heads import PretextNet
from placerec.training.pretext import PretextDataset, RadialPatchTask, check_loss, stayed_at_chance
from placerec.training.tasks.pretext import PretextTask
from placerec.training.trainer import OptimConfig, RunFiles, fit, resumed_state, settings_diff

log = logging.getLogger(__name__)


def pretrain(
    unlabelled: str | Path,
    out: str | Path,
    task: RadialPatchTask = RadialPatchTask(out_size=64),
    model: str = "resnet18",
    init: str = "random",
    optim: OptimConfig = OptimConfig(epochs=10, lr=1e-3, batch=32, optimizer="adam"),
    samples_per_image: int = 1,
    loss: str = "ce",
    workers: int = 2,
    geometry: CameraGeometry | None = None,
    resume: bool = False,
    fixed_samples: bool = False,
    skip_bad: bool = False,
    overwrite: bool = False,
) -> Path:
    """Train a backbone on the radial-patch task from unlabelled images; write a checkpoint every
    epoch (``out``), a log ``<out>.log.csv`` and a plot ``<out>.png``. Returns ``out``.

    Args:
        unlabelled: a folder of images (recursive) or a manifest CSV.
        task: the pretext (default: 3 patches at 64 px, absolute labels, up to 30 degrees of rotation:
            the command line's and the demo's).
        init: ``random``, ``imagenet`` (bundled weights) or a state-dict file.
        optim: default Adam lr 1e-3, batch 32: SGD at the seed's lr 0.01 stays at chance at a CPU
            budget (benchmarks/results/pretext_learning.md).
        resume: continue the interrupted run stored in ``out``.
        fixed_samples: the same pretext samples every epoch (default: fresh samples each epoch).
    """
    out = Path(out)
    if workers < 0:
        raise OptionError(f"--workers must be >= 0, got {workers}")
    if samples_per_image < 1:
        raise OptionError(f"--samples-per-image must be >= 1, got {samples_per_image}")
    manifest = read_manifest(unlabelled, skip_bad=skip_bad)
    kept = manifest.trainable()  # as train: held-out images are never trained on, with or without labels
    if len(kept) < len(manifest):
        log.info("%s: leaving out its %d split=test/tune row(s), as train does", unlabelled, len(manifest) - len(kept))
        if not len(kept):
            raise PlacerecError(f"{unlabelled}: every row is split=test or tune (held out); pretrain on other images")
        manifest = kept
    geo = pretext_geometry(resolve_geometry(manifest, geometry, skip_bad=skip_bad), str(unlabelled))
    check_checkpoint_out(out, [unlabelled, *manifest.files, *sample_folders(unlabelled), *path_inputs(init)],
                         resume=resume, overwrite=overwrite, run="pretrain")
    manifest = scan_images(manifest, geo, task.out_size, workers, skip_bad)
    check_loss(loss)
    resume_state = _resume(out, unlabelled, len(manifest), model, task, optim, samples_per_image) if resume else None
    from placerec.training.init import TrainSpec, init_embedder

    # random, imagenet, a state-dict file or a placerec checkpoint (its backbone), as train --init takes
    emb = init_embedder(TrainSpec(model=model, init=init, size=task.out_size), optim.seed, "avg")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(optim.seed + 2)
        net = PretextNet(emb, task.n_patches)
    net.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    train_files, val_files = held_out_images(manifest.files, optim.seed)
    ds = PretextDataset(train_files, geo, task, emb.config.mean, emb.config.std, samples_per_image, optim.seed,
                        fixed=fixed_samples)
    val = PretextDataset(val_files, geo, task, emb.config.mean, emb.config.std, 1, optim.seed + 7, fixed=True)
    meta = {"model": model, "init": init, "task": asdict(task), "optim": asdict(optim), "loss": loss,
            "samples_per_image": samples_per_image, "fixed_samples": fixed_samples, "images": len(manifest),
            "held_out_images": len(val_files), "data": str(Path(unlabelled).resolve())}
    history = fit(PretextTask(net, ds, task, loss, geo, optim, workers, meta, val), optim,
                  RunFiles(best=out, last=out), resume_state)
    at_chance = stayed_at_chance(history, task, len(val_files) or len(ds), init)
    if at_chance:
        log.warning("%s: %s", out, at_chance)
    return out


def _resume(out: Path, unlabelled: str | Path, images: int, model: str, task: RadialPatchTask, optim: OptimConfig,
            samples_per_image: int = 1) -> dict[str, Any]:
    """The train state of the pretext run in ``out`` (:func:`placerec.training.trainer.resumed_state`)."""
    def changes(ck: dict[str, Any]) -> list[str]:
        prev = ck.get("meta") or {}
        if ck.get("task") != "pretext" or "task" not in prev:
            return ["a checkpoint of another task (not a pretext run)"]
        if "rotate" in prev["task"]:
            return ["the old radial-patch labels (absolute labels under a free rotation, which cannot be learned)"]
        flags = {"model": "--model", "n_patches": "--patches", "out_size": "--size", "labels": "--labels",
                 "max_rotation_deg": "--max-rotation", "samples_per_image": "--samples-per-image"}
        was = {"model": prev["model"], **prev["task"], "samples_per_image": prev.get("samples_per_image", 1)}
        return settings_diff(was, {"model": model, **asdict(task), "samples_per_image": samples_per_image}, flags)

    def data(ck: dict[str, Any]) -> str | None:
        prev, here = ck["meta"], str(Path(unlabelled).resolve())
        same = prev.get("data") == here and prev.get("images") == images
        return None if same else f"{prev.get('data')} ({prev.get('images')} images), not on {here} ({images})"

    return resumed_state(out, read_checkpoint, changes, data, optim=optim)


VAL_SHARE, VAL_MAX = 0.1, 200  # unlabelled images held out to score the pretext (at least 20 images)


def held_out_images(files: list[Path], seed: int) -> tuple[list[Path], list[Path]]:
    """(training images, held-out images): a seeded :data:`VAL_SHARE` of the images, at most
    :data:`VAL_MAX`, none below 20 images; the pretext never trains on the held-out ones."""
    n_val = min(VAL_MAX, int(round(VAL_SHARE * len(files)))) if len(files) >= 20 else 0
    pick = set(np.random.default_rng([seed, 31]).permutation(len(files))[:n_val].tolist())
    return ([f for i, f in enumerate(files) if i not in pick], [f for i, f in enumerate(files) if i in pick])


def pretext_geometry(geo: CameraGeometry, source: str) -> CameraGeometry:
    """The geometry the radial patches are cut with: the image circle's. A ``frame`` camera's
    circle is cut from the square around it (the parts outside the frame black); ``equirect`` and
    ``perspective`` images have no circle to cut sectors from."""
    if not geo.has_circle:
        raise OptionError(f"{source}: the radial-patch pretext cuts annular sectors around an image circle, and these "
                          f"images are {geo.model}; pretrain on a fisheye or mirror camera's images, or pass "
                          "--geometry circle|catadioptric|frame if the detection is wrong")
    if geo.model == "frame":
        log.info("frame camera: the pretext cuts its patches from the square around the image circle (the parts "
                 "outside the frame black)")
        return replace(geo, model="circle")
    return geo


def preview(image: str | Path, out: str | Path, task: RadialPatchTask, seed: int = 0,
            geometry: CameraGeometry | None = None, overwrite: bool = False) -> Path:
    """Draw the original, the patch layout and one shuffled sample with its label, side by side."""
    from placerec.data.camera import complete
    from placerec.data.omni import detect_camera

    check_image_out(out, (image,), overwrite)
    img = read_image(image)
    geo = complete(geometry, [Path(image)]) if geometry is not None else detect_camera(img)[0]
    geo = pretext_geometry(geo, str(image))
    s = task.out_size
    crop = crop_circle(img, geo, s)
    params = task.draw_params(np.random.default_rng(seed))
    smp = task.render(crop, params)
    # layout: the unshuffled, unrotated patches with the same jitter
    lay = task.render(crop, replace(params, perm=np.arange(task.n_patches), rotation=0.0))
    layout = lay.image.copy()
    slot = task.slot_deg
    c = (s - 1) / 2
    for i in range(task.n_patches):
        a = np.deg2rad((i + 0.5) * slot)
        pos = (int(c + 0.62 * s / 2 * np.cos(a)) - 6, int(c - 0.62 * s / 2 * np.sin(a)) + 6)
        cv2.putText(layout, str(i), pos, cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 255), 2, cv2.LINE_AA)
        b = np.deg2rad(i * slot)
        cv2.line(layout, (int(c), int(c)), (int(c + s / 2 * np.cos(b)), int(c - s / 2 * np.sin(b))), (0, 0, 255), 1)
    sample = smp.image.copy()
    for j, p in enumerate(smp.labels):
        a = np.deg2rad((j + 0.5) * slot)
        pos = (int(c + 0.62 * s / 2 * np.cos(a)) - 6, int(c - 0.62 * s / 2 * np.sin(a)) + 6)
        cv2.putText(sample, str(int(p)), pos, cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 255), 2, cv2.LINE_AA)
    tiles = []
    for t, title in ((crop, "original (masked)"), (layout, f"slots 0..{task.n_patches - 1} (red)"),
                     (sample, f"sample, {task.labels} labels {smp.labels.tolist()}")):
        t = cv2.copyMakeBorder(t, 24, 4, 4, 4, cv2.BORDER_CONSTANT, value=(255, 255, 255))
        cv2.putText(t, title, (6, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        tiles.append(t)
    return write_image(out, np.hstack(tiles))
