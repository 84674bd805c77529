"""How many cores this process may use (no torch: the index layer and Ray's shard workers import it)."""

from __future__ import annotations

import os
from typing import Any

_BLAS: Any = None


def cpu_count() -> int:
    """Cores this process may use: ``$PLACEREC_THREADS`` where a launcher gave the process a share of a
    machine (a Ray model actor: its CPUs), else its affinity where the platform reports it."""
    share = os.environ.get("PLACEREC_THREADS", "")
    if share.isdigit() and int(share) >= 1:
        return int(share)
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def one_blas_thread() -> Any:
    """A context limiting BLAS to one thread (threadpoolctl; about 15 us to enter): for the small products of
    a single query, where a second thread's start and spin cost more than it computes (and on a loaded
    machine, far more: the re-ranking's 10 products took 190 instead of 5 ms beside other jobs)."""
    global _BLAS
    if _BLAS is None:
        from threadpoolctl import ThreadpoolController

        _BLAS = ThreadpoolController()
    return _BLAS.limit(limits=1, user_api="blas")
