"""DataLoader worker processes that cannot deadlock.

Every stage that decodes images in worker processes (index build/add, evaluate, train,
pretrain) gets its DataLoader from :func:`make_loader`, so the rules below hold everywhere.

Why not plain ``fork``: a forked child inherits the parent's memory but none of its threads.
Once the parent has used OpenCV's (or OpenMP's) thread pool -- camera-geometry detection does,
in the main process -- the pool's locks may be held by threads that do not exist in the child,
and the child's first OpenCV call that touches the pool (``cv2.setNumThreads``, ``resize``)
blocks forever. So workers start from a ``forkserver`` (a clean process started once, with
torch/OpenCV/placerec imported but no thread pool ever used, that forks each worker), or with
``spawn`` where forkserver is unavailable. Neither inherits a used thread pool.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Sequence
from typing import Any

import cv2
import torch
from torch.utils.data import DataLoader, Dataset

# Modules the fork server imports once, so each worker it forks starts in milliseconds.
PRELOAD = [
    "placerec.data.omni", "placerec.training.pretext", "placerec.data.augment", "placerec.inference.embed",
    "placerec.training.train",
]
_context: Any = None


def worker_context() -> Any:
    """The multiprocessing context for DataLoader workers: ``forkserver`` where the platform has it,
    else ``spawn`` (never ``fork``; see the module docstring)."""
    global _context
    if _context is None:
        methods = multiprocessing.get_all_start_methods()
        ctx: Any
        if "forkserver" in methods:
            ctx = multiprocessing.get_context("forkserver")
            ctx.set_forkserver_preload(PRELOAD)
        else:
            ctx = multiprocessing.get_context("spawn")
        _context = ctx
    return _context


def worker_init(_: int) -> None:
    """Workers decode single-threaded: the main process owns the cores for the network."""
    cv2.setNumThreads(1)
    torch.set_num_threads(1)


def make_loader(
    dataset: Dataset,
    batch_size: int,
    workers: int,
    collate_fn: Callable[[list[Any]], Any] | None = None,
    drop_last: bool = False,
    sampler: Sequence[Any] | None = None,
    persistent: bool = False,
) -> DataLoader:
    """A DataLoader whose ``workers`` processes come from :func:`worker_context`.

    Args:
        sampler: the items (indices, or anything the dataset's ``__getitem__`` takes) in order;
            default ``range(len(dataset))``.
        persistent: keep the workers alive between iterations (one start per loader instead of
            one per pass; the sampler may then be mutated between passes).
    """
    if workers < 0:
        raise ValueError(f"workers must be >= 0, got {workers}")
    kw: dict[str, Any] = {}
    if workers:
        kw = {"multiprocessing_context": worker_context(), "worker_init_fn": worker_init, "prefetch_factor": 4,
              "persistent_workers": persistent}
    return DataLoader(dataset, batch_size=batch_size, num_workers=workers, collate_fn=collate_fn,
                      drop_last=drop_last, sampler=sampler, **kw)
