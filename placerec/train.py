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
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import DataLoader, Dataset

from placerec.augment import AugmentConfig, augment
from placerec.embed import resolve_geometry, scan_images
from placerec.errors import OptionError, PlacerecError
from placerec.io import check_checkpoint_out, write_json
from placerec.manifest import Manifest, read_manifest
from placerec.models.embedder import (
    Embedder,
    EmbedderConfig,
    build_embedder,
    embedder_from_checkpoint,
    read_checkpoint,
    save_checkpoint,
)
from placerec.models.registry import load_strict
from placerec.omni import CameraGeometry, load_cropped, normalise
from placerec.pretext import MAX_SIZE
from placerec.trainer import OptimConfig, fit, seeded_order
from placerec.workers import make_loader

log = logging.getLogger(__name__)

TASKS = ("classify", "regress", "embed")
EMBED_LOSSES = ("ce", "triplet")


@dataclass(frozen=True)
class TrainSpec:
    """What to train.

    Attributes:
        task: ``classify``, ``regress`` or ``embed``.
        model: backbone name.
        init: ``random``, ``imagenet``, a state-dict file or a placerec checkpoint (backbone only).
        label: ``cell``, ``section`` or ``grid:SIZE``.
        size: network input side, pixels.
        embed_loss: ``ce`` or ``triplet`` (task ``embed``).
        proj_dim: embedding projection (task ``embed``), None for the backbone's width.
        val_fraction: share of training rows held out when the manifest has no ``val`` split.
    """

    task: str = "classify"
    model: str = "resnet18"
    init: str = "random"
    label: str = "cell"
    size: int = 96
    embed_loss: str = "ce"
    proj_dim: int | None = None
    val_fraction: float = 0.1


# ------------------------------------------------------------------------------------ data


class LabelledDataset(Dataset):
    """Item i of epoch e: ``(image [3, S, S], target)`` with augmentation drawn from (seed, e, i)."""

    def __init__(self, files: list[Path], targets: np.ndarray, geometry: CameraGeometry, cfg: EmbedderConfig,
                 aug: AugmentConfig | None, seed: int = 0) -> None:
        self.files, self.targets = files, targets
        self.geometry, self.cfg, self.aug, self.seed = geometry, cfg, aug, seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        crop = load_cropped(self.files[i], self.geometry, self.cfg.input_size)
        if self.aug is not None:
            crop = augment(crop, self.aug, np.random.default_rng([self.seed, self.epoch, i]),
                           self.geometry.r_inner / self.geometry.r_outer)
        return torch.from_numpy(normalise(crop, self.cfg.mean, self.cfg.std)), torch.as_tensor(self.targets[i])


