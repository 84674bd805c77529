"""Poolings of a feature map ``[B, C, h, w]``: global (``[B, C]``) or over a grid of regions
(``[B, R * C]``, each region L2-normalised), the layout of the scene kept in the descriptor."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import cast

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from placerec.core.errors import OptionError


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

    def regions(self, x: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """``[B, C, h, w]``, ``weights [R, h * w]`` (rows sum to 1) -> ``[B, C, R]``: GeM over each region."""
        p = self.p.clamp(min=1.0)
        return (x.clamp(min=self.eps).pow(p).flatten(2) @ weights.T).pow(1.0 / p)


class AvgPool(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.mean((2, 3))

    def regions(self, x: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        return x.flatten(2) @ weights.T


POOLINGS: dict[str, type[nn.Module]] = {"gem": GeM, "avg": AvgPool}


def parse_regions(spec: str) -> tuple[int, int]:
    """``""`` (global: one region) or ``"RxC"`` (a grid of R rows and C columns, 1..8 each) -> ``(R, C)``."""
    if not spec:
        return 1, 1
    rows, sep, cols = spec.lower().partition("x")
    if sep and rows.isdigit() and cols.isdigit() and 1 <= int(rows) <= 8 and 1 <= int(cols) <= 8:
        return int(rows), int(cols)
    raise OptionError(f"bad regions {spec!r}: use global or RxC, a grid of R rows and C columns (1..8 each), "
                      "e.g. 3x3")


def canonical_regions(spec: str) -> str:
    """The recorded form: ``""`` for a global pooling (``global``, ``1x1``), else ``"RxC"``."""
    rows, cols = parse_regions("" if spec in ("", "global") else spec)
    return "" if rows == cols == 1 else f"{rows}x{cols}"


@functools.lru_cache(maxsize=64)
def region_weights(h: int, w: int, rows: int, cols: int) -> np.ndarray:
    """``[rows * cols, h * w]`` float32 averaging weights of a grid of regions over an ``h x w`` map, row-major; region
    (i, j) spans rows ``floor(i h / R) .. ceil((i + 1) h / R)`` and likewise columns (adaptive pooling's
    bins, overlapping where the map does not divide), so every cell of the map counts."""
    out = np.zeros((rows * cols, h, w), np.float32)
    for i in range(rows):
        for j in range(cols):
            r0, r1 = (i * h) // rows, -((-(i + 1) * h) // rows)  # floor and ceiling
            c0, c1 = (j * w) // cols, -((-(j + 1) * w) // cols)
            out[i * cols + j, r0:r1, c0:c1] = 1
    flat = out.reshape(rows * cols, h * w)
    flat /= flat.sum(1, keepdims=True)
    flat.setflags(write=False)
    return flat  # numpy, not a tensor: one made under torch.inference_mode could not be traced for ONNX later


def pool_regions(pool: nn.Module, x: torch.Tensor, rows: int = 1, cols: int = 1) -> torch.Tensor:
    """``pool`` (a module of :data:`POOLINGS`) over each region of a ``rows x cols`` grid, each region's
    vector L2-normalised, side by side: ``[B, C, h, w] -> [B, rows * cols * C]`` (region-major). The layout of
    the view stays in the descriptor: spatial-pyramid / R-MAC-style regional pooling (Lazebnik et al., CVPR
    2006; Tolias et al., ICLR 2016) keeps *where* things are as well as *what*. One region is the global
    pooling itself (not normalised: the embedder normalises)."""
    if rows * cols == 1:
        return pool(x)
    weights = torch.tensor(region_weights(int(x.shape[2]), int(x.shape[3]), rows, cols), dtype=x.dtype)
    per_region = cast(Callable[..., torch.Tensor], pool.regions)(x, weights)  # [B, C, R]
    return F.normalize(per_region.transpose(1, 2), dim=2).flatten(1)
