"""Task ``classify``: one output per place (cell or section), cross-entropy (the warehouse thesis)."""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F

from placerec.training.tasks.labelled import LabelledTask


class ClassifyTask(LabelledTask):
    kind = "classify"
    monitor = "val_acc"
    mode = "max"

    def step(self, batch: Any) -> tuple[torch.Tensor, dict[str, float]]:
        x, y = batch
        out = self.forward(x)
        y = y.long()
        return F.cross_entropy(out, y), {"acc": float((out.argmax(1) == y).float().mean()), "n": len(x)}

    def validate(self, epoch: int) -> dict[str, float]:
        if len(self.data.val) == 0:
            return {}
        o, y = self.outputs(self.data.val, self.net)
        ok = y >= 0  # places never seen in training count as errors, not in the loss
        loss = float(F.cross_entropy(o[ok], y[ok])) if ok.any() else float("nan")
        return {"loss": loss, "acc": float((o.argmax(1) == y).float().mean())}
