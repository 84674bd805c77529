"""Task ``embed``: a retrieval embedding (the L2-normalised descriptor the index stores).

``ce``: a cosine classifier over places with the embedding before it (the embedded-system
paper); ``triplet``: batch-hard triplets (Hermans et al., "In Defense of the Triplet Loss",
2017), positives = same place, batches built of 4 images per place. Validation: recall@1 of
the validation rows against the training rows.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from placerec.data.manifest import Manifest
from placerec.training.tasks.labelled import LabelledTask, Targets

LOSSES = ("ce", "triplet")


def batch_hard_triplet(emb: torch.Tensor, labels: torch.Tensor, margin: float = 0.2) -> torch.Tensor:
    """For each anchor the farthest positive and the nearest negative in the batch (hard negatives:
    look-alike places), hinge at ``margin``, mean over the anchors that have both (none: 0):
    pytorch-metric-learning's BatchHardMiner and TripletMarginLoss
    (:func:`placerec.training.tasks.adapt.metric_loss`)."""
    from placerec.training.tasks.adapt import metric_loss

    return metric_loss("triplet", margin)(emb, labels)


def pk_order(labels: np.ndarray, k: int, seed: int, epoch: int) -> list[int]:
    """An epoch's order in groups of k images of one place (for the triplet loss's positives)."""
    rng = np.random.default_rng([seed, epoch, 7])
    groups = []
    for lab in np.unique(labels):
        idx = rng.permutation(np.flatnonzero(labels == lab))
        groups += [idx[i:i + k].tolist() for i in range(0, len(idx) - k + 1, k)] or [idx.tolist()]
    order = rng.permutation(len(groups))
    return [i for g in order for i in groups[g]]


class EmbedTask(LabelledTask):
    kind = "embed"
    monitor = "val_recall1"
    mode = "max"
    pooling = "gem"

    @classmethod
    def make_targets(cls, manifest: Manifest, spec: Any, train: np.ndarray, val: np.ndarray) -> Targets:
        targets = super().make_targets(manifest, spec, train, val)
        targets.head["loss"] = spec.embed_loss
        return targets

    @property
    def loss(self) -> str:
        return str(self.head.get("loss", "ce"))

    def order(self, epoch: int) -> list[int]:
        if self.loss != "triplet":
            return super().order(epoch)
        tr = self.data.train
        return [int(tr[i]) for i in pk_order(self.data.targets.values[tr], 4, self.optim.seed, epoch)]

    def step(self, batch: Any) -> tuple[torch.Tensor, dict[str, float]]:
        x, y = batch
        out, y = self.forward(x), y.long()
        if self.loss == "triplet":
            return batch_hard_triplet(out, y), {"n": len(x)}
        return F.cross_entropy(out, y), {"acc": float((out.argmax(1) == y).float().mean()), "n": len(x)}

    def validate(self, epoch: int) -> dict[str, float]:
        if len(self.data.val) == 0:
            return {}
        o, y = self.outputs(self.data.val, self.net.embedder)
        ref, ry = self.outputs(self.data.train, self.net.embedder)
        res = {"recall1": float((ry[torch.cdist(o, ref).argmin(1)] == y).float().mean())}
        if self.loss == "ce":
            ok = y >= 0
            res["loss"] = float(F.cross_entropy(self.net.head(o[ok]), y[ok])) if ok.any() else float("nan")
        return res
