"""The one place where positions become cell ids.

Training, voting and evaluation all call :func:`cell_id`; the synthetic warehouse writes
its ``cell`` column with it too, so labels agree everywhere.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FOOT = 0.3048  # metres


@dataclass(frozen=True)
class Grid:
    """A regular grid of square cells in the map frame.

    Args:
        cell_size: side of a cell, metres (default 1 ft, the warehouse thesis's grid).
        origin: map coordinates (x, y) of the corner of cell (0, 0), metres.

    A cell's id is ``"ix_iy"`` (column and row): one scheme, whether a manifest's ``cell`` column
    was written from x,y (the built-in warehouse) or the cells are derived from x,y at run time,
    so the two always agree.
    """

    cell_size: float = FOOT
    origin: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        if not (self.cell_size > 0 and np.isfinite(self.cell_size)):
            raise ValueError(f"cell_size must be a positive number of metres, got {self.cell_size}")

    @classmethod
    def parse(cls, text: str) -> Grid:
        """``"grid:0.5"`` or ``"0.5"`` -> a grid of 0.5 m cells at the origin."""
        body = text.split(":", 1)[1] if text.startswith("grid:") else text
        try:
            return cls(cell_size=float(body))
        except ValueError:
            raise ValueError(f"bad grid label {text!r}: expected grid:SIZE with SIZE in metres") from None


def cell_index(x: np.ndarray | float, y: np.ndarray | float, grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """Integer column and row (ix, iy) of the cell holding each position (x, y in metres)."""
    ix = np.floor((np.asarray(x, dtype=np.float64) - grid.origin[0]) / grid.cell_size).astype(np.int64)
    iy = np.floor((np.asarray(y, dtype=np.float64) - grid.origin[1]) / grid.cell_size).astype(np.int64)
    return ix, iy


def cell_id(x: np.ndarray | float, y: np.ndarray | float, grid: Grid) -> np.ndarray:
    """Cell ids ``"ix_iy"`` (strings) of positions (see :class:`Grid`)."""
    ix, iy = cell_index(x, y, grid)
    ix, iy = np.atleast_1d(ix), np.atleast_1d(iy)
    return np.array([f"{int(c)}_{int(r)}" for c, r in zip(ix, iy)], dtype=object)


def section_of(iy: np.ndarray | int, n_rows: int, n_sections: int) -> np.ndarray:
    """Section index of grid rows: ``n_rows`` rows split into ``n_sections`` runs along the aisle."""
    iy = np.asarray(iy, dtype=np.int64)
    return np.clip(iy * n_sections // n_rows, 0, n_sections - 1)