def split_rows(manifest: Manifest, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices of training and validation rows: the ``split`` column's train/val, else a seeded fraction
    of the training rows (rows with split ``test`` are never used)."""
    splits = np.array([r.get("split", "train") or "train" for r in manifest.rows], dtype=object)
    train = np.flatnonzero(splits == "train")
    val = np.flatnonzero(splits == "val")
    if len(train) == 0:
        raise PlacerecError(f"{manifest.source}: no training rows (split=train or no split column)")
    if len(val) == 0 and val_fraction > 0:
        rng = np.random.default_rng(seed)
        pick = rng.permutation(len(train))
        n_val = max(1, int(round(val_fraction * len(train))))
        if n_val >= len(train):
            raise PlacerecError(f"{manifest.source}: --val-fraction {val_fraction} leaves no training rows of "
                                f"{len(train)}; lower it or add rows with split=val")
        val, train = np.sort(train[pick[:n_val]]), np.sort(train[pick[n_val:]])
    return train, val


# ------------------------------------------------------------------------------------ models


class TaskNet(nn.Module):
    """Embedder + task head. ``forward``: ``[B, 3, S, S]`` -> logits ``[B, C]`` or x,y ``[B, 2]``."""

    def __init__(self, embedder: Embedder, task: str, n_out: int, embed_loss: str = "ce") -> None:
        super().__init__()
        self.embedder = embedder
        self.task = task
        self.embed_loss = embed_loss
        width = embedder.feature_dim
        if task == "classify":
            self.head: nn.Module = nn.Linear(width, n_out)
        elif task == "regress":
            self.head = nn.Sequential(nn.Linear(width, 256), nn.ReLU(inplace=True), nn.Linear(256, 2))
        else:
            self.head = CosineClassifier(embedder.dim, n_out) if embed_loss == "ce" else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.task == "embed":
            return self.head(self.embedder(x))
        return self.head(self.embedder.pooled(x))


class CosineClassifier(nn.Module):
    """Logits = scale x cosine(embedding, class weight) (normalised softmax; the embedding is the
    L2-normalised descriptor the index stores)."""

    def __init__(self, dim: int, n_classes: int, scale: float = 16.0) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.randn(n_classes, dim) * 0.01)
        self.scale = scale

    def forward(self, e: torch.Tensor) -> torch.Tensor:
        return self.scale * e @ F.normalize(self.weight, dim=1).T


def batch_hard_triplet(emb: torch.Tensor, labels: torch.Tensor, margin: float = 0.2) -> torch.Tensor:
    """Batch-hard triplet loss (Hermans et al., "In Defense of the Triplet Loss", 2017): for each anchor
    the farthest positive and the nearest negative in the batch (hard negatives: look-alike places)."""
    d = torch.cdist(emb, emb)
    same = labels[:, None] == labels[None]
    eye = torch.eye(len(labels), dtype=torch.bool)
    pos = torch.where(same & ~eye, d, torch.full_like(d, -1)).amax(1)
    neg = torch.where(~same, d, torch.full_like(d, 1e9)).amin(1)
    ok = (pos >= 0) & (neg < 1e9)
    if not ok.any():
        return emb.sum() * 0
    return F.relu(pos[ok] - neg[ok] + margin).mean()


def pk_order(labels: np.ndarray, k: int, seed: int, epoch: int) -> list[int]:
    """An epoch's order in groups of k images of one place (for the triplet loss's positives)."""
    rng = np.random.default_rng([seed, epoch, 7])
    groups = []
    for lab in np.unique(labels):
        idx = rng.permutation(np.flatnonzero(labels == lab))
        groups += [idx[i:i + k].tolist() for i in range(0, len(idx) - k + 1, k)] or [idx.tolist()]
    order = rng.permutation(len(groups))
    return [i for g in order for i in groups[g]]


def init_embedder(spec: TrainSpec, seed: int, pooling: str) -> Embedder:
    """The embedder at its initialisation; a placerec checkpoint gives backbone weights only."""
    proj = spec.proj_dim if spec.task == "embed" else None
    init = spec.init
    if init in ("random", "imagenet") or not _is_placerec_checkpoint(init):
        return build_embedder(spec.model, init, pooling=pooling, proj_dim=proj, input_size=spec.size, seed=seed)
    ck = read_checkpoint(init)
    src = embedder_from_checkpoint(ck, init)
    if src.config.backbone != spec.model:
        raise PlacerecError(f"--init {init}: its backbone is {src.config.backbone}, not {spec.model}; "
                            f"pass --model {src.config.backbone} or another checkpoint")
    emb = build_embedder(spec.model, "random", pooling=pooling, proj_dim=proj, input_size=spec.size, seed=seed)
    load_strict(emb.backbone, src.backbone.state_dict(), f"--init {init}")
    tag = f"{ck.get('task', 'checkpoint')}:{Path(init).resolve()}"
    emb.config = replace(emb.config, init=tag)
    return emb


def _is_placerec_checkpoint(path: str) -> bool:
    p = Path(path)
    if not p.is_file():
        raise PlacerecError(f"--init {path}: not random, imagenet or an existing file")
    try:
        obj = torch.load(p, map_location="cpu", weights_only=True)
    except Exception:
        raise PlacerecError(f"--init {path}: not a readable weights or checkpoint file") from None
    return isinstance(obj, dict) and obj.get("format") == "placerec.checkpoint"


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
) -> Path:
    """Train a task; write the best checkpoint to ``out`` (by validation metric), the last epoch's
    (resumable) to ``<out>.last.pt``, a log ``<out>.log.csv`` and a plot ``<out>.png``.

    Every training and validation image is decoded once before the first epoch, so a bad image
    stops the run at once with its manifest line (or, with ``skip_bad``, is dropped with a
    warning) instead of failing inside a DataLoader worker hours later.
    """
    if spec.task not in TASKS:
        raise OptionError(f"unknown task {spec.task!r}; known: {', '.join(TASKS)}")
    if spec.embed_loss not in EMBED_LOSSES:
        raise OptionError(f"unknown embedding loss {spec.embed_loss!r}; known: {', '.join(EMBED_LOSSES)}")
    out = Path(out)
    last = out.with_suffix(".last.pt")
    need = ("x", "y") if spec.task == "regress" else ()
    if not 0 <= spec.val_fraction < 1:
        raise OptionError(f"--val-fraction must lie in [0, 1), got {spec.val_fraction}")
    if not 32 <= spec.size <= MAX_SIZE:
        raise OptionError(f"--size must lie in [32, {MAX_SIZE}] pixels, got {spec.size}")
    if spec.proj_dim is not None and spec.proj_dim < 1:
        raise OptionError(f"--proj-dim must be >= 1, got {spec.proj_dim}")
    if workers < 0:
        raise OptionError(f"--workers must be >= 0, got {workers}")
    manifest = read_manifest(manifest_path, require=need, skip_bad=skip_bad)
    splits = np.array([r.get("split", "train") or "train" for r in manifest.rows], dtype=object)
    manifest = manifest.subset(np.flatnonzero(splits != "test"))  # never read, never checked
    geo = resolve_geometry(manifest, geometry, skip_bad=skip_bad)
    check_checkpoint_out(out, [manifest_path, *manifest.files])
    manifest = scan_images(manifest, geo, spec.size, workers, skip_bad)
    tr, va = split_rows(manifest, spec.val_fraction, optim.seed)
    xy = manifest.xy()
    head: dict[str, Any] = {"kind": spec.task, "label": spec.label}
    if spec.task == "regress":
        mean, scale = xy[tr].mean(0), float(xy[tr].std(0).max() or 1.0)
        targets = ((xy - mean) / scale).astype(np.float32)
        head.update({"mean": mean.tolist(), "scale": scale})
        n_out = 2
    else:
        labels = manifest.labels(spec.label)
        classes = sorted(set(labels[tr].tolist()), key=_natural)
        cls_index = {c: i for i, c in enumerate(classes)}
        unknown = sorted({labels[i] for i in va if labels[i] not in cls_index})
        if unknown:
            log.warning("%d validation place(s) never seen in training (e.g. %s); they count as errors",
                        len(unknown), unknown[0])
        if len(classes) < 2:
            raise PlacerecError(f"{manifest.source}: the training rows hold {len(classes)} {spec.label} label(s) "
                                f"({', '.join(map(str, classes))}); a {spec.task} model needs at least 2 places")
        targets = np.array([cls_index.get(lab, -1) for lab in labels], dtype=np.int64)
        centres = [xy[tr][targets[tr] == i].mean(0).tolist() if manifest.has_xy else [None, None]
                   for i in range(len(classes))]
        head.update({"classes": classes, "class_xy": centres})
        n_out = len(classes)
        if spec.task == "embed":
            head["loss"] = spec.embed_loss

    pooling = "gem" if spec.task == "embed" else "avg"
    resume_state = None
    if resume:
        if not last.is_file():
            raise PlacerecError(f"--resume: no {last} to resume; drop --resume to start afresh")
        ck = read_checkpoint(last)
        prev = ck.get("meta") or {}
        if prev.get("spec") != asdict(spec):
            raise PlacerecError(f"--resume: {last} was trained with other settings; use the same flags")
        if prev.get("data") != str(Path(manifest_path).resolve()) or prev.get("train_rows") != len(tr):
            raise PlacerecError(f"--resume: {last} was trained on {prev.get('data')} ({prev.get('train_rows')} "
                                f"training rows), not on {Path(manifest_path).resolve()} ({len(tr)}); "
                                "resume on the same data or drop --resume")
        resume_state = ck["train_state"]
    emb = init_embedder(spec, optim.seed, pooling)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(optim.seed + 3)
        net = TaskNet(emb, spec.task, n_out, spec.embed_loss)
    net.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    for m in net.modules():  # small CPU batches: let running statistics follow the new data quickly
        if isinstance(m, nn.BatchNorm2d):
            m.momentum = 0.1

    ds = LabelledDataset(manifest.files, targets, geo, emb.config, augment_cfg, optim.seed)
    plain = LabelledDataset(manifest.files, targets, geo, emb.config, None, optim.seed)
    lab_arr = targets if spec.task != "regress" else None

    def loader(idx: list[int], dataset: Dataset, shuffle_epoch: int | None) -> DataLoader:
        return make_loader(torch.utils.data.Subset(dataset, idx), optim.batch, workers,
                           drop_last=shuffle_epoch is not None and len(idx) > optim.batch)

    def batches(epoch: int) -> DataLoader:
        ds.set_epoch(epoch)
        if spec.task == "embed" and spec.embed_loss == "triplet":
            assert lab_arr is not None
            sub = pk_order(lab_arr[tr], 4, optim.seed, epoch)
            order = [int(tr[i]) for i in sub]
        else:
            order = [int(tr[i]) for i in seeded_order(len(tr), optim.seed, epoch)]
        return loader(order, ds, epoch)

    def n_batches(epoch: int) -> int:
        return max(1, len(tr) // optim.batch)

    def step(batch: Any) -> tuple[torch.Tensor, dict[str, float]]:
        x, y = batch
        y = y.long() if spec.task != "regress" else y
        out_ = net(x.contiguous(memory_format=torch.channels_last)).float()
        if spec.task == "regress":
            loss = F.smooth_l1_loss(out_, y)
            l1 = float((out_.detach() - y).abs().mean()) * head["scale"]
            return loss, {"l1_m": l1, "n": len(x)}
        if spec.task == "embed" and spec.embed_loss == "triplet":
            return batch_hard_triplet(out_, y), {"n": len(x)}
        loss = F.cross_entropy(out_, y)
        return loss, {"acc": float((out_.argmax(1) == y).float().mean()), "n": len(x)}

    def run_eval(idx: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        outs, ys = [], []
        for x, y in loader(idx.tolist(), plain, None):
            fn = net.embedder if spec.task == "embed" else net
            outs.append(fn(x.contiguous(memory_format=torch.channels_last)).float())
            ys.append(y)
        return torch.cat(outs), torch.cat(ys)

    def validate(epoch: int) -> dict[str, float]:
        if len(va) == 0:
            return {}
        o, y = run_eval(va)
        if spec.task == "regress":
            d = (o - y) * head["scale"]
            return {"loss": float(F.smooth_l1_loss(o, y)), "l1_m": float(d.abs().mean()),
                    "err_m": float(d.norm(dim=1).mean())}
        if spec.task == "classify":
            ok = y >= 0
            loss = float(F.cross_entropy(o[ok], y[ok])) if ok.any() else float("nan")
            return {"loss": loss, "acc": float((o.argmax(1) == y).float().mean())}
        ref, ry = run_eval(tr)
        nn1 = torch.cdist(o, ref).argmin(1)
        res = {"recall1": float((ry[nn1] == y).float().mean())}
        if spec.embed_loss == "ce":
            ok = y >= 0
            res["loss"] = float(F.cross_entropy(net.head(o[ok]), y[ok])) if ok.any() else float("nan")
        return res

    monitor: str | None
    monitor, mode = {"classify": ("val_acc", "max"), "regress": ("val_l1_m", "min"),
                     "embed": ("val_recall1", "max")}[spec.task]
    if len(va) == 0:
        monitor, mode = None, "min"
    meta = {"spec": asdict(spec), "optim": asdict(optim), "augment": asdict(augment_cfg) if augment_cfg else None,
            "train_rows": int(len(tr)), "val_rows": int(len(va)), "data": str(Path(manifest_path).resolve()),
            "init": emb.config.init}

    def head_state() -> dict[str, torch.Tensor]:
        return {k: v.detach().clone() for k, v in net.head.state_dict().items()}

    def save(state: dict[str, Any], history: list[dict[str, float]], is_best: bool) -> None:
        m = {**meta, "history": history}
        save_checkpoint(last, net.embedder, task=spec.task, head=head, head_state=head_state(),
                        geometry=geo.to_dict(), meta=m, extra={"train_state": state})
        if is_best:
            save_checkpoint(out, net.embedder, task=spec.task, head=head, head_state=head_state(),
                            geometry=geo.to_dict(), meta={**m, "best_epoch": len(history)})
        write_json(out.with_suffix(".config.json"), meta)  # once the checkpoints it describes are written

    def plot(history: list[dict[str, float]]) -> None:
        from placerec import plots

        keys = [k for k in history[-1] if k.startswith(("train_", "val_"))]
        plots.training_curves(out.with_suffix(".png"), history, keys, f"{spec.task} ({spec.model}, init {spec.init})")

    log.info("training %s on %d images (%d validation), %d %s, init %s", spec.task, len(tr), len(va),
             n_out, "outputs", emb.config.init)
    fit(net, optim, batches, step, n_batches, save, validate=validate, monitor=monitor, mode=mode,
        log_path=out.with_suffix(".log.csv"), plot=plot, resume_state=resume_state, desc=spec.task)
    return out


def _natural(s: str) -> tuple[int, Any]:
    try:
        return (0, float(s))
    except ValueError:
        return (1, s)

