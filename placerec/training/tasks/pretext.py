"""Task ``pretext``: the radial-patch jigsaw on unlabelled images (:mod:`placerec.training.pretext`).

Fresh samples every epoch (or a fixed set); loss and slot accuracy over the informative
slots only (slot 0 carries no information under relative labels).
"""

from __future__ import annotations

from typing import Any

import torch
from torch.utils.data import DataLoader

from placerec.core.workers import make_loader
from placerec.data.omni import CameraGeometry
from placerec.models.heads import PretextNet
from placerec.training.pretext import PretextDataset, RadialPatchTask, check_loss, pretext_loss, slot_accuracy
from placerec.training.trainer import OptimConfig, Task, seeded_order


class PretextTask(Task):
    name = "pretrain"
    net: PretextNet

    def __init__(self, net: PretextNet, dataset: PretextDataset, task: RadialPatchTask, loss: str,
                 geometry: CameraGeometry, optim: OptimConfig, workers: int, meta: dict[str, Any],
                 val_dataset: PretextDataset | None = None) -> None:
        check_loss(loss)
        self.net, self.dataset, self.task, self.loss = net, dataset, task, loss
        self.geometry, self.optim, self.workers, self.meta = geometry, optim, workers, meta
        self.val_dataset = val_dataset  # images never trained on, one fixed sample each

    def validate(self, epoch: int) -> dict[str, float]:
        """Informative-slot accuracy on the held-out images (``val_slot_acc``): what the pretext learned,
        where the training accuracy also counts images it may have memorised."""
        if self.val_dataset is None or len(self.val_dataset) == 0:
            return {}
        right = total = 0.0
        first = self.task.first_informative_slot
        for x, labels in make_loader(self.val_dataset, self.optim.batch, 0):
            logits = self.net(x.contiguous(memory_format=torch.channels_last)).float()
            n = labels[:, first:].numel()
            right += slot_accuracy(logits, labels, first) * n
            total += n
        return {"slot_acc": right / max(total, 1.0)}

    def batches(self, epoch: int) -> DataLoader:
        ds = self.dataset
        ds.set_epoch(epoch)
        order = seeded_order(len(ds), self.optim.seed, epoch)
        return make_loader(torch.utils.data.Subset(ds, order), self.optim.batch, self.workers,
                           drop_last=len(ds) > self.optim.batch)

    def step(self, batch: Any) -> tuple[torch.Tensor, dict[str, float]]:
        x, labels = batch
        logits = self.net(x.contiguous(memory_format=torch.channels_last)).float()
        first = self.task.first_informative_slot
        return (pretext_loss(logits, labels, self.loss, first),
                {"slot_acc": slot_accuracy(logits, labels, first), "n": len(x)})

    def state(self) -> dict[str, Any]:
        head = self.net.head
        return {"task": "pretext", "geometry": self.geometry.to_dict(),
                "head": {"kind": "pretext", "n_patches": self.task.n_patches, "hidden": head.net[1].out_features,
                         "grid": head.pool.output_size},
                "head_state": {k: v.detach().clone() for k, v in head.state_dict().items()}}

    def title(self) -> str:
        t = self.task
        return (f"radial-patch pretext, N={t.n_patches}, {t.labels} labels "
                f"(informative-slot chance {t.chance:.2f})")
