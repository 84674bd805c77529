"""Progress bars around loops over data; silent when asked or when stderr is not a terminal."""

from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")

_enabled: bool | None = None  # None: follow whether stderr is a terminal


def set_enabled(enabled: bool | None) -> None:
    """Force progress bars on (True), off (False) or back to automatic (None)."""
    global _enabled
    _enabled = enabled


def forced() -> bool | None:
    """The value :func:`set_enabled` last set (None: automatic)."""
    return _enabled


def enabled() -> bool:
    return sys.stderr.isatty() if _enabled is None else _enabled


def track(items: Iterable[T], total: int | None = None, desc: str = "") -> Iterator[T]:
    """Iterate over ``items`` with a progress bar on stderr when enabled."""
    if not enabled():
        yield from items
        return
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    columns = (
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
    )
    with Progress(*columns, console=Console(stderr=True), transient=False) as bar:
        task = bar.add_task(desc, total=total)
        for item in items:
            yield item
            bar.advance(task)
