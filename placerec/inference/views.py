"""Yaw-turned views of a preprocessed batch: test-time rotation search, shared by every path that embeds
queries (in this process, and in Ray actors)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from placerec.core.errors import OptionError
from placerec.data.omni import CameraGeometry, yaw_matrix


def rotated_views(batch: torch.Tensor, n: int, geometry: CameraGeometry | None = None) -> list[torch.Tensor]:
    """The batch turned by 0, 360/n, 2*360/n, ... degrees of yaw (test-time yaw averaging: a heading
    change alone should not change the place): rotated about the image centre (circle models),
    about the circle's centre in the frame's own pixels (``frame``), circularly shifted
    (``equirect``); a ``perspective`` camera has no yaw to average over."""
    if n == 1:
        return [batch]
    kind = geometry.yaw if geometry is not None else "rotate"
    if kind == "none":
        raise OptionError(f"--rotations {n}: this {geometry.model if geometry else ''} camera does not turn with the "
                          "robot (yaw none: turning changes what it sees); use --rotations 1, or \"yaw\": \"rotate\" "
                          "in camera.json for a lens that looks up")
    width = batch.shape[3]
    geo = geometry if geometry is not None else CameraGeometry(cx=0.0, cy=0.0, r_outer=1.0)  # about the centre
    # F.affine_grid maps output to input in normalised coordinates (align_corners=False): the inverse of the
    # augmentation's OpenCV map (omni.yaw_matrix, input to output pixels), so both paths turn alike
    norm = np.array([[2 / width, 0, 1 / width - 1], [0, 2 / width, 1 / width - 1], [0, 0, 1]])
    views = []
    for i in range(n):
        if kind == "shift":
            rolled = torch.roll(batch, int(round(i * width / n)), dims=3)
            views.append(rolled.contiguous(memory_format=torch.channels_last))
            continue
        forward = np.vstack([yaw_matrix(geo, width, 360.0 * i / n), [0.0, 0.0, 1.0]])
        theta = torch.tensor((norm @ np.linalg.inv(forward) @ np.linalg.inv(norm))[:2], dtype=batch.dtype)
        grid = F.affine_grid(theta.expand(len(batch), 2, 3), list(batch.shape), align_corners=False)
        views.append(F.grid_sample(batch, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
                     .contiguous(memory_format=torch.channels_last))
    return views


def embed_views(run: Any, batch: torch.Tensor, rotations: int, geometry: CameraGeometry | None,
                max_images: int = 32) -> np.ndarray:
    """``[B, D]`` outputs of ``run`` (a batch -> ``[B, D]`` callable), or with ``rotations`` R > 1 ``[B, R * D]``:
    the outputs of the R yaw-turned views of each image side by side, view 0 first.

    The views go to the network in calls of at most ``max(B, max_images)`` images: a single query's views in
    one pass (8 views at 64 px: 14 against 61 ms one view at a time, torch on 2 cores), a full batch one view
    at a time (all views of a batch in one call held rotations x the batch's activations: 4.6 GB of an
    evaluate's peak against 1.2 GB for the index build)."""
    if rotations == 1:
        return run(batch)
    b = len(batch)
    per_call = max(1, max_images // max(b, 1))  # views in one call
    views = rotated_views(batch, rotations, geometry)
    parts = []
    for s in range(0, rotations, per_call):
        group = views[s:s + per_call]
        x = group[0] if len(group) == 1 else torch.cat(group).contiguous(memory_format=torch.channels_last)
        parts.append(np.asarray(run(x)).reshape(len(group), b, -1))  # view-major: row v * B + i
    out = np.concatenate(parts)  # [R, B, D]
    return out.transpose(1, 0, 2).reshape(b, -1)
