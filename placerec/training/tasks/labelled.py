"""What the labelled tasks share: a dataset with seeded augmentation, train/val rows, loaders,
evaluation passes and the checkpoint fields (head description + head weights + geometry)."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from placerec.core.errors import PlacerecError
from placerec.core.workers import make_loader
from placerec.data.augment import AugmentConfig, augment
from placerec.data.manifest import Manifest, natural_key
from placerec.data.omni import CameraGeometry, load_cropped, normalise
from placerec.models.embedder import EmbedderConfig
from placerec.models.heads import TaskNet
from placerec.training.trainer import OptimConfig, Task, seeded_order

log = logging.getLogger(__name__)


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
                           self.geometry.r_inner / self.geometry.r_outer, self.geometry)
        x = normalise(crop, self.cfg.mean, self.cfg.std, self.cfg.photometric)
        return torch.from_numpy(x), torch.as_tensor(self.targets[i])


GROUP_COLUMNS = ("sweep", "day", "sequence", "drive")  # what a validation split holds out whole, first found


def split_rows(manifest: Manifest, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices of training and validation rows: the ``split`` column's train/val, else whole groups of the
    training rows (the first of :data:`GROUP_COLUMNS` the manifest has: a sweep, day or drive held out,
    about ``val_fraction`` of the rows, seeded), so that validation images come from other days than the
    training images as a query does. Without such a column, or with one group only, a seeded random
    fraction of the rows, with a warning: neighbouring images of one sweep are near-duplicates and the
    validation score is then optimistic. Rows with split ``test`` are never used."""
    splits = np.array([r.get("split", "train") or "train" for r in manifest.rows], dtype=object)
    train = np.flatnonzero(splits == "train")
    val = np.flatnonzero(splits == "val")
    if len(train) == 0:
        raise PlacerecError(f"{manifest.source}: no training rows (split=train or no split column)")
    if len(val) > 0 or val_fraction <= 0:
        return train, val
    rng = np.random.default_rng(seed)
    col = next((c for c in GROUP_COLUMNS if c in manifest.columns), "")
    groups = [str(manifest.rows[i].get(col, "")) if col else "" for i in train]
    names = list(dict.fromkeys(groups))
    if len(names) >= 2:
        held: set[str] = set()
        for g in rng.permutation(len(names)):
            n_held = sum(x in held for x in groups)
            if len(held) == len(names) - 1 or n_held >= val_fraction * len(train):
                break
            held.add(names[g])
        is_val = np.array([x in held for x in groups], bool)
        log.info("validation: %s %s held out whole (%d of %d training rows)", col,
                 ", ".join(sorted(held)), int(is_val.sum()), len(train))
        return train[~is_val], train[is_val]
    n_val = max(1, int(round(val_fraction * len(train))))
    if n_val >= len(train):
        raise PlacerecError(f"{manifest.source}: --val-fraction {val_fraction} leaves no training rows of "
                            f"{len(train)}; lower it or add rows with split=val")
    log.warning("%s: validation is a random %.0f%% of the rows: the manifest has no %s column with two or more "
                "values to hold out whole, so validation images are near-duplicates of training ones and its "
                "score is optimistic (add split=val rows from another day or drive)", manifest.source,
                100 * val_fraction, "/".join(GROUP_COLUMNS))
    pick = rng.permutation(len(train))
    return np.sort(train[pick[n_val:]]), np.sort(train[pick[:n_val]])


@dataclass(frozen=True)
class Targets:
    """A task's targets for every manifest row and what its checkpoint's head records.

    Attributes:
        values: ``[R]`` class indices (-1: a place not in training) or ``[R, 2]`` standardised x,y.
        head: the head description (``kind``, ``label``, ``classes``/``class_xy`` or ``mean``/``scale``).
        n_out: outputs of the head.
    """

    values: np.ndarray
    head: dict[str, Any]
    n_out: int


@dataclass(frozen=True)
class LabelledData:
    """The rows a labelled task trains on (``train``, ``val``: indices into ``files``)."""

    files: list[Path]
    targets: Targets
    train: np.ndarray
    val: np.ndarray
    geometry: CameraGeometry
    augment: AugmentConfig | None
    source: str


