"""Place models of other sensors, and their fusion with sensor dropout.

Encoders map one sensor's reading to a feature vector:

- :class:`RadioEncoder` (UWB ranges, 60 GHz RSSI): an MLP over the normalised readings with missing
  ones set to 0 and a presence mask beside them, so "no reading" is never confused with a value;
- :class:`RangeEncoder` (LiDAR): a 2-D CNN on the ``[2, channels, bins]`` range/intensity image,
  padded circularly in azimuth (the sweep wraps around);
- :class:`PointEncoder` (LiDAR): PointNet (a shared per-point MLP, max-pooled);
- :class:`VectorEncoder` (camera): an MLP over a frozen image embedding.

:class:`FusionNet` concatenates the features of each sensor, each multiplied by that sensor's
presence (0 or 1) and followed by the presence flags, and puts a head on top. In training each
present sensor of a sample is dropped with probability ``drop`` (:func:`sensor_dropout`), never all
of them, so the head learns to answer from any subset; at query time absent sensors are simply
zeros with presence 0.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

RADIO_SCALE = {"uwb": (5.0, 5.0), "mmwave": (-60.0, 15.0)}  # (centre, scale) of the raw readings
# Chance that training hides each present radio reading (an anchor down, a link blocked), so the model does not
# stake a place on one anchor. On the warehouse's tuning days 0 / 0.1 / 0.25 / 0.5 tie (all four sensors fused
# 69.8 / 70.0 / 70.0 / 69.7%, means of 3 training seeds that spread about 2 points; benchmarks/results/
# fusion_days.md): 0.1, chosen by one seed's run first, stands as the tie's incumbent.
READING_DROPOUT = 0.1


class RadioEncoder(nn.Module):
    """Readings standardised per slot with the training rows' mean and std (``centre``, ``scale``
    buffers, set by :meth:`fit_scaling`): neighbouring cells differ by a few centimetres of range
    out of metres, which an MLP on globally scaled inputs did not resolve (5% held-out accuracy
    for UWB at 438 cells, measured)."""

    centre: torch.Tensor
    scale: torch.Tensor

    def __init__(self, k: int, centre: float, scale: float, dim: int = 128, hidden: int = 256) -> None:
        super().__init__()
        self.register_buffer("centre", torch.full((k,), float(centre)))
        self.register_buffer("scale", torch.full((k,), float(scale)))
        self.net = nn.Sequential(nn.Linear(2 * k, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, dim), nn.ReLU())

    def fit_scaling(self, x: torch.Tensor) -> None:
        """Per-slot mean and std of the present readings of ``x`` (slots never present keep the defaults)."""
        have = torch.isfinite(x)
        n = have.sum(0)
        v = torch.where(have, x, torch.zeros_like(x))
        mean = v.sum(0) / n.clamp(min=1)
        var = (torch.where(have, x - mean, torch.zeros_like(x)) ** 2).sum(0) / n.clamp(min=1)
        ok = n >= 2
        self.centre[ok] = mean[ok]
        self.scale[ok] = var[ok].sqrt().clamp(min=1e-3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        have = torch.isfinite(x)
        if self.training:  # reading dropout (READING_DROPOUT): what an anchor down for a day looks like
            have = have & (torch.rand(x.shape) >= READING_DROPOUT)
        v = torch.where(have, (x - self.centre) / self.scale, torch.zeros_like(x))
        return self.net(torch.cat([v, have.float()], 1))


class RangeEncoder(nn.Module):
    def __init__(self, dim: int = 128, width: int = 16) -> None:
        super().__init__()
        w = width
        self.convs = nn.ModuleList([nn.Conv2d(2, w, 3, stride=(1, 2)), nn.Conv2d(w, w, 3), nn.Conv2d(w, 2 * w, 3),
                                    nn.Conv2d(2 * w, 2 * w, 3)])  # the first halves the azimuth: bins are many
        self.bns = nn.ModuleList([nn.BatchNorm2d(c) for c in (w, w, 2 * w, 2 * w)])
        self.fc = nn.Sequential(nn.Linear(2 * w * 4, dim), nn.ReLU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for i, (conv, bn) in enumerate(zip(self.convs, self.bns)):
            x = F.pad(x, (1, 1, 0, 0), mode="circular")  # azimuth wraps around
            x = F.pad(x, (0, 0, 1, 1))  # elevation does not
            x = F.relu(bn(conv(x)))
            if i % 2 == 1:
                x = F.max_pool2d(x, (1, 2)) if x.shape[2] < 4 else F.max_pool2d(x, 2)
        # pooled over elevation, and over azimuth into 4 sectors (robot-frame front/left/back/right)
        x = F.adaptive_avg_pool2d(x, (1, 4)).flatten(1)
        return self.fc(x)


class PointEncoder(nn.Module):
    def __init__(self, dim: int = 128) -> None:
        super().__init__()
        self.point = nn.Sequential(nn.Conv1d(4, 64, 1), nn.BatchNorm1d(64), nn.ReLU(), nn.Conv1d(64, 128, 1),
                                   nn.BatchNorm1d(128), nn.ReLU(), nn.Conv1d(128, 256, 1), nn.BatchNorm1d(256),
                                   nn.ReLU())
        self.fc = nn.Sequential(nn.Linear(256, dim), nn.ReLU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [B, P, 4]
        return self.fc(self.point(x.transpose(1, 2)).amax(2))


class VectorEncoder(nn.Module):
    def __init__(self, k: int, dim: int = 128) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.LayerNorm(k), nn.Linear(k, 256), nn.ReLU(), nn.Linear(256, dim), nn.ReLU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def make_encoder(sensor: str, shape: tuple[int, ...], lidar_encoder: str = "range", dim: int = 128) -> nn.Module:
    """The encoder of ``sensor`` for inputs of one sample's ``shape``."""
    if sensor in RADIO_SCALE:
        c, s = RADIO_SCALE[sensor]
        return RadioEncoder(shape[0], c, s, dim)
    if sensor == "lidar":
        return PointEncoder(dim) if lidar_encoder == "points" else RangeEncoder(dim)
    return VectorEncoder(shape[0], dim)


def sensor_dropout(present: torch.Tensor, drop: float, generator: torch.Generator | None = None) -> torch.Tensor:
    """Drop each present sensor of each sample with probability ``drop``, keeping at least one present
    sensor per sample (a random one where all would go). ``present``: ``[B, S]`` bool."""
    keep = torch.rand(present.shape, generator=generator) >= drop
    out = present & keep
    empty = ~out.any(1) & present.any(1)
    if empty.any():
        score = torch.rand(present.shape, generator=generator)[empty]
        pick = torch.where(present[empty], score, torch.full_like(score, -1.0)).argmax(1)
        out[empty] = F.one_hot(pick, present.shape[1]).bool()
    return out


class FusionNet(nn.Module):
    """Encoders per sensor, concatenated with presence, and a head (classes or x,y)."""

    def __init__(self, sensors: tuple[str, ...], shapes: dict[str, tuple[int, ...]], n_out: int,
                 lidar_encoder: str = "range", dim: int = 128, drop: float = 0.0) -> None:
        super().__init__()
        self.sensors = sensors
        self.drop = drop
        self.encoders = nn.ModuleDict({s: make_encoder(s, shapes[s], lidar_encoder, dim) for s in sensors})
        k = dim * len(sensors) + len(sensors)
        self.head = nn.Sequential(nn.Linear(k, 256), nn.ReLU(), nn.Dropout(0.1), nn.Linear(256, n_out))

    def forward(self, inputs: dict[str, torch.Tensor], present: torch.Tensor) -> torch.Tensor:
        """``inputs[s]``: a batch of sensor ``s`` (any values where absent); ``present``: ``[B, S]`` bool."""
        if self.training and self.drop > 0 and len(self.sensors) > 1:
            present = sensor_dropout(present, self.drop)
        feats = []
        for j, s in enumerate(self.sensors):
            x = inputs[s]
            if x.dtype.is_floating_point and s not in RADIO_SCALE:
                x = torch.nan_to_num(x)
            f = self.encoders[s](x)
            feats.append(f * present[:, j:j + 1].float())
        return self.head(torch.cat([*feats, present.float()], 1))
