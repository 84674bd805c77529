"""The training loop shared by pretraining and the target tasks.

SGD with momentum and step decay (the seed's recipe), a progress bar per epoch, a CSV log
and a PNG plot rewritten every epoch, a checkpoint every epoch, and exact resume: data order
and augmentation are drawn from (seed, epoch), and the torch RNG state is stored with the
optimiser and scheduler, so an interrupted run continues as if it had never stopped.
"""

from __future__ import annotations

import csv
import io
import logging
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from placerec import progress
from placerec.errors import OptionError, PlacerecError
from placerec.io import write_text

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class OptimConfig:
    """Optimiser and schedule (defaults: the seed's SGD lr 0.01, x0.1 every 20 epochs).

    Attributes:
        epochs: total epochs.
        lr: initial learning rate.
        step: epochs between learning-rate decays.
        gamma: decay factor.
        momentum, weight_decay: SGD parameters.
        batch: images per step.
        seed: seed of initialisation, data order and augmentation.
        bf16: bf16 autocast on CPU for forward passes.
        optimizer: ``sgd`` (the seed's, with ``momentum``) or ``adam`` (torch Adam, L2
            ``weight_decay``; what the radial-patch pretext needs at a CPU budget).
    """

    epochs: int = 10
    lr: float = 0.01
    step: int = 20
    gamma: float = 0.1
    momentum: float = 0.9
    weight_decay: float = 1e-4
    batch: int = 16
    seed: int = 0
    bf16: bool = False
    optimizer: str = "sgd"

    def __post_init__(self) -> None:
        if self.optimizer not in ("sgd", "adam"):
            raise OptionError(f"--optimizer must be sgd or adam, got {self.optimizer!r}")
        if self.epochs < 1 or self.batch < 1 or self.step < 1:
            raise OptionError("--epochs, --batch and --step must be >= 1")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise OptionError(f"--lr must be a positive number, got {self.lr}")


StepFn = Callable[[Any], tuple[torch.Tensor, dict[str, float]]]


def make_optimizer(model: nn.Module, cfg: OptimConfig) -> tuple[torch.optim.Optimizer, Any]:
    params = [p for p in model.parameters() if p.requires_grad]
    opt: torch.optim.Optimizer
    if cfg.optimizer == "adam":
        opt = torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    else:
        opt = torch.optim.SGD(params, lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=cfg.step, gamma=cfg.gamma)
    return opt, sched


def train_state(model: nn.Module, opt: torch.optim.Optimizer, sched: Any, epoch: int,
                history: list[dict[str, float]], best: float | None) -> dict[str, Any]:
    return {"model": {k: v.detach().clone() for k, v in model.state_dict().items()},
            "optimizer": opt.state_dict(), "scheduler": sched.state_dict(), "epoch": epoch,
            "history": history, "best": best, "torch_rng": torch.get_rng_state()}


def fit(
    model: nn.Module,
    cfg: OptimConfig,
    batches: Callable[[int], Iterable[Any]],
    step: StepFn,
    n_batches: Callable[[int], int],
    save: Callable[[dict[str, Any], list[dict[str, float]], bool], None],
    validate: Callable[[int], dict[str, float]] | None = None,
    monitor: str | None = None,
    mode: str = "min",
    log_path: Path | None = None,
    plot: Callable[[list[dict[str, float]]], None] | None = None,
    resume_state: dict[str, Any] | None = None,
    desc: str = "train",
) -> list[dict[str, float]]:
    """Run the epochs.

    Args:
        batches: epoch -> iterable of batches (seeded by the epoch).
        step: batch -> (loss, metrics) with the model in train mode.
        save: called after every epoch with (train state, history, is_best).
        validate: epoch -> validation metrics (model in eval mode), optional.
        monitor: history key deciding the best epoch (``mode`` min or max).
        resume_state: a :func:`train_state` to continue from.
    Returns:
        The history: one dict per epoch (``epoch``, ``lr``, ``seconds``, train and val metrics).
    """
    opt, sched = make_optimizer(model, cfg)
    history: list[dict[str, float]] = []
    start = 0
    best: float | None = None
    if resume_state is not None:
        model.load_state_dict(resume_state["model"])
        opt.load_state_dict(resume_state["optimizer"])
        sched.load_state_dict(resume_state["scheduler"])
        history = list(resume_state["history"])
        best = resume_state.get("best")
        start = int(resume_state["epoch"]) + 1
        torch.set_rng_state(resume_state["torch_rng"])
        log.info("resuming after epoch %d of %d", start, cfg.epochs)
    else:
        torch.manual_seed(cfg.seed)
    for epoch in range(start, cfg.epochs):
        t0 = time.perf_counter()
        model.train()
        sums: dict[str, float] = {}
        count = 0
        label = f"{desc} epoch {epoch + 1}/{cfg.epochs}"
        for batch in progress.track(batches(epoch), total=n_batches(epoch), desc=label):
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
                loss, metrics = step(batch)
            opt.zero_grad(set_to_none=True)
            loss.float().backward()
            opt.step()
            if not torch.isfinite(loss):
                raise PlacerecError(f"training diverged at epoch {epoch + 1} (loss {float(loss)}); lower --lr")
            n = int(metrics.pop("n", 1))
            count += n
            for k, v in {"loss": float(loss.detach()), **metrics}.items():
                sums[k] = sums.get(k, 0.0) + v * n
        row: dict[str, float] = {"epoch": epoch + 1, "lr": opt.param_groups[0]["lr"]}
        row.update({f"train_{k}": v / max(count, 1) for k, v in sums.items()})
        sched.step()
        if validate is not None:
            model.eval()
            with torch.inference_mode():
                row.update({f"val_{k}": v for k, v in validate(epoch).items()})
        row["seconds"] = time.perf_counter() - t0
        history.append(row)
        is_best = False
        if monitor is not None and monitor in row:
            v = row[monitor]
            if best is None or (v < best if mode == "min" else v > best):
                best, is_best = v, True
        elif monitor is None:
            is_best = True
        save(train_state(model, opt, sched, epoch, history, best), history, is_best)
        if log_path is not None:
            write_log(log_path, history)
        if plot is not None:
            plot(history)
        log.info("epoch %d/%d  %s", epoch + 1, cfg.epochs,
                 "  ".join(f"{k} {v:.4g}" for k, v in row.items() if k not in ("epoch",)))
    return history


def write_log(path: Path, history: list[dict[str, float]]) -> None:
    keys: list[str] = []
    for h in history:
        keys += [k for k in h if k not in keys]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys, lineterminator="\n")
    w.writeheader()
    w.writerows(history)
    write_text(path, buf.getvalue())


def seeded_order(n: int, seed: int, epoch: int) -> list[int]:
    g = torch.Generator()
    g.manual_seed(seed * 100003 + epoch)
    return torch.randperm(n, generator=g).tolist()

