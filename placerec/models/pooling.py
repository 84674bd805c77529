"""Global poolings: ``[B, C, h, w] -> [B, C]``."""

from __future__ import annotations

import torch
from torch import nn


class GeM(nn.Module):
    """Generalised-mean pooling (Radenovic et al., "Fine-tuning CNN Image Retrieval with No
    Human Annotation", TPAMI 2018): ``(mean x^p)^(1/p)``, p learnable, starting at 3."""

    def __init__(self, p: float = 3.0, eps: float = 1e-6) -> None:
        super().__init__()
        self.p = nn.Parameter(torch.tensor(float(p)))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        p = self.p.clamp(min=1.0)
        return x.clamp(min=self.eps).pow(p).mean((2, 3)).pow(1.0 / p)


class AvgPool(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.mean((2, 3))


POOLINGS: dict[str, type[nn.Module]] = {"gem": GeM, "avg": AvgPool}
