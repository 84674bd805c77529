"""Task ``regress``: a two-layer MLP to x,y in metres, SmoothL1 on standardised targets (the thesis)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from placerec.data.manifest import Manifest
from placerec.training.tasks.labelled import LabelledTask, Targets


class RegressTask(LabelledTask):
    kind = "regress"
    monitor = "val_l1_m"
    mode = "min"
    required_columns = ("x", "y")

    @classmethod
    def make_targets(cls, manifest: Manifest, spec: Any, train: np.ndarray, val: np.ndarray) -> Targets:
        xy = manifest.xy()
        mean, scale = xy[train].mean(0), float(xy[train].std(0).max() or 1.0)
        values = ((xy - mean) / scale).astype(np.float32)
        return Targets(values, {"kind": cls.kind, "label": spec.label, "mean": mean.tolist(), "scale": scale}, 2)

    def step(self, batch: Any) -> tuple[torch.Tensor, dict[str, float]]:
        x, y = batch
        out = self.forward(x)
        l1 = float((out.detach() - y).abs().mean()) * self.head["scale"]
        return F.smooth_l1_loss(out, y), {"l1_m": l1, "n": len(x)}

    def validate(self, epoch: int) -> dict[str, float]:
        if len(self.data.val) == 0:
            return {}
        o, y = self.outputs(self.data.val, self.net)
        d = (o - y) * self.head["scale"]
        return {"loss": float(F.smooth_l1_loss(o, y)), "l1_m": float(d.abs().mean()),
                "err_m": float(d.norm(dim=1).mean())}
