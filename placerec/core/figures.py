"""Figures: matplotlib on its Agg backend (no display needed), each PNG written atomically with
placerec's tag (so the write rule knows it as placerec's own). Import it where a figure is drawn, not at
module level: matplotlib takes a second to load."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from placerec.core.io import atomic_path  # noqa: E402

__all__ = ["plt", "save_figure"]


def save_figure(fig: Any, path: str | Path) -> Path:
    """Write ``fig`` as a PNG atomically (temp file + rename) and close it."""
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight", metadata={"Software": "placerec"})
    plt.close(fig)
    return path
