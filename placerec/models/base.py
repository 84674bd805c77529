"""The interface every backbone implements."""

from __future__ import annotations

import torch
from torch import nn


class Backbone(nn.Module):
    """A CNN trunk: ``forward_features`` ``[B, 3, H, W] -> [B, num_features, h, w]``; ``forward_head``
    applies its ImageNet classifier to those features."""

    num_features: int

    def forward_features(self, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def forward_head(self, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError
