"""LiDAR odometry: a CNN on consecutive range images (``placerec odometry train|run``), and ICP scan
matching as the classical anchor measured beside it.

The network follows the laser-odometry paper this toolkit draws on: the two sweeps' range images
(``[16, bins]``, log range) stacked as two channels go through conv3x3-32, conv3x3-32, max-pool,
conv3x3-64, conv3x3-64, max-pool (padded circularly in azimuth), then fully connected layers
(default 256/128/32) to the motion of the second sweep in the first's frame: ``dx`` (forward),
``dy`` (left) in metres and ``dheading`` in degrees, regressed on standardised targets with the
mean squared error. Regularisation as published: dropout 10% on the fully connected layers, max-norm
4 on their weights (after every step), L2 0.01 (Adam's weight decay). The convolutions can be
pretrained as an autoencoder on the range-image pairs (``--autoencoder-epochs``).

Not in the paper, each measured (docs/RESULTS.md section 6): batch norm after each convolution; a
third input channel, the range change between the two sweeps in metres (:func:`pair_batch`; without
it the net stayed at the mean motion); the second sweep turned onto the first by the azimuth
cross-correlation before the network (``align``); the translation rescaled by factors fitted on the
validation pairs (``calibrate``); 20 epochs with the learning rate x0.3 every 7; the turn weighted
0.1 against dx, dy in the loss (``turn_weight``); and at run time each pair estimated both ways
(:class:`OdometryModel`). Together, on the benchmark's held-out drives with 8 training drives:
1.60 cm per 18.9 cm step (8.4%), against 5.68 cm for the paper's recipe with the difference
channel at 8 epochs (4 drives). ``--no-align --no-calibrate --turn-weight 1`` and ``--step 0``
give that recipe back.

Training pairs come from the drives of a sequence manifest (``sequence``, frame order or
``timestamp``, ground-truth ``x,y,heading`` and a ``lidar`` column): each frame with its 1st, 2nd and
3rd next frame, and every pair also in reverse order (the inverse motion), as in the paper; pairs
across a ``kidnap`` are left out.

:func:`icp_2d` is point-to-line ICP (point-to-point as an option; k-d tree, trimmed correspondences) on the
sweep's near-horizontal channels projected to the plane: a planar robot's scan matcher. Open3D was
the library asked for; its wheel installs here but does not import (it needs the system library
libusb-1.0), so this is SciPy's k-d tree and our SVD step.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from placerec.core.errors import OptionError, PlacerecError
from placerec.core.io import load_torch, save_torch, write_json
from placerec.data.manifest import (
    Manifest,
    check_time_order,
    is_number,
    kidnap_flags,
    natural_key,
    read_manifest,
    sample_folders,
    write_manifest,
)
from placerec.data.sequences import compose, relative_motion, row_times
from placerec.evaluation.trajectory import Trajectory
from placerec.evaluation.viewer import Viewer, ViewerTarget, open_viewer
from placerec.sensors.data import range_input
from placerec.training.trainer import OptimConfig, RunFiles, Task, fit, resumed_state, seeded_order, settings_diff

log = logging.getLogger(__name__)

ODOMETRY_FORMAT = "placerec.lidar_odometry"
# the motions' frame: x forward, y left. Models from before 2026-12-20 have no "frame": their targets
# took heading 0 as +x, i.e. x the robot's right and y forward (and the synthetic LiDAR turned so)
ODOMETRY_FRAME = "forward-left"
OLD_FRAME = ("was trained before 2026-12-20, when its motions were in another frame (x the robot's right, y "
             "forward); train it again with placerec odometry train")
MAX_TURN_DEG = 90.0  # the most a sweep turns from the one before that the alignment considers (azimuth_shifts)


@dataclass(frozen=True)
class OdometrySpec:
    """The network and the pairing (defaults: the paper's)."""

    conv: tuple[int, ...] = (32, 32, 64, 64)
    fc: tuple[int, ...] = (256, 128, 32)
    dropout: float = 0.1
    max_norm: float = 4.0
    weight_decay: float = 0.01
    gaps: tuple[int, ...] = (1, 2, 3)
    reverse: bool = True
    autoencoder_epochs: int = 0
    batch_norm: bool = True  # not in the paper: without it training sat at the mean motion (measured)
    rotate: bool = False  # augment: turn both sweeps of a pair by a random azimuth (see rotate_pairs)
    difference: bool = True  # not in the paper: a third channel, the range change between the sweeps (pair_batch)
    align: bool = True  # not in the paper: turn the second sweep onto the first by correlation (azimuth_shifts)
    calibrate: bool = True  # not in the paper: rescale dx, dy by factors fitted on the validation pairs (calibrate)
    # not in the paper: the weight of the turn in the loss, against 1 for dx and dy; chosen on tuning drives apart
    # from the test drives (drift 4.0% against 4.3% at 1: benchmarks/odometry_tuning.py, docs/RESULTS.md §13)
    turn_weight: float = 0.1

    @property
    def channels(self) -> int:
        return 3 if self.difference else 2

    def __post_init__(self) -> None:
        if len(self.conv) != 4 or min(self.conv) < 1 or not self.fc or min(self.fc) < 1:
            raise OptionError("--conv needs 4 positive widths and --fc at least one positive width")
        if not self.gaps or min(self.gaps) < 1:
            raise OptionError("--gaps must be positive frame offsets, e.g. 1,2,3")
        if not (self.turn_weight >= 0 and math.isfinite(self.turn_weight)):
            raise OptionError(f"--turn-weight must be a number >= 0, got {self.turn_weight}")


class OdometryNet(nn.Module):
    def __init__(self, spec: OdometrySpec, channels: int, bins: int) -> None:
        super().__init__()
        c = spec.conv
        self.convs = nn.ModuleList([nn.Conv2d(spec.channels, c[0], 3), nn.Conv2d(c[0], c[1], 3),
                                    nn.Conv2d(c[1], c[2], 3), nn.Conv2d(c[2], c[3], 3)])
        self.norms = nn.ModuleList([nn.BatchNorm2d(w) if spec.batch_norm else nn.Identity() for w in c])
        h, w = channels // 4, bins // 4
        layers: list[nn.Module] = []
        k = c[3] * h * w
        for width in spec.fc:
            layers += [nn.Linear(k, width), nn.ReLU(), nn.Dropout(spec.dropout)]
            k = width
        layers.append(nn.Linear(k, 3))
        self.fc = nn.Sequential(*layers)
        self.max_norm = spec.max_norm
        self.widths = tuple(spec.conv)
        self.difference = spec.difference
        self.align = spec.align

    def features(self, x: torch.Tensor) -> torch.Tensor:
        for i, (conv, norm) in enumerate(zip(self.convs, self.norms)):
            x = F.pad(F.pad(x, (1, 1, 0, 0), mode="circular"), (0, 0, 1, 1))  # azimuth wraps, elevation not
            x = F.relu(norm(conv(x)))
            if i % 2 == 1:
                x = F.max_pool2d(x, 2)
        return x

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(self.features(x).flatten(1))

    def apply_max_norm(self) -> None:
        with torch.no_grad():
            for m in self.fc:
                if isinstance(m, nn.Linear):
                    m.weight.copy_(torch.renorm(m.weight, 2, 0, self.max_norm))


class _Decoder(nn.Module):
    """Mirror of the convolutions for autoencoder pretraining."""

    def __init__(self, c: tuple[int, ...], channels: int = 2) -> None:
        super().__init__()
        self.up = nn.Sequential(nn.Upsample(scale_factor=2), nn.Conv2d(c[3], c[1], 3, padding=1), nn.ReLU(),
                                nn.Upsample(scale_factor=2), nn.Conv2d(c[1], channels, 3, padding=1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.up(x)


# --------------------------------------------------------------------------- data

@dataclass
class Sweeps:
    """The ordered sweeps of a sequence manifest: ``images [N, channels, bins]`` (network input),
    ``points`` (near-horizontal points per sweep, for ICP), poses where known, sequence ids."""

    manifest: Manifest
    images: np.ndarray
    ranges: np.ndarray
    pose: np.ndarray | None  # [N, 3] x, y, heading (deg)
    sequence: np.ndarray
    kidnap: np.ndarray


def read_sweeps(path: str | Path, need_pose: bool = False) -> Sweeps:
    from placerec.core import progress
    from placerec.sensors.data import read_lidar

    man = read_manifest(path, images=False, can_skip=False, keys=("path", "lidar"))
    if "lidar" not in man.columns:
        raise PlacerecError(f"{man.source}: no 'lidar' column (a .npz sweep per row); see the README's file formats")
    seq = np.array([r.get("sequence", "") or "0" for r in man.rows], object)
    order = np.arange(len(man.rows))
    if "timestamp" in man.columns:  # in time order within each sequence, never re-sorted
        try:
            t = np.array([float(r["timestamp"]) for r in man.rows])
        except ValueError:
            bad = next(i for i, r in enumerate(man.rows) if not is_number(r["timestamp"]))
            raise PlacerecError(f"{man.where(bad)}: timestamp {man.rows[bad]['timestamp']!r} is not a number; "
                                "timestamps are seconds") from None
        check_time_order(man, seq, t)
    order = np.lexsort((np.arange(len(seq)), seq))
    man = man.subset(order)
    seq = seq[order]
    base = Path(man.source).parent
    rng_list = []
    shape = None
    for i in progress.track(range(len(man.rows)), total=len(man.rows), desc="reading LiDAR sweeps"):
        rel = (man.rows[i].get("lidar") or "").strip()
        if not rel:
            raise PlacerecError(f"{man.where(i)}: empty lidar path; odometry needs a sweep on every row")
        r = read_lidar(base / rel, man.where(i))["range"]
        if shape is None:
            shape = r.shape
            if r.shape[0] % 4 or r.shape[1] % 4:
                raise PlacerecError(f"{man.where(i)}: a {r.shape[0]} x {r.shape[1]} range image; odometry needs "
                                    "channels and bins divisible by 4")
        if r.shape != shape:
            raise PlacerecError(f"{man.where(i)}: range image {r.shape}, the first {shape}; every sweep needs one size")
        rng_list.append(r)
    ranges = np.stack(rng_list)
    pose = None
    if {"x", "y", "heading"} <= set(man.columns):
        try:
            pose = np.array([[float(r["x"]), float(r["y"]), float(r["heading"])] for r in man.rows])
        except ValueError:
            pose = None
    have = [c for c in ("x", "y", "heading") if c in man.columns]
    lacks = ", ".join(c for c in ("x", "y", "heading") if c not in man.columns)
    if need_pose and pose is None:
        raise PlacerecError(f"{man.source}: training needs the ground-truth pose of every sweep (x, y, heading)"
                            + (f"; there is no {lacks} column" if lacks else ""))
    if have and lacks:
        log.warning("%s: has %s but no %s column: the errors need all three (x, y, heading); misspelt?",
                    man.source, ", ".join(have), lacks)
    kid = kidnap_flags(man) if "kidnap" in man.columns else np.zeros(len(man), dtype=bool)
    return Sweeps(man, range_input(ranges), ranges, pose, seq, kid)


def make_pairs(sw: Sweeps, gaps: tuple[int, ...], reverse: bool) -> tuple[np.ndarray, np.ndarray]:
    """``(pairs [P, 2] row indices, targets [P, 3] dx, dy, dheading)`` (see the module docstring)."""
    assert sw.pose is not None
    pairs, targets = [], []
    n = len(sw.sequence)
    for i in range(n):
        for g in gaps:
            j = i + g
            if j >= n or sw.sequence[j] != sw.sequence[i] or sw.kidnap[i + 1: j + 1].any():
                continue
            for a, b in ((i, j), (j, i)) if reverse else ((i, j),):
                pairs.append((a, b))
                targets.append(relative_motion(*sw.pose[a], *sw.pose[b]))
    if not pairs:
        raise PlacerecError(f"{sw.manifest.source}: no pairs of consecutive sweeps within a sequence")
    return np.array(pairs), np.array(targets, np.float32)


def azimuth_shifts(sw: Sweeps, pairs: np.ndarray, max_turn_deg: float = MAX_TURN_DEG) -> np.ndarray:
    """``[P]`` whole azimuth bins ``k`` that best turn the second sweep of each pair onto the first:
    the peak of the circular cross-correlation over azimuth of their range images (log range, each
    row's mean removed, summed over rows), ``corr[k] = sum_x a[x] b[x - k]``, so ``np.roll(b, k)``
    matches ``a``. A heading change of ``h`` degrees rolls a sweep by ``-h`` degrees' bins
    (:func:`rotate_pairs`), so ``k`` bins estimate ``h = k * 360 / bins``: a classical estimate of the
    turn that :data:`OdometrySpec.align` gives the network, which then learns the translation and the
    residual turn. Only turns up to ``max_turn_deg`` count: an aisle looks much the same from its
    two ends, and unbounded, 8 of the benchmark's 5,904 training pairs (driving straight, 2 and 3
    sweeps apart) peaked at 179-180 degrees, which made the turn's training targets' spread 6.6
    degrees instead of 0.65."""
    a = sw.images[pairs[:, 0]].astype(np.float64)
    b = sw.images[pairs[:, 1]].astype(np.float64)
    a -= a.mean(-1, keepdims=True)
    b -= b.mean(-1, keepdims=True)
    bins = a.shape[-1]
    corr = np.fft.irfft((np.fft.rfft(a, axis=-1) * np.conj(np.fft.rfft(b, axis=-1))).sum(1), n=bins, axis=-1)
    k = np.arange(bins)
    k = np.where(k > bins // 2, k - bins, k)
    corr[:, np.abs(k) * 360.0 / bins > max_turn_deg] = -np.inf
    return k[corr.argmax(-1)].astype(np.int64)


def consecutive_pairs(sw: Sweeps) -> np.ndarray:
    """``[P, 2]`` every pair of neighbouring rows within one sequence (what odometry estimates)."""
    idx = [(i, i + 1) for i in range(len(sw.sequence) - 1) if sw.sequence[i] == sw.sequence[i + 1]]
    return np.array(idx, np.int64).reshape(-1, 2)


def ray_angles(channels: int, bins: int) -> tuple[np.ndarray, np.ndarray]:
    """``(elevation [channels], azimuth [bins])`` in radians of a range image's pixels: VLP-16's
    channels 2 degrees apart from -15 to +15, azimuth bins centred at ``(k + 0.5) * 360 / bins`` deg
    (the synthetic sensor's rays, :func:`placerec.synth.sensors.lidar_rays`)."""
    return np.deg2rad(np.linspace(-15, 15, channels)), (np.arange(bins) + 0.5) * 2 * np.pi / bins


def inverse(m: np.ndarray) -> np.ndarray:
    """``[P, 3]`` inverse motions: where the earlier pose is in the later one's frame (the later pose
    put in a map by :func:`compose` from the origin, and the origin seen from it)."""
    return np.array([relative_motion(*compose(0.0, 0.0, 0.0, *r), 0.0, 0.0, 0.0)
                     for r in np.asarray(m, np.float64).reshape(-1, 3)]).reshape(-1, 3)


def pair_batch(sw: Sweeps, pairs: np.ndarray, difference: bool = False, shifts: np.ndarray | None = None
               ) -> torch.Tensor:
    """``[P, C, channels, bins]``: the two sweeps' range images (:func:`placerec.sensors.data.range_input`)
    and, with ``difference``, the range change ``r1 - r0`` in metres where both have a return (clipped
    to +-1 m, 0 elsewhere): to first order a translation (dx, dy) changes the range at azimuth a by
    -(dx cos a + dy sin a), a signal ~0.01 of the log channels' scale that the network otherwise has to
    find by subtracting them. With ``shifts`` (:func:`azimuth_shifts`), the second sweep is first
    rolled by that many bins onto the first."""
    a, b = pairs[:, 0], pairs[:, 1]
    ib, rb = sw.images[b], sw.ranges[b]
    if shifts is not None:
        ib = np.stack([np.roll(x, int(k), axis=-1) for x, k in zip(ib, shifts)]) if len(b) else ib
        rb = np.stack([np.roll(x, int(k), axis=-1) for x, k in zip(rb, shifts)]) if len(b) else rb
    chans = [sw.images[a], ib]
    if difference:
        ra = sw.ranges[a]
        chans.append(np.where((ra > 0) & (rb > 0), np.clip(rb - ra, -1.0, 1.0), 0.0).astype(np.float32))
    return torch.from_numpy(np.stack(chans, 1))


def rotate_pairs(x: torch.Tensor, y: np.ndarray, shifts: np.ndarray) -> tuple[torch.Tensor, np.ndarray]:
    """Turn the sensor by ``shifts[i]`` azimuth bins in both sweeps of pair i: the images roll by
    ``-shift`` bins and the motion's translation turns by ``-shift`` bins' angle (the heading change
    stays). The training augmentation that keeps the network from learning the drives' usual
    direction instead of reading the sweeps."""
    bins = x.shape[-1]
    xs = torch.stack([torch.roll(x[i], -int(k), dims=-1) for i, k in enumerate(shifts)])
    a = -2 * np.pi * shifts / bins
    c, s = np.cos(a), np.sin(a)
    out = y.copy()
    out[:, 0] = c * y[:, 0] - s * y[:, 1]
    out[:, 1] = s * y[:, 0] + c * y[:, 1]
    return xs, out


# --------------------------------------------------------------------------- training

class OdometryTask(Task):
    def __init__(self, net: OdometryNet, sw: Sweeps, pairs: np.ndarray, y: np.ndarray, tr: np.ndarray,
                 va: np.ndarray, optim: OptimConfig, meta: dict[str, Any], autoencoder: bool = False) -> None:
        self.net, self.sw, self.pairs, self.optim, self.meta = net, sw, pairs, optim, meta
        self.odo = net
        self.true = y.astype(np.float32)
        # align: the network sees the second sweep turned onto the first, and learns the rest of the turn
        self.shifts = azimuth_shifts(sw, pairs) if net.align else None
        if self.shifts is not None:
            y = y.copy()
            y[:, 2] -= self.shifts * 360.0 / sw.images.shape[-1]
        # one scale for both translation components (the rotation augmentation mixes them), none subtracted
        st = float(np.sqrt((y[tr, :2] ** 2).mean())) + 1e-6
        self.mean = np.zeros(3, np.float32)
        self.scale = np.array([st, st, float(np.sqrt((y[tr, 2] ** 2).mean())) + 1e-6], np.float32)
        self.weights = torch.tensor([1.0, 1.0, float(meta["spec"]["turn_weight"])])  # of dx, dy, turn in the loss
        self.raw = y.astype(np.float32)
        self.y = (y - self.mean) / self.scale
        self.rng = np.random.default_rng(optim.seed)
        self.tr, self.va = tr, va
        self.autoencoder = autoencoder
        self.decoder = _Decoder(net.widths, 3 if net.difference else 2) if autoencoder else None
        self.name = "odometry autoencoder" if autoencoder else "lidar odometry"
        self.monitor = None if autoencoder else "val_trans_err_m"
        self.mode = "min"

    @property
    def params(self) -> nn.Module:
        return nn.ModuleList([self.net, self.decoder]) if self.decoder is not None else self.net

    def batches(self, epoch: int) -> list[np.ndarray]:
        order = self.tr[seeded_order(len(self.tr), self.optim.seed, epoch)]
        b = self.optim.batch
        return [order[i:i + b] for i in range(0, len(order), b) if len(order[i:i + b]) > 1]

    def step(self, batch: np.ndarray) -> tuple[torch.Tensor, dict[str, float]]:
        x = pair_batch(self.sw, self.pairs[batch], self.odo.difference,
                       None if self.shifts is None else self.shifts[batch])
        if self.decoder is not None:
            rec = self.decoder(self.odo.features(x))
            return F.mse_loss(rec, x), {"n": len(batch)}
        raw = self.raw[batch]
        if self.meta["spec"].get("rotate"):
            x, raw = rotate_pairs(x, raw, self.rng.integers(0, x.shape[-1], len(batch)))
        out = self.net(x)
        err = (out.float() - torch.from_numpy(((raw - self.mean) / self.scale).astype(np.float32))) ** 2
        return (err * self.weights).sum(1).mean() / self.weights.sum(), {"n": len(batch)}

    def make_optimizer(self, cfg: OptimConfig) -> tuple[torch.optim.Optimizer, Any]:
        """Adam with the paper's L2 as weight decay and max-norm after every step (the decoder's
        parameters too, when pretraining)."""
        wd = self.meta["spec"]["weight_decay"]
        opt = _MaxNormAdam(self.odo, self.params.parameters(), lr=cfg.lr, weight_decay=wd)
        return opt, torch.optim.lr_scheduler.StepLR(opt, step_size=cfg.step or 10**9, gamma=cfg.gamma)

    def validate(self, epoch: int) -> dict[str, float]:
        if self.decoder is not None or len(self.va) == 0:
            return {}
        pred = predict(self.odo, self.sw, self.pairs[self.va], self.mean, self.scale)
        true = self.true[self.va]
        err = np.hypot(*(pred[:, :2] - true[:, :2]).T)
        return {"trans_err_m": float(err.mean()), "heading_err_deg": float(np.abs(pred[:, 2] - true[:, 2]).mean())}

    def state(self) -> dict[str, Any]:
        return {}

    def save_run(self, files: RunFiles, state: dict[str, Any], history: list[dict[str, float]], is_best: bool) -> None:
        ck = {"format": ODOMETRY_FORMAT, "frame": ODOMETRY_FRAME, "spec": self.meta["spec"],
              "shape": self.meta["shape"], "mean": self.mean.tolist(), "scale": self.scale.tolist(),
              "state": {k: v.detach().cpu() for k, v in self.net.state_dict().items()},
              "meta": {**self.meta, "history": history}}
        save_torch(files.last, {**ck, "train_state": state})
        if is_best:
            save_torch(files.best, ck)
        write_json(files.config, self.meta)


class _MaxNormAdam(torch.optim.Adam):
    """Adam followed by the max-norm constraint on the fully connected weights after every step."""

    def __init__(self, net: OdometryNet, *a: Any, **kw: Any) -> None:
        super().__init__(*a, **kw)
        self._net = net

    def step(self, closure: Any = None) -> Any:  # type: ignore[override]
        out = super().step(closure)
        self._net.apply_max_norm()
        return out


def predict(net: OdometryNet, sw: Sweeps, pairs: np.ndarray, mean: np.ndarray, scale: np.ndarray,
            batch: int = 128, calibration: np.ndarray | None = None, runner: Any = None) -> np.ndarray:
    """``[P, 3]`` dx, dy (m), dheading (deg) for ``pairs`` of rows of ``sw``; ``calibration`` (dx, dy
    factors, :func:`calibrate`) multiplies the translation; ``runner``: the module that runs ``net``
    (:meth:`OdometryModel.runner`), else ``net`` itself."""
    net.eval()
    out = []
    shifts = azimuth_shifts(sw, pairs) if net.align and len(pairs) else None
    with torch.inference_mode():
        for i in range(0, len(pairs), batch):
            k = None if shifts is None else shifts[i:i + batch]
            out.append((runner or net)(pair_batch(sw, pairs[i:i + batch], net.difference, k)).float().numpy())
    net.train()
    if not out:
        return np.zeros((0, 3))
    mot = np.concatenate(out) * scale + mean
    if calibration is not None:
        mot[:, :2] *= np.asarray(calibration)[:2]
    if shifts is not None:
        mot[:, 2] += shifts * 360.0 / sw.images.shape[-1]
    return mot


def predict_both_ways(net: OdometryNet, sw: Sweeps, pairs: np.ndarray, mean: np.ndarray, scale: np.ndarray,
                      runner: Any = None) -> np.ndarray:
    """``[P, 3]`` the mean of each pair's estimate a -> b and of b -> a inverted (uncalibrated; a
    network trained on reversed pairs), in one pass of :func:`predict` over both."""
    est = predict(net, sw, np.concatenate([pairs, pairs[:, ::-1]]), mean, scale, runner=runner)
    return 0.5 * (est[:len(pairs)] + inverse(est[len(pairs):]))


def train_odometry(sequences: str | Path, out: str | Path, spec: OdometrySpec = OdometrySpec(),
                   optim: OptimConfig = OptimConfig(epochs=20, lr=1e-3, batch=32, optimizer="adam", step=7, gamma=0.3),
                   val_sequences: str | Path | None = None, resume: bool = False, overwrite: bool = False) -> Path:
    """Train the odometry CNN on the pairs of a sequence manifest (validation: ``val_sequences``, else
    the pairs of whole held-out drives, :func:`held_out_pairs`); writes ``out`` and the run's files like
    ``placerec train``."""
    from placerec.core.outputs import ODOMETRY_MODEL, check_checkpoint_out

    out = Path(out)
    check_checkpoint_out(out, [sequences, val_sequences, *sample_folders(sequences), *sample_folders(val_sequences)],
                         ODOMETRY_MODEL, resume, overwrite)
    sw, pairs, y, tr, va = _training_pairs(sequences, val_sequences, spec)
    shape = [int(sw.images.shape[1]), int(sw.images.shape[2])]
    torch.manual_seed(optim.seed)
    net = OdometryNet(spec, *shape)
    meta = {"spec": {**asdict(spec), "conv": list(spec.conv), "fc": list(spec.fc), "gaps": list(spec.gaps)},
            "shape": shape, "data": str(Path(sequences).resolve()), "pairs": int(len(tr)), "val_pairs": int(len(va)),
            "optim": asdict(optim)}
    files = RunFiles(best=out, last=out.with_suffix(".last.pt"))
    if spec.autoencoder_epochs and not resume:
        ae = OdometryTask(net, sw, pairs, y, tr, va, optim, meta, autoencoder=True)
        ae_files = RunFiles(best=out.with_suffix(".ae.pt"), last=out.with_suffix(".ae.pt"))
        fit(ae, OptimConfig(**{**asdict(optim), "epochs": spec.autoencoder_epochs}), ae_files, None)
    task = OdometryTask(net, sw, pairs, y, tr, va, optim, meta)
    state = _resume(files, meta, shape, optim) if resume else None
    log.info("lidar odometry: %d training pairs, %d validation pairs, range images %d x %d", len(tr), len(va), *shape)
    history = fit(task, optim, files, state)
    if state is not None and len(history) == len(state["history"]):  # --resume of a finished run
        return out  # nothing trained: the model, its calibration and config stay as they are
    if spec.calibrate and len(va):
        calibrate(out, sw, pairs[va], y[va])
    ck = load_torch(out, ODOMETRY_FORMAT, "LiDAR odometry model")  # the model kept (by this run): epoch, factors
    hist = ck["meta"].get("history") or [{}]
    kept = {"epoch": hist[-1].get("epoch"), "val_trans_err_m": hist[-1].get("val_trans_err_m")}
    write_json(files.config, {**meta, **kept, **{k: ck[k] for k in ("calibration", "calibration_both") if k in ck}})
    return out


def _training_pairs(sequences: str | Path, val_sequences: str | Path | None, spec: OdometrySpec
                    ) -> tuple[Sweeps, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(sweeps, pairs, motions, training pair ids, validation pair ids): the validation pairs are
    ``val_sequences``' consecutive ones, else those of whole held-out drives (:func:`held_out_pairs`)."""
    sw = read_sweeps(sequences, need_pose=True)
    pairs, y = make_pairs(sw, spec.gaps, spec.reverse)
    if val_sequences is not None:
        vs = read_sweeps(val_sequences, need_pose=True)
        if vs.images.shape[1:] != sw.images.shape[1:]:
            raise PlacerecError(f"{vs.manifest.source}: range images {vs.images.shape[1:]}, the training sweeps' "
                                f"{sw.images.shape[1:]}; validate on sweeps of the training sweeps' size")
        vp, vy = make_pairs(vs, (1,), False)
        off = len(sw.images)
        sw = Sweeps(sw.manifest, np.concatenate([sw.images, vs.images]), np.concatenate([sw.ranges, vs.ranges]),
                    np.concatenate([sw.pose, vs.pose]), np.concatenate([sw.sequence, vs.sequence]),  # type: ignore[list-item]
                    np.concatenate([sw.kidnap, vs.kidnap]))
        tr = np.arange(len(pairs))
        va = np.arange(len(vp)) + len(pairs)
        pairs, y = np.concatenate([pairs, vp + off]), np.concatenate([y, vy])
    else:
        tr, va = held_out_pairs(sw, pairs)
    return sw, pairs, y, tr, va


VAL_SHARE = 0.1  # of the drives (or of one drive's sweeps) that validate when no --val is given


def held_out_pairs(sw: Sweeps, pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(training pair ids, validation pair ids) that share no sweep: the pairs of the last
    :data:`VAL_SHARE` of the drives by name (at least one) validate; a single drive is cut at 90% of its
    sweeps and the pairs across the cut are dropped. Refused in one line when either side has no pair.
    (Before issue #44 the last 10% of the pairs validated: the end of one drive, sharing its sweeps with
    the training pairs beside it, on which ``calibrate`` was fitted.)"""
    seq = np.asarray(sw.sequence)
    order = sorted({str(q) for q in seq.tolist()}, key=natural_key)  # drives by name, seq2 before seq10
    if len(order) > 1:
        held = order[len(order) - max(1, round(VAL_SHARE * len(order))):]
        val_sweep = np.isin(seq.astype(str), held)
        what = f"{len(held)} of {len(order)} drives ({', '.join(map(str, held))})"
    else:
        val_sweep = np.arange(len(seq)) >= int((1 - VAL_SHARE) * len(seq))
        what = f"the last {int(val_sweep.sum())} of the one drive's {len(seq)} sweeps"
    a, b = val_sweep[pairs[:, 0]], val_sweep[pairs[:, 1]]
    tr, va = np.flatnonzero(~a & ~b), np.flatnonzero(a & b)
    if not len(tr) or not len(va):
        raise PlacerecError(f"{sw.manifest.source}: holding out {what} for validation leaves "
                            f"{len(tr)} training and {len(va)} validation pairs; record more or longer drives, "
                            "or pass --val VALIDATION_SEQUENCES")
    return tr, va


def _resume(files: RunFiles, meta: dict[str, Any], shape: list[int], optim: OptimConfig) -> dict[str, Any]:
    """The train state of the odometry run in ``files.last`` (:func:`placerec.training.trainer.resumed_state`)."""
    def read(path: Path) -> dict[str, Any]:
        last = load_torch(path, ODOMETRY_FORMAT, "LiDAR odometry run", unreadable="drop --resume and start afresh "
                          "with --overwrite")
        if last.get("frame") != ODOMETRY_FRAME:
            raise PlacerecError(f"--resume: {path} {OLD_FRAME} (drop --resume, add --overwrite)")
        return last

    def changes(last: dict[str, Any]) -> list[str]:
        # a run from before turn_weight trained with 1
        return settings_diff({"turn_weight": 1.0, **last["spec"], "range images": list(last["shape"])},
                             {**meta["spec"], "range images": shape})

    def data(last: dict[str, Any]) -> str | None:
        prev = last.get("meta") or {}
        if (prev.get("data"), prev.get("pairs")) == (meta["data"], meta["pairs"]):
            return None
        return f"{prev.get('data')} ({prev.get('pairs')} pairs), not on {meta['data']} ({meta['pairs']})"

    return resumed_state(files.last, read, changes, data, best=files.best, optim=optim)


def calibrate(model_path: Path, sw: Sweeps, pairs: np.ndarray, true: np.ndarray) -> tuple[float, float]:
    """Fit, on held-out pairs, the factor per translation component (least squares through the
    origin) that undoes the shrinkage of a squared-loss regression where the sweeps hide the step (a
    corridor hides the forward motion: measured 25% short on the benchmark's aisle), and store it in
    the model (``calibration``), which :class:`OdometryModel` applies. A network trained on reversed
    pairs also gets the factors of its estimate both ways (``calibration_both``, fitted on that mean,
    which shrinks less: on the benchmark's drives x1.29 / x1.05 against x0.53 / x1.04 one way, and
    2.05 instead of 2.18 cm on the held-out drives), used when it runs both ways."""
    from placerec.core.io import load_torch

    m = OdometryModel(model_path, symmetric=False)
    pred = predict(m.net, sw, pairs, m.mean, m.scale)
    fac = _factors(pred, true)
    ck = load_torch(model_path, ODOMETRY_FORMAT, "odometry model", "", "", "")
    ck["calibration"] = fac
    if m.spec.reverse:
        ck["calibration_both"] = _factors(predict_both_ways(m.net, sw, pairs, m.mean, m.scale), true,
                                          "both ways")
    save_torch(model_path, ck)
    both = ck.get("calibration_both")
    log.info("calibration on %d held-out pairs: dx x%.3f, dy x%.3f%s", len(pairs), *fac,
             f"; both ways x{both[0]:.3f}, x{both[1]:.3f}" if both else "")
    return fac[0], fac[1]


def _factors(pred: np.ndarray, true: np.ndarray, what: str = "one way") -> list[float]:
    """Per translation component, the least-squares factor through the origin (clipped to 0.1-10);
    ``what``: which estimate, for the warning."""
    fac = []
    for k, name in enumerate(("dx", "dy")):
        den = float(pred[:, k] @ pred[:, k])
        f = float(np.clip(pred[:, k] @ true[:, k] / den, 0.1, 10.0)) if den > 1e-12 else 1.0
        if f in (0.1, 10.0):
            log.warning("calibration (%s): the %s factor is at its limit (x%g): the network's %s barely follows "
                        "the true one on the validation pairs; train longer, or --no-calibrate", what, name, f, name)
        fac.append(f)
    return fac


# --------------------------------------------------------------------------- running

class OdometryModel:
    def __init__(self, path: str | Path, symmetric: bool = True, fp32: bool = False) -> None:
        from placerec.core.io import load_torch

        ck = load_torch(path, ODOMETRY_FORMAT, "odometry model", "", "train it again with placerec odometry train",
                        " (placerec odometry train writes one)")
        if ck.get("frame") != ODOMETRY_FRAME:
            raise PlacerecError(f"{path} {OLD_FRAME}")
        # models written before the difference channel, the alignment and the calibration had none of them
        sp = {"difference": False, "align": False, "calibrate": False, **ck["spec"]}
        self.spec = OdometrySpec(**{**sp, "conv": tuple(sp["conv"]), "fc": tuple(sp["fc"]), "gaps": tuple(sp["gaps"])})
        self.shape = tuple(ck["shape"])
        self.net = OdometryNet(self.spec, *self.shape)
        self.net.load_state_dict(ck["state"])
        self.net.eval()
        self.mean, self.scale = np.array(ck["mean"]), np.array(ck["scale"])
        self.calibration = np.r_[ck.get("calibration", [1.0, 1.0]), 1.0]  # dx, dy factors; the turn as is
        self.calibration_both = np.r_[ck.get("calibration_both", self.calibration[:2]), 1.0]  # of the mean both ways
        # both ways: the mean of the estimate a -> b and the inverse of b -> a, for a network trained on
        # reversed pairs (RESULTS section 6: 2.61 -> 2.05 cm on the benchmark's held-out drives)
        self.symmetric = bool(symmetric) and self.spec.reverse
        self.fp32 = fp32  # the runner never uses bf16

    def consecutive(self, sw: Sweeps) -> tuple[np.ndarray, np.ndarray, float]:
        """``(pairs, motions [P, 3], ms per estimate at batch 1)`` for every consecutive pair of a sequence."""
        if tuple(sw.images.shape[1:]) != self.shape:
            raise PlacerecError(f"{sw.manifest.source}: range images {sw.images.shape[1:]}, the model was trained on "
                                f"{self.shape}")
        pairs = consecutive_pairs(sw)
        run = self.runner(sw, pairs)
        if self.symmetric:  # calibrated as a mean (calibrate)
            motion = predict_both_ways(self.net, sw, pairs, self.mean, self.scale, run) * self.calibration_both
        else:
            motion = predict(self.net, sw, pairs, self.mean, self.scale, calibration=self.calibration, runner=run)
        ts = []
        with torch.inference_mode():
            self.net.eval()
            for k in range(min(60, len(pairs))):
                t = time.perf_counter()  # the alignment (an FFT per pair) counts; symmetric: both ways, one batch
                one = self._ways(pairs[k:k + 1])
                shift = azimuth_shifts(sw, one) if self.net.align else None
                x = pair_batch(sw, one, self.net.difference, shift)
                run(x)
                ts.append(time.perf_counter() - t)
        return pairs, motion, 1000 * float(np.median(ts[5:] or ts)) if ts else float("nan")

    def _ways(self, pairs: np.ndarray) -> np.ndarray:
        """The pairs the network sees for ``pairs``: they and, both ways, they reversed after them."""
        return np.concatenate([pairs, pairs[:, ::-1]]) if self.symmetric else pairs

    def runner(self, sw: Sweeps, pairs: np.ndarray) -> Any:
        """The module that runs the network here, chosen by measurement on this machine among the
        eager network, its TorchScript trace frozen and optimised for inference (batch norm folded
        into the convolutions, oneDNN weight layouts) and, unless ``fp32``, its trace under bf16
        autocast (the first fully connected layer's 5.9M weights are a 24 MB read per call in
        float32; measured 2.7-3.6 against 4.6-6.9 ms eager both ways on the 2-core AMD EPYC of
        2026-12-20, and 2.00 against 2.03 cm on the benchmark's held-out drives). A candidate counts
        only if it gives the eager network's motions on a few of ``pairs``, to 1e-4 of the target
        scale (bf16: 1e-2, here 3 mm and 0.07 degree, against a mean error of 2 cm). Any failure to
        trace keeps the eager network. Every module returned gives float32."""
        if len(pairs) == 0:
            return self.net
        few = self._ways(pairs[np.linspace(0, len(pairs) - 1, min(4, len(pairs))).astype(int)])
        x = pair_batch(sw, few, self.net.difference, azimuth_shifts(sw, few) if self.net.align else None)
        one = x[:2 if self.symmetric else 1]  # what a single estimate runs
        cands = self.candidates(one, x)
        return cands[fastest(cands, one)] if len(cands) > 1 else self.net

    def candidates(self, one: torch.Tensor, check: torch.Tensor) -> dict[str, Any]:
        """The modules :meth:`runner` chooses from, traced on the input ``one``: the eager network
        and every trace whose outputs on ``check`` agree with it (see :meth:`runner`)."""
        import warnings

        self.net.eval()
        cands: dict[str, Any] = {"eager network": self.net}
        tol = {"optimised trace": 1e-4, "bf16 trace": 1e-2}  # of the target scale (self.scale)
        with warnings.catch_warnings(), torch.inference_mode():
            warnings.simplefilter("ignore")  # torch.jit's deprecation notice (torch is pinned)
            ref = self.net(check)
            for name in ([] if self.fp32 else ["bf16 trace"]) + ["optimised trace"]:
                try:
                    if name == "bf16 trace":
                        with torch.autocast("cpu", dtype=torch.bfloat16):
                            mod: Any = _Float(torch.jit.freeze(torch.jit.trace(self.net, one).eval()))
                    else:
                        mod = torch.jit.optimize_for_inference(torch.jit.trace(self.net, one))
                    diff = (mod(check) - ref).abs().amax(0).numpy()
                except Exception as e:  # noqa: BLE001 - any tracing failure: the eager network is always right
                    log.info("odometry CNN: no %s (%s)", name, type(e).__name__)
                    continue
                if (diff <= tol[name]).all():
                    cands[name] = mod
                else:
                    log.info("odometry CNN: no %s (its outputs differ from the eager network's by up to %.3g m, "
                             "%.3g deg)", name, float((diff * self.scale)[:2].max()), float(diff[2] * self.scale[2]))
        return cands


def fastest(cands: dict[str, Any], x: torch.Tensor, rounds: int = 12, warm: int = 4,
            clock: Callable[[], float] = time.perf_counter) -> str:
    """The name of the candidate module with the least median time on ``x``: timed in interleaved
    rounds, so that a slow moment of the machine hits every candidate, after ``warm`` rounds
    (TorchScript specialises a trace on its first calls); ``clock`` in seconds."""
    ts: dict[str, list[float]] = {n: [] for n in cands}
    with torch.inference_mode():
        for r in range(warm + rounds):
            for n, f in cands.items():
                t = clock()
                f(x)
                if r >= warm:
                    ts[n].append(clock() - t)
    ms = {n: 1000 * float(np.median(v)) for n, v in ts.items()}
    use = min(ms, key=ms.__getitem__)
    log.info("odometry CNN: %s (%s per estimate)", use, ", ".join(f"{n} {v:.2f} ms" for n, v in ms.items()))
    return use


class _Float(nn.Module):
    """A module whose float32 output is ``inner``'s cast (a bf16 trace's)."""

    def __init__(self, inner: Any) -> None:
        super().__init__()
        self.inner = inner

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.inner(x).float()


def points_3d(r: np.ndarray) -> np.ndarray:
    """``[P, 3]`` x (forward), y (left), z (up) in metres (float64) of a range image's returns (range > 0),
    every channel: the 3-D sweep KISS-ICP takes (:mod:`placerec.odometry.kiss`)."""
    el, az = ray_angles(*r.shape)
    e, a = np.meshgrid(el, az, indexing="ij")
    ok = r > 0
    rr, e, a = r[ok].astype(np.float64), e[ok], a[ok]
    return np.stack([rr * np.cos(e) * np.cos(a), rr * np.cos(e) * np.sin(a), rr * np.sin(e)], 1)


def horizontal_points(r: np.ndarray, channels: tuple[int, ...] | None = None) -> np.ndarray:
    """``[P, 2]`` x, y of the returns of the near-horizontal channels (default: those within 3 degrees
    of level, VLP-16's 6-9; at least the two middle ones)."""
    el, az = ray_angles(*r.shape)
    if channels is None:
        level = np.flatnonzero(np.abs(el) <= np.deg2rad(3.01))
        mid = len(el) // 2
        channels = tuple(int(c) for c in level) if len(level) else tuple(range(max(mid - 1, 0), mid + 1))
    out = []
    for c in channels:
        ok = r[c] > 0
        rr = r[c][ok] * np.cos(el[c])
        out.append(np.stack([rr * np.cos(az[ok]), rr * np.sin(az[ok])], 1))
    return np.concatenate(out)


def icp_2d(src: np.ndarray, dst: np.ndarray, iters: int = 30, trim: float = 0.8, tol: float = 1e-3,
           metric: str = "line", init: tuple[float, float, float] | None = None) -> tuple[float, float, float]:
    """ICP in the plane: the motion (dx, dy, dheading deg) that maps ``src`` (the later scan, in its own
    frame) onto ``dst`` (the earlier scan): ``R(dh) src + t ~ dst``, i.e. the later pose in the
    earlier's frame. It starts from ``init`` (:func:`run_odometry`: the previous step, constant
    velocity), keeps the ``trim`` share of closest correspondences in each iteration and stops when
    the step moves the points by less than ``tol`` metres.

    ``metric``: ``line`` (default; point-to-line, Chen and Medioni 1991 / Censi's PL-ICP family: the
    distance along the target's local normal, from its neighbours in scan order, minimised by one
    linearised 3x3 least-squares step per iteration) or ``point`` (point-to-point, Besl and McKay 1992,
    closed-form SVD step). ``dst`` must be in scan order for ``line`` (its normals come from each
    point's neighbours in the array). Measured on the benchmark's 498 held-out pairs (2-core Xeon):
    point-to-point from rest 0.73 cm mean error, 20.8 ms (along an aisle it crawls: the walls slide
    along themselves, all 30 iterations run); point-to-line from the previous step, tol 1 mm (the
    default of :func:`run_odometry`): 0.21 cm, 2.7 ms. Point-to-point from the previous step was
    faster too but sent some pairs after a turn into a wrong minimum (39 deg off); point-to-line did
    not (max 0.8 cm, 0.2 deg)."""

    from scipy.spatial import cKDTree

    if metric not in ("line", "point"):
        raise OptionError(f"ICP metric must be line or point, got {metric!r}")
    tree = cKDTree(dst)
    normals = _normals(dst) if metric == "line" else None
    R, t = np.eye(2), np.zeros(2)
    if init is not None:
        c0, s0 = math.cos(math.radians(init[2])), math.sin(math.radians(init[2]))
        R, t = np.array([[c0, -s0], [s0, c0]]), np.array(init[:2], np.float64)
    k = max(3, int(trim * len(src)))
    for _ in range(iters):
        moved = src @ R.T + t
        d, j = tree.query(moved)
        keep = np.argpartition(d, k - 1)[:k] if k < len(d) else np.arange(len(d))
        a, b = moved[keep], dst[j[keep]]
        if normals is not None:
            n = normals[j[keep]]
            # r_i = n.(a_i + th * perp(a_i) + dt - b_i), perp(x, y) = (-y, x): least squares in (dt, th)
            jac = np.stack([n[:, 0], n[:, 1], n[:, 1] * a[:, 0] - n[:, 0] * a[:, 1]], 1)
            res = ((a - b) * n).sum(1)
            step = np.linalg.solve(jac.T @ jac + 1e-9 * np.eye(3), -jac.T @ res)
            c, s_ = math.cos(step[2]), math.sin(step[2])
            dR = np.array([[c, -s_], [s_, c]])
            dt = step[:2]
        else:
            ca, cb = a.mean(0), b.mean(0)
            u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
            dR = (u @ vt).T
            if np.linalg.det(dR) < 0:
                vt[-1] *= -1
                dR = (u @ vt).T
            dt = cb - dR @ ca
        R, t = dR @ R, dR @ t + dt
        if np.abs(a @ (dR - np.eye(2)).T + dt).max() < tol:  # the farthest point's move
            break
    return float(t[0]), float(t[1]), math.degrees(math.atan2(R[1, 0], R[0, 0]))


def _normals(pts: np.ndarray) -> np.ndarray:
    """``[P, 2]`` unit normals of a scan whose points are in scan order (:func:`horizontal_points`: by
    azimuth within each channel): perpendicular to the line through each point's two neighbours in
    that order (the usual 2-D scan normal; at a channel's ends and at range jumps it is wrong, and
    those correspondences are among the ones trimming drops)."""
    if len(pts) < 3:
        return np.tile([1.0, 0.0], (len(pts), 1))
    d = np.empty_like(pts)
    d[1:-1] = pts[2:] - pts[:-2]
    d[0], d[-1] = pts[1] - pts[0], pts[-1] - pts[-2]
    n = np.stack([-d[:, 1], d[:, 0]], 1)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def plausible_step(m: tuple[float, float, float], max_m: float = 1.0, max_deg: float = 45.0) -> bool:
    """Is ``m`` a motion a robot makes between two sweeps, so a start for the next ICP (not a kidnap)?"""
    return math.hypot(m[0], m[1]) <= max_m and abs(m[2]) <= max_deg


METHODS = ("cnn", "icp", "kiss-icp")


def run_odometry(model_path: str | Path | None, sequences: str | Path, out: str | Path | None = None,
                 methods: Sequence[str] | None = None, symmetric: bool = True, fp32: bool = False,
                 overwrite: bool = False, tum: str | Path | None = None,
                 rerun: ViewerTarget | None = None) -> dict[str, Any]:
    """Estimate the motion of every consecutive pair with each of ``methods`` (:data:`METHODS`; default
    the CNN of ``model_path``, else ICP), integrate the trajectory, compare with ground truth where the
    manifest has it (per pair, and evo's APE and RPE: :func:`_score`), and with ``out`` write a copy of
    the manifest whose odometry is the first method's (:func:`_write_odometry`), which ``placerec
    track`` takes as its motion model; with ``tum`` its trajectory (and the truth) as TUM files; with
    ``rerun`` a recording of the sweeps and every method's path (:func:`_record`).
    ``symmetric``: the CNN estimates each pair both ways (:class:`OdometryModel`); ``fp32``: never in
    bf16 (:meth:`OdometryModel.runner`); ``overwrite``: replace an existing ``out`` table or TUM file
    (never an input of the run, nor a file placerec did not write)."""
    from placerec.core.outputs import check_table_out
    from placerec.evaluation.trajectory import check_tum_out

    methods = _methods(methods, model_path)
    # every output is checked before a sweep is read: a refusal costs nothing
    man = read_manifest(sequences, images=False, can_skip=False, keys=("path", "lidar"))
    base = Path(man.source).parent
    inputs = [sequences, model_path, *[base / str(r["lidar"]) for r in man.rows if r.get("lidar")], *man.files,
              *sample_folders(sequences)]
    if out is not None:
        check_table_out(out, inputs, overwrite, own=("x_odom", "lidar_dx"))
    names = sorted({str(r.get("sequence", "") or "0") for r in man.rows})  # read_sweeps' order
    truth = {"x", "y", "heading"} <= set(man.columns)
    tum_out = check_tum_out(tum, names, truth, [*inputs, out], overwrite) if tum is not None else None
    if rerun is not None:
        rerun.claim([*inputs, out, tum], overwrite)
    sw = read_sweeps(sequences)
    if len(consecutive_pairs(sw)) == 0:
        raise PlacerecError(f"{sw.manifest.source}: no two consecutive sweeps of one sequence; odometry needs at "
                            "least 2 rows with the same 'sequence'")
    est = {name: _estimate(name, sw, model_path, symmetric, fp32) for name in methods}
    report: dict[str, Any] = {"sequences": str(Path(sequences).resolve()), "pairs": len(consecutive_pairs(sw)),
                              "methods": {name: _score(sw, *e) for name, e in est.items()}}
    with open_viewer(rerun, f"placerec odometry run {sequences}") as viewer:
        if viewer is not None:
            _record(viewer, sw, est)
    if rerun is not None and rerun.file is not None:
        report["rerun"] = str(rerun.file)
    pairs, mot, _ = est[methods[0]]
    if out is not None:
        _write_odometry(sw, pairs, mot, Path(out))
        report["written"] = {"file": str(out), "method": methods[0]}
    if tum_out is not None:
        from placerec.evaluation.trajectory import write_trajectories

        written = write_trajectories(tum_out, _trajectories(sw, _scored_poses(sw, pairs, mot), methods[0]))
        report["tum"] = {"files": [str(f) for f in written], "method": methods[0]}
    return report


def _methods(methods: Sequence[str] | None, model_path: str | Path | None) -> tuple[str, ...]:
    chosen = tuple(dict.fromkeys(methods)) if methods else (("cnn",) if model_path is not None else ("icp",))
    bad = [m for m in chosen if m not in METHODS]
    if bad:
        raise OptionError(f"--method {','.join(bad)}: not an odometry method; choose from {', '.join(METHODS)}")
    if "cnn" in chosen and model_path is None:
        raise OptionError("--method cnn needs --model (a model from placerec odometry train)")
    if "cnn" not in chosen and model_path is not None:
        raise OptionError("--model is the CNN's; add cnn to --method (e.g. --method cnn,icp) or drop --model")
    return chosen


def _estimate(name: str, sw: Sweeps, model_path: str | Path | None, symmetric: bool, fp32: bool
              ) -> tuple[np.ndarray, np.ndarray, float]:
    """``(pairs, motions [P, 3], median ms per estimate)`` of one method."""
    if name == "cnn":
        assert model_path is not None
        return OdometryModel(model_path, symmetric, fp32).consecutive(sw)
    pairs = consecutive_pairs(sw)
    if name == "kiss-icp":
        from placerec.odometry.kiss import kiss_icp_motions

        mot, ms = kiss_icp_motions([points_3d(r) for r in sw.ranges], sw.sequence, sw.kidnap, pairs)
        return pairs, mot, ms
    pts = [horizontal_points(r) for r in sw.ranges]
    for i in sorted({int(k) for k in pairs.ravel()}):
        if len(pts[i]) < 10:
            raise PlacerecError(f"{sw.manifest.where(i)}: {len(pts[i])} returns in the sweep's near-horizontal "
                                "channels; ICP needs at least 10 (an empty or broken sweep? fix or drop the row)")
    ts: list[float] = []
    est: list[tuple[float, float, float]] = []
    for n, (a, b) in enumerate(pairs):
        t = time.perf_counter()
        prev = est[-1] if n and pairs[n - 1][1] == a and plausible_step(est[-1]) else None
        est.append(icp_2d(pts[b], pts[a], init=prev))  # constant velocity: the last step as the start
        ts.append(time.perf_counter() - t)
    return pairs, np.array(est).reshape(-1, 3), 1000 * float(np.median(ts)) if ts else float("nan")


def _score(sw: Sweeps, pairs: np.ndarray, mot: np.ndarray, ms: float) -> dict[str, Any]:
    """Per consecutive pair (no kidnap): translation error (mean, max, relative to the step) and
    heading error; over each stretch between kidnaps, integrated from its true first pose: evo's APE
    and RPE over :data:`~placerec.evaluation.trajectory.DRIFT_DELTA_M` (``evo``), whose translation
    mean per metre is ``drift_per_m``."""
    from placerec.evaluation.trajectory import DRIFT_DELTA_M, drift, pooled

    r: dict[str, Any] = {"ms_per_estimate": ms}
    if sw.pose is None or not len(pairs):
        return r
    true = np.array([relative_motion(*sw.pose[a], *sw.pose[b]) for a, b in pairs])
    keep = ~sw.kidnap[pairs[:, 1]]  # a kidnap is no motion the sensor could see
    e = np.hypot(*(mot[keep, :2] - true[keep, :2]).T)
    step = np.hypot(*true[keep, :2].T)
    he = np.abs((mot[keep, 2] - true[keep, 2] + 180) % 360 - 180)
    ev = pooled(_segments(sw, pairs, mot), DRIFT_DELTA_M)
    r.update({"scored_pairs": int(keep.sum()), "trans_err_mean_m": float(e.mean()), "trans_err_max_m": float(e.max()),
              "trans_err_relative": float(e.sum() / max(step.sum(), 1e-9)), "mean_step_m": float(step.mean()),
              "heading_err_mean_deg": float(he.mean()), "heading_err_max_deg": float(he.max()),
              "drift_per_m": drift(ev), "evo": ev})
    return r


def _times(sw: Sweeps) -> np.ndarray:
    """Seconds of each sweep: its ``timestamp``, else its row number within the sequence (1 per second)."""
    return row_times(sw.manifest, 1.0)


def _stretches(sw: Sweeps) -> list[np.ndarray]:
    """Row indices of each stretch of a drive between kidnaps (a kidnap row starts a new one)."""
    cuts = [0] + [i for i in range(1, len(sw.sequence)) if sw.sequence[i] != sw.sequence[i - 1] or sw.kidnap[i]]
    return [np.arange(lo, hi) for lo, hi in zip(cuts, [*cuts[1:], len(sw.sequence)])]


def _segments(sw: Sweeps, pairs: np.ndarray, mot: np.ndarray) -> list[tuple[Trajectory, Trajectory]]:
    """(truth, estimate) of each stretch of a drive between kidnaps (:func:`_scored_poses`)."""
    assert sw.pose is not None
    t, est = _times(sw), _scored_poses(sw, pairs, mot)
    return [(Trajectory(str(sw.sequence[g[0]]), t[g], sw.pose[g, :2], sw.pose[g, 2]),
             Trajectory(str(sw.sequence[g[0]]), t[g], est[g, :2], est[g, 2])) for g in _stretches(sw) if len(g) > 1]


def _record(viewer: Viewer, sw: Sweeps, est: dict[str, tuple[np.ndarray, np.ndarray, float]]) -> None:
    """The sweeps (``lidar/sweep``), each method's integrated path (``map/odometry/METHOD/SEQ``) and
    pose (``map/odometry/METHOD/pose``), and the truth (``map/truth``, ``map/trajectory/truth/SEQ``)."""
    t = _times(sw)
    poses = {name: _integrate(sw, pairs, mot) for name, (pairs, mot, _) in est.items()}
    colors = {"cnn": [230, 80, 40], "icp": [0, 120, 255], "kiss-icp": [200, 60, 200]}
    for i in range(len(sw.sequence)):
        viewer.at(i, t[i])
        viewer.sweep(points_3d(sw.ranges[i]))
        seq = str(sw.sequence[i])
        for name, p in poses.items():
            viewer.pose(f"map/odometry/{name}/pose", p[i], colors.get(name, [120, 120, 120]))
            viewer.path(f"map/odometry/{name}/{seq}", (float(p[i, 0]), float(p[i, 1])), colors.get(name, [120] * 3))
        if sw.pose is not None:
            viewer.truth((float(sw.pose[i, 0]), float(sw.pose[i, 1])), seq)


def _scored_poses(sw: Sweeps, pairs: np.ndarray, mot: np.ndarray) -> np.ndarray:
    """The poses evo scores (:func:`_segments`): each stretch between kidnaps integrated from its true
    first pose where the truth is known (a TUM file then gives evo_ape the figure placerec reports),
    else :func:`_integrate`'s."""
    if sw.pose is None:
        return _integrate(sw, pairs, mot)
    poses = np.array(sw.pose, np.float64)
    for g in _stretches(sw):
        poses[g] = _integrate_from(sw.pose[g[0]], mot, pairs, g)
    return poses


def _trajectories(sw: Sweeps, poses: np.ndarray, method: str) -> dict[tuple[str, str], Trajectory]:
    """Each sequence's integrated trajectory (``poses``) and, where known, its truth, for TUM files."""
    t = _times(sw)
    out: dict[tuple[str, str], Trajectory] = {}
    for name in dict.fromkeys(sw.sequence.tolist()):
        g = sw.sequence == name
        out[(str(name), "estimate")] = Trajectory(f"{name} ({method})", t[g], poses[g, :2], poses[g, 2])
        if sw.pose is not None:
            out[(str(name), "truth")] = Trajectory(str(name), t[g], sw.pose[g, :2], sw.pose[g, 2])
    return out


def _integrate(sw: Sweeps, pairs: np.ndarray, mot: np.ndarray) -> np.ndarray:
    """Poses from the motions, each sequence from its first ground-truth pose (else the origin)."""
    n = len(sw.sequence)
    poses = np.zeros((n, 3))
    step = {int(b): (int(a), mot[k]) for k, (a, b) in enumerate(pairs)}
    for i in range(n):
        if i in step:
            a, m = step[i]
            poses[i] = compose(*poses[a], *m)
        else:
            poses[i] = sw.pose[i] if sw.pose is not None else 0.0
    return poses


def _integrate_from(p0: np.ndarray, mot: np.ndarray, pairs: np.ndarray, seg: np.ndarray) -> np.ndarray:
    by_end = {int(b): k for k, (a, b) in enumerate(pairs)}
    out = [np.array(p0, float)]
    for i in seg[1:]:
        k = by_end.get(int(i))
        m = mot[k] if k is not None else np.zeros(3)
        out.append(np.array(compose(*out[-1], *m)))
    return np.array(out)


def _write_odometry(sw: Sweeps, pairs: np.ndarray, mot: np.ndarray, out: Path) -> None:
    """The manifest again (absolute paths) with the integrated LiDAR poses as the odometry pose columns
    ``x_odom,y_odom,heading_odom`` (what ``placerec track`` differences into robot-frame steps) and the
    per-pair motion in the sensor frame (x forward, y left: track's ``dx,dy``) as
    ``lidar_dx,lidar_dy,lidar_dheading``. Wheel odometry columns of the input are replaced."""
    poses = _integrate(sw, pairs, mot)
    by_end = {int(b): k for k, (a, b) in enumerate(pairs)}
    drop = {"dx", "dy", "dheading", "x_odom", "y_odom", "heading_odom"}
    cols = [c for c in sw.manifest.columns if c not in drop] + ["x_odom", "y_odom", "heading_odom", "lidar_dx",
                                                                "lidar_dy", "lidar_dheading"]
    rows: list[dict[str, object]] = []
    for i, r in enumerate(sw.manifest.rows):
        k = by_end.get(i)
        m = mot[k] if k is not None else np.zeros(3)
        row: dict[str, object] = {c: v for c, v in r.items() if c not in drop}
        if "path" in sw.manifest.columns:  # a LiDAR-only manifest may have none (read_sweeps)
            row["path"] = str(sw.manifest.files[i])
        if r.get("lidar"):
            row["lidar"] = str((Path(sw.manifest.source).parent / str(r["lidar"])).resolve())
        row.update({"x_odom": f"{poses[i, 0]:.4f}", "y_odom": f"{poses[i, 1]:.4f}",
                    "heading_odom": f"{poses[i, 2]:.3f}", "lidar_dx": f"{m[0]:.4f}", "lidar_dy": f"{m[1]:.4f}",
                    "lidar_dheading": f"{m[2]:.3f}"})
        rows.append(row)
    write_manifest(out, rows, cols)


def format_odometry_report(rep: dict[str, Any]) -> str:
    scored = {r["scored_pairs"] for r in rep["methods"].values() if "scored_pairs" in r}
    lines = [f"{rep['pairs']} consecutive pairs" + "".join(f" ({n} scored: a pair across a kidnap is left out)"
                                                          for n in scored if n != rep["pairs"])]
    for name, r in rep["methods"].items():
        if "trans_err_mean_m" in r:
            ev = r["evo"]
            ape = "n/a" if ev["ape_m"]["rmse"] is None else f"{ev['ape_m']['rmse']:.2f} m"
            drift = "n/a (drives shorter than that)" if r["drift_per_m"] != r["drift_per_m"] else \
                f"{100 * r['drift_per_m']:.1f}% of distance"
            lines.append(f"{name:8s} translation error mean {100 * r['trans_err_mean_m']:.2f} cm "
                         f"({100 * r['trans_err_relative']:.1f}% of {100 * r['mean_step_m']:.1f} cm steps), max "
                         f"{100 * r['trans_err_max_m']:.1f} cm; heading error mean {r['heading_err_mean_deg']:.2f} "
                         f"deg, max {r['heading_err_max_deg']:.1f}; {r['ms_per_estimate']:.2f} ms per estimate")
            lines.append(f"{'':8s} evo: APE rmse {ape}; RPE over {ev['rpe_delta_m']:g} m (drift) {drift}")
        else:
            lines.append(f"{name:8s} {r['ms_per_estimate']:.2f} ms per estimate (no ground truth to compare)")
    for f in [*rep.get("tum", {}).get("files", []), *([rep["rerun"]] if rep.get("rerun") else [])]:
        lines.append(f"wrote {f}")
    return "\n".join(lines)
