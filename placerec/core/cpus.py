"""How many cores this process may use (no torch: the index layer and Ray's shard workers import it)."""

from __future__ import annotations

import os


def cpu_count() -> int:
    """Cores this process may use: ``$PLACEREC_THREADS`` where a launcher gave the process a share of a
    machine (a Ray model actor: its CPUs), else its affinity where the platform reports it."""
    share = os.environ.get("PLACEREC_THREADS", "")
    if share.isdigit() and int(share) >= 1:
        return int(share)
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1