class LabelledTask(Task):
    """Base of classify, regress and embed: subclasses give ``make_targets``, ``step`` and ``validate``."""

    kind: str = ""
    pooling: str = "avg"  # pooling of the embedder this task trains
    net: TaskNet

    def __init__(self, net: TaskNet, data: LabelledData, optim: OptimConfig, workers: int,
                 meta: dict[str, Any]) -> None:
        self.net, self.data, self.optim, self.workers, self.meta = net, data, optim, workers, meta
        self.name = self.kind
        cfg = net.embedder.config
        self.head = data.targets.head
        self.train_set = LabelledDataset(data.files, data.targets.values, data.geometry, cfg, data.augment, optim.seed)
        self.plain_set = LabelledDataset(data.files, data.targets.values, data.geometry, cfg, None, optim.seed)

    required_columns: tuple[str, ...] = ()  # manifest columns the targets need

    @classmethod
    def make_targets(cls, manifest: Manifest, spec: Any, train: np.ndarray, val: np.ndarray) -> Targets:
        """Targets of every manifest row from ``spec`` (``label``, task options); default: class
        indices over the places (classify, embed)."""
        return class_targets(manifest, cls.kind, spec.label, train, val)

    # -- data
    def order(self, epoch: int) -> list[int]:
        """Training rows in the epoch's order (seeded by seed and epoch)."""
        tr = self.data.train
        return [int(tr[i]) for i in seeded_order(len(tr), self.optim.seed, epoch)]

    def loader(self, idx: list[int], dataset: Dataset, train: bool) -> DataLoader:
        return make_loader(torch.utils.data.Subset(dataset, idx), self.optim.batch, self.workers,
                           drop_last=train and len(idx) > self.optim.batch)

    def batches(self, epoch: int) -> DataLoader | list[Any]:
        self.train_set.set_epoch(epoch)
        order = self.order(epoch)
        if len(order) < 2:  # no batch of two: fit refuses the run (a batch of one breaks batch norm)
            return []
        return self.loader(order, self.train_set, train=True)

    def outputs(self, idx: np.ndarray, fn: Any) -> tuple[torch.Tensor, torch.Tensor]:
        """``fn`` (net or embedder) on rows ``idx`` without augmentation: (outputs, targets)."""
        outs, ys = [], []
        for x, y in self.loader(idx.tolist(), self.plain_set, train=False):
            outs.append(fn(x.contiguous(memory_format=torch.channels_last)).float())
            ys.append(y)
        return torch.cat(outs), torch.cat(ys)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x.contiguous(memory_format=torch.channels_last)).float()

    # -- checkpoint
    def state(self) -> dict[str, Any]:
        return {"task": self.kind, "head": self.head, "geometry": self.data.geometry.to_dict(),
                "head_state": {k: v.detach().clone() for k, v in self.net.head.state_dict().items()}}

    def title(self) -> str:
        return f"{self.kind} ({self.net.embedder.config.backbone}, init {self.net.embedder.config.init})"


def class_targets(manifest: Manifest, kind: str, label: str, train: np.ndarray, val: np.ndarray) -> Targets:
    """Class indices over the places of the training rows (natural order); their centres for answers."""

    labels = manifest.labels(label)
    classes = sorted(set(labels[train].tolist()), key=natural_key)
    cls_index = {c: i for i, c in enumerate(classes)}
    unknown = sorted({labels[i] for i in val if labels[i] not in cls_index})
    if unknown:
        log.warning(
            "%d validation place(s) never seen in training (e.g. %s); they count as errors", len(unknown), unknown[0])
    if len(classes) < 2:
        raise PlacerecError(f"{manifest.source}: the training rows hold {len(classes)} {label} label(s) "
                            f"({', '.join(map(str, classes))}); a {kind} model needs at least 2 places")
    values = np.array([cls_index.get(lab, -1) for lab in labels], dtype=np.int64)
    xy = manifest.xy()
    centres = [xy[train][values[train] == i].mean(0).tolist() if manifest.has_xy else [None, None]
               for i in range(len(classes))]
    return Targets(values, {"kind": kind, "label": label, "classes": classes, "class_xy": centres}, len(classes))



