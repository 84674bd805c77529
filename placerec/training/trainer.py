"""The training loop shared by pretraining and the target tasks (:class:`Task`, :func:`fit`).

SGD with momentum or Adam, optional step decay, a progress bar per epoch, a CSV log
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
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Sequence, Sized
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from placerec.core import progress
from placerec.core.errors import OptionError, PlacerecError
from placerec.core.io import write_json, write_text
from placerec.models.embedder import Embedder, save_checkpoint

log = logging.getLogger(__name__)

PLOT_EVERY_S = 20.0  # the training plot is redrawn at most this often (a draw takes ~0.25 s on 2 cores)


@dataclass(frozen=True)
class OptimConfig:
    """Optimiser and schedule (defaults: the seed's SGD lr 0.01, constant).

    Attributes:
        epochs: total epochs.
        lr: initial learning rate.
        step: epochs between x``gamma`` learning-rate decays; None (default): no decay. The
            seed decayed every 20 of its 100 epochs; the CPU-sized runs here are shorter than one
            such step, so a default of 20 would never fire (the ``full`` preset sets it).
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
    step: int | None = None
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
        for name, v in (("--epochs", self.epochs), ("--step", self.step)):
            if v is not None and v < 1:
                raise OptionError(f"{name} must be >= 1, got {v}")
        if self.batch < 2:
            raise OptionError(f"--batch must be >= 2 (batch norm needs two samples per step), got {self.batch}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise OptionError(f"--lr must be a positive number, got {self.lr}")


class Task(ABC):
    """What :func:`fit` trains. The loop knows nothing else about a task: pretext, classify,
    regress and embed (``placerec/tasks/``) each implement these five members.

    Attributes:
        name: label of the progress bar and the log.
        net: the module trained (``net.embedder`` is the :class:`Embedder` a checkpoint stores).
        monitor: history key deciding the best epoch (e.g. ``val_acc``), None: every epoch is best.
        mode: ``min`` or ``max`` for ``monitor``.
        meta: what the run's ``config.json`` and the checkpoint's ``meta`` record.
    """

    name: str = "train"
    net: nn.Module
    monitor: str | None = None
    mode: str = "min"
    meta: dict[str, Any]

    @abstractmethod
    def batches(self, epoch: int) -> Iterable[Any]:
        """The epoch's batches, seeded by the epoch (an iterable with a length, e.g. a DataLoader)."""

    @abstractmethod
    def step(self, batch: Any) -> tuple[torch.Tensor, dict[str, float]]:
        """(loss, metrics) of one batch, the net in train mode; ``metrics["n"]``: batch size."""

    def validate(self, epoch: int) -> dict[str, float]:
        """Validation metrics (net in eval mode, no grad); none by default."""
        return {}

    @abstractmethod
    def state(self) -> dict[str, Any]:
        """The checkpoint fields besides the embedder: ``task``, ``head``, ``head_state``, ``geometry``."""

    def title(self) -> str:
        return self.name

    def make_optimizer(self, cfg: OptimConfig) -> tuple[torch.optim.Optimizer, Any]:
        """Optimiser and schedule (default :func:`make_optimizer` over ``net``; LiDAR odometry adds max-norm)."""
        return make_optimizer(self.net, cfg)

    def save_run(self, files: RunFiles, state: dict[str, Any], history: list[dict[str, float]],
                 is_best: bool) -> None:
        """Write the epoch's checkpoint(s) (default: embedder checkpoints; sensor and odometry models
        write their own formats)."""
        _save(self, files, state, history, is_best)

    @property
    def embedder(self) -> Embedder:
        """The embedder the checkpoints store (``net.embedder``)."""
        emb = self.net.embedder
        assert isinstance(emb, Embedder)
        return emb


@dataclass(frozen=True)
class RunFiles:
    """Where a run writes: the best checkpoint, the last (resumable) one, log, plot and config.

    ``best == last`` (pretraining) writes one checkpoint, resumable, every epoch.
    """

    best: Path
    last: Path

    @property
    def log(self) -> Path:
        return self.best.with_suffix(".log.csv")

    @property
    def plot(self) -> Path:
        return self.best.with_suffix(".png")

    @property
    def config(self) -> Path:
        return self.best.with_suffix(".config.json")


def make_optimizer(model: nn.Module, cfg: OptimConfig) -> tuple[torch.optim.Optimizer, Any]:
    params = [p for p in model.parameters() if p.requires_grad]
    opt: torch.optim.Optimizer
    if cfg.optimizer == "adam":
        opt = torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    else:
        opt = torch.optim.SGD(params, lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay)
    # no decay unless asked: a step beyond the last epoch never fires
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=cfg.step or cfg.epochs + 1, gamma=cfg.gamma)
    return opt, sched


def train_state(model: nn.Module, opt: torch.optim.Optimizer, sched: Any, epoch: int,
                history: list[dict[str, float]], best: float | None, cfg: OptimConfig) -> dict[str, Any]:
    """What ``--resume`` continues from, the run's optimiser settings included (:func:`check_resume_optim`)."""
    return {"model": {k: v.detach().clone() for k, v in model.state_dict().items()},
            "optimizer": opt.state_dict(), "scheduler": sched.state_dict(), "epoch": epoch,
            "history": history, "best": best, "torch_rng": torch.get_rng_state(), "optim": asdict(cfg)}


# what --resume may change: the length of the run, the learning rate (applied, with a warning) and the
# autocast precision (a run moved to a CPU without bf16 units); anything else would not continue the run
RESUME_MAY_CHANGE = ("epochs", "lr", "bf16")
OPTIM_FLAGS = {"step": "--step", "gamma": "--gamma", "momentum": "--momentum", "weight_decay": "--weight-decay",
               "batch": "--batch", "seed": "--seed", "optimizer": "--optimizer"}


def check_resume_optim(path: Path, before: dict[str, Any] | None, now: OptimConfig) -> None:
    """Refuse a ``--resume`` of the run in ``path`` whose optimiser settings (``before``, from its
    train state) differ from ``now`` in anything but :data:`RESUME_MAY_CHANGE`: a new --seed would draw
    another validation split (training on rows that validated the run), a new --batch or schedule
    would make the run's record in its config and log untrue. Runs saved before the settings were
    kept in the train state (``before`` None) are not checked."""
    if not before:
        return
    was = {**asdict(OptimConfig()), **before}
    diff = settings_diff(was, {k: v for k, v in asdict(now).items() if k not in RESUME_MAY_CHANGE}, OPTIM_FLAGS)
    if diff:
        raise PlacerecError(f"--resume: {path} was trained with other settings: {', '.join(diff)}; give the run's "
                            "settings to continue it, or drop --resume and start afresh with --overwrite")


def resumed_state(last: Path, read: Callable[[Path], dict[str, Any]], changes: Callable[[dict[str, Any]], list[str]],
                  data: Callable[[dict[str, Any]], str | None] | None = None, best: Path | None = None,
                  optim: OptimConfig | None = None) -> dict[str, Any]:
    """The one ``--resume`` check of every trainer: the train state of the run whose last checkpoint is
    ``last``, after making sure that the file is there (``best``: the run's best file, named when only it
    is left), that ``read`` loads it as a run of this kind, that ``changes(checkpoint)`` (the settings
    that differ, as :func:`settings_diff` words them) is empty and that ``data(checkpoint)`` (how the data
    differ; None: the same) is None, and that the optimiser settings the run kept are ``optim``'s
    (:func:`check_resume_optim`). Each refusal is one line saying what to do instead."""
    if not last.is_file():
        alone = best is not None and best != last and best.exists()
        raise PlacerecError(f"--resume: no {last} to resume" + (
            f" ({best} alone cannot be continued); start afresh with --overwrite" if alone
            else "; drop --resume to start afresh"))
    ck = read(last)
    if "train_state" not in ck:
        raise PlacerecError(f"--resume: {last} is not a resumable run (it has no train state); drop --resume and "
                            "start afresh with --overwrite")
    diff = changes(ck)
    if diff:
        raise PlacerecError(f"--resume: {last} was trained with other settings: {', '.join(diff)}; give the run's "
                            "settings to continue it, or drop --resume and start afresh with --overwrite")
    other = data(ck) if data is not None else None
    if other:
        raise PlacerecError(f"--resume: {last} was trained on {other}; resume on the same data or drop --resume")
    if optim is not None:
        check_resume_optim(last, ck["train_state"].get("optim"), optim)
    return ck["train_state"]


def settings_diff(before: dict[str, Any], now: dict[str, Any], names: dict[str, str] | None = None) -> list[str]:
    """What ``--resume`` would change: ``'NAME BEFORE (now NOW)'`` for each setting of ``now`` that
    differs from ``before`` (``names``: the flag to call a setting by)."""
    names = names or {}
    return [f"{names.get(k, k)} {before.get(k)!r} (now {v!r})" for k, v in now.items() if before.get(k) != v]


def fit(task: Task, cfg: OptimConfig, files: RunFiles, resume_state: dict[str, Any] | None = None
        ) -> list[dict[str, float]]:
    """Train ``task`` for ``cfg.epochs``; after every epoch write the checkpoint(s) and the CSV log of
    ``files``; draw the plot after the first epoch that ends :data:`PLOT_EVERY_S` seconds or more into the
    run, then at most every :data:`PLOT_EVERY_S` seconds, and after the last epoch (or a stop) of the run
    (a run of a few seconds draws it once).

    Args:
        resume_state: a :func:`train_state` (from ``files.last``) to continue from.
    Returns:
        The history: one dict per epoch (``epoch``, ``lr``, ``seconds``, train and val metrics).
    """
    from placerec.inference.backends import cpu_flags, flush_denormals, has_bf16_units

    flush_denormals()  # subnormal activations slow CPU training as much as inference
    if cfg.bf16 and cpu_flags() and not has_bf16_units():
        log.warning("--bf16 on a CPU without bf16 units (no AVX-512 BF16 or AMX): expect training several times "
                    "slower than --fp32 (10x per batch on a 2-core AVX2 EPYC, docs/RESULTS.md section 6)")
    model = task.net
    opt, sched = task.make_optimizer(cfg)
    history: list[dict[str, float]] = []
    start = 0
    best: float | None = None
    if resume_state is not None:
        model.load_state_dict(resume_state["model"])
        opt.load_state_dict(resume_state["optimizer"])
        sched.load_state_dict(resume_state["scheduler"])
        if isinstance(sched, torch.optim.lr_scheduler.StepLR):  # the schedule of this run, not the first's
            sched.step_size = cfg.step or cfg.epochs + 1  # (--epochs 8 --resume after 4 decayed at epoch 5)
        history = list(resume_state["history"])
        best = resume_state.get("best")
        start = int(resume_state["epoch"]) + 1
        torch.set_rng_state(resume_state["torch_rng"])
        first = float(opt.param_groups[0].get("initial_lr", opt.param_groups[0]["lr"]))
        if first > 0 and abs(cfg.lr - first) > 1e-9 * first:  # --lr changed on --resume: apply it, and say so
            log.warning("--resume: continuing with --lr %g (the run's last epochs used %g)", cfg.lr, first)
            ratio = cfg.lr / first
            for g in opt.param_groups:
                g["initial_lr"] = g.get("initial_lr", g["lr"]) * ratio
                g["lr"] *= ratio
            if hasattr(sched, "base_lrs"):
                sched.base_lrs = [b * ratio for b in sched.base_lrs]
        if start >= cfg.epochs:
            log.warning("--resume: the run has trained %d epoch(s) already and --epochs is %d: nothing to train "
                        "(raise --epochs to go on)", start, cfg.epochs)
        else:
            log.info("resuming after epoch %d of %d", start, cfg.epochs)
    else:
        torch.manual_seed(cfg.seed)
    plotted_at = time.monotonic()  # when the plot was last drawn (or the run started)
    plotted = len(history)  # epochs it shows
    try:
        for epoch in range(start, cfg.epochs):
            best = _epoch(task, cfg, files, model, opt, sched, epoch, history, best)
            if epoch + 1 == cfg.epochs or time.monotonic() - plotted_at >= PLOT_EVERY_S:
                _plot(task, files.plot, history)
                plotted_at, plotted = time.monotonic(), len(history)
    finally:
        if plotted != len(history):  # a stop (Ctrl-C, a full disk) between two draws: show what was trained
            try:
                _plot(task, files.plot, history)
            except Exception as e:  # the error that stopped the run is the one to report
                log.warning("could not draw %s (%s)", files.plot, e)
    return history


def _epoch(task: Task, cfg: OptimConfig, files: RunFiles, model: torch.nn.Module, opt: torch.optim.Optimizer,
           sched: Any, epoch: int, history: list[dict[str, float]], best: float | None) -> float | None:
    """One epoch: train, step the schedule, validate, append to ``history``, write the checkpoint(s) and
    the log. Returns the best monitored value so far."""
    t0 = time.perf_counter()
    model.train()
    sums: dict[str, float] = {}
    count = 0
    batches = task.batches(epoch)
    total = len(batches) if isinstance(batches, Sized) else None
    for batch in progress.track(batches, total=total, desc=f"{task.name} epoch {epoch + 1}/{cfg.epochs}"):
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
            loss, metrics = task.step(batch)
        opt.zero_grad(set_to_none=True)
        loss.float().backward()
        opt.step()
        if not torch.isfinite(loss):
            raise PlacerecError(f"training diverged at epoch {epoch + 1} (loss {float(loss)}); lower --lr")
        n = int(metrics.pop("n", 1))
        count += n
        for k, v in {"loss": float(loss.detach()), **metrics}.items():
            sums[k] = sums.get(k, 0.0) + v * n
    if count == 0:  # nothing learnt: refuse to write a model that is its init under a trained name
        rows = getattr(task, "tr", None)
        have = f"{len(rows)} training example(s)" if isinstance(rows, Sized) else "too few training examples"
        raise PlacerecError(f"{task.name}: epoch {epoch + 1} took no training step ({have}, and a batch needs at "
                            f"least 2 of --batch {cfg.batch}); give it more data (nothing was written)")
    row: dict[str, float] = {"epoch": epoch + 1, "lr": opt.param_groups[0]["lr"]}
    row.update({f"train_{k}": v / max(count, 1) for k, v in sums.items()})
    sched.step()
    model.eval()
    with torch.inference_mode():
        row.update({f"val_{k}": v for k, v in task.validate(epoch).items()})
    row["seconds"] = time.perf_counter() - t0
    history.append(row)
    is_best = task.monitor is None
    if task.monitor is not None and task.monitor in row:
        v = row[task.monitor]
        if best is None or (v < best if task.mode == "min" else v > best):
            best, is_best = v, True
    try:
        state = train_state(model, opt, sched, epoch, history, best, cfg)
        task.save_run(files, state, history, is_best)
        write_log(files.log, history)
    except BaseException:
        history.pop()  # not kept: the plot drawn after a stop shows the epochs that were written
        raise
    log.info("epoch %d/%d  %s", epoch + 1, cfg.epochs,
             "  ".join(f"{k} {v:.4g}" for k, v in row.items() if k not in ("epoch",)))
    return best


def _save(task: Task, files: RunFiles, state: dict[str, Any], history: list[dict[str, float]],
          is_best: bool) -> None:
    fields = task.state()
    meta = {**task.meta, "history": history}
    embedder = task.embedder
    save_checkpoint(files.last, embedder, meta=meta, extra={"train_state": state}, **fields)
    if is_best and files.best != files.last:
        save_checkpoint(files.best, embedder, meta={**meta, "best_epoch": len(history)}, **fields)
    write_json(files.config, task.meta)  # once the checkpoints it describes are written


def _plot(task: Task, path: Path, history: list[dict[str, float]]) -> None:
    keys = [k for k in history[-1] if k.startswith(("train_", "val_"))]
    training_curves(path, history, keys, task.title())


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


def training_curves(path: str | Path, history: list[dict[str, float]], keys: Sequence[str], title: str = "") -> Path:
    """Per-epoch curves of the named columns of a training log: losses on the left, the other measures
    (accuracy, error in metres, ...) on the right, each on its own scale; whole-epoch ticks."""
    from matplotlib.ticker import MaxNLocator

    from placerec.core.figures import plt, save_figure

    ep = [h["epoch"] for h in history]
    shown = [k for k in keys if np.isfinite([h.get(k, np.nan) for h in history]).any()]
    groups = [g for g in ([k for k in shown if "loss" in k], [k for k in shown if "loss" not in k]) if g] or [[]]
    fig, axes = plt.subplots(1, len(groups), figsize=(5.5 * len(groups), 3.5), squeeze=False)
    for ax, group in zip(axes[0], groups):
        for k in group:
            ax.plot(ep, [h.get(k, np.nan) for h in history], marker="o", ms=3, label=k)
        ax.set_xlabel("epoch")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(alpha=0.3)
        if group:
            ax.legend(fontsize=8)
    fig.suptitle(title)
    return save_figure(fig, path)
