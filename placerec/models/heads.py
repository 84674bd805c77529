"""Task heads on an :class:`~placerec.models.embedder.Embedder`, shared by training and inference.

Every trained checkpoint stores its head as ``head`` (a JSON description, ``kind`` first) and
``head_state`` (the head's state dict); :func:`task_net` rebuilds the network from those two,
so inference code never imports training code. State-dict names are part of the checkpoint
format (version 1): the classify head is one ``nn.Linear`` (``weight``, ``bias``), the
regression head an MLP (``0.*``, ``2.*``), the embedding head a cosine classifier
(``weight``) or nothing, the pretext head ``net.1.*``, ``net.4.*``.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from placerec.core.errors import PlacerecError
from placerec.models.embedder import Embedder

TASK_KINDS = ("classify", "regress", "embed")


class CosineClassifier(nn.Module):
    """Logits = scale x cosine(embedding, class weight) (normalised softmax; the embedding is the
    L2-normalised descriptor the index stores)."""

    def __init__(self, dim: int, n_classes: int, scale: float = 16.0) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.randn(n_classes, dim) * 0.01)
        self.scale = scale

    def forward(self, e: torch.Tensor) -> torch.Tensor:
        return self.scale * e @ F.normalize(self.weight, dim=1).T


def regression_head(width: int, hidden: int = 256) -> nn.Module:
    """The warehouse thesis's regression head: a two-layer MLP to (x, y), standardised."""
    return nn.Sequential(nn.Linear(width, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, 2))


class TaskNet(nn.Module):
    """Embedder + task head. ``forward``: ``[B, 3, S, S]`` -> logits ``[B, C]``, standardised x,y
    ``[B, 2]`` or (task ``embed``) cosine logits / the embedding itself.

    ``classify`` and ``regress`` read the pooled features before the projection; ``embed``
    reads the L2-normalised embedding the index stores.
    """

    def __init__(self, embedder: Embedder, task: str, n_out: int, embed_loss: str = "ce") -> None:
        super().__init__()
        if task not in TASK_KINDS:
            raise PlacerecError(f"unknown task head {task!r}; known: {', '.join(TASK_KINDS)}")
        self.embedder = embedder
        self.task = task
        width = embedder.feature_dim
        if task == "classify":
            self.head: nn.Module = nn.Linear(width, n_out)
        elif task == "regress":
            self.head = regression_head(width)
        else:
            self.head = CosineClassifier(embedder.dim, n_out) if embed_loss == "ce" else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.task == "embed":
            return self.head(self.embedder(x))
        return self.head(self.embedder.pooled(x))


class PretextHead(nn.Module):
    """Backbone feature map ``[B, C, h, w]`` -> slot logits ``[B, N, N]`` (slot j: which patch is here).

    The map is pooled to a ``grid x grid`` layout and flattened, not globally averaged: the
    answer depends on where each patch sits, which a global average would erase.
    """

    def __init__(self, in_features: int, n_patches: int, hidden: int = 512, grid: int = 3) -> None:
        super().__init__()
        self.n = n_patches
        self.pool = nn.AdaptiveAvgPool2d(grid)
        self.net = nn.Sequential(nn.Flatten(), nn.Linear(in_features * grid * grid, hidden), nn.ReLU(inplace=True),
                                 nn.Dropout(0.1), nn.Linear(hidden, n_patches * n_patches))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(self.pool(x)).view(-1, self.n, self.n)


class PretextNet(nn.Module):
    """Embedder backbone + :class:`PretextHead`: ``[B, 3, S, S] -> [B, N, N]``."""

    def __init__(self, embedder: Embedder, n_patches: int, hidden: int = 512, grid: int = 3) -> None:
        super().__init__()
        self.embedder = embedder
        self.head = PretextHead(embedder.backbone.num_features, n_patches, hidden, grid)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.embedder.backbone.forward_features(x))


def task_net(embedder: Embedder, head: dict[str, Any], head_state: dict[str, torch.Tensor] | None,
             source: str) -> nn.Module:
    """The network a checkpoint's ``head`` description and state define (eval mode)."""
    kind = head.get("kind")
    net: nn.Module
    if kind == "pretext":
        net = PretextNet(embedder, int(head["n_patches"]), int(head.get("hidden", 512)), int(head.get("grid", 3)))
    elif kind in TASK_KINDS:
        n_out = 2 if kind == "regress" else len(head.get("classes", []))
        net = TaskNet(embedder, kind, n_out, head.get("loss", "ce"))
    else:
        raise PlacerecError(f"{source}: unknown head kind {kind!r}; was it written by a newer placerec?")
    if head_state is not None:
        try:
            net.head.load_state_dict(head_state, strict=True)  # type: ignore[union-attr]
        except RuntimeError as e:
            raise PlacerecError(f"{source}: its head weights do not match its head description "
                                f"({str(e).splitlines()[0]}); the file is damaged, retrain or restore it") from None
    return net.eval()
