"""placerec: where is the robot, from one omnidirectional image.

The Python API (docs/api.md), each a function of :mod:`placerec.apps.api`:

    import placerec
    placerec.build_index("refs.csv", "idx")              # embed the reference images
    loc = placerec.open("idx")                           # an index (or a checkpoint)
    answer = loc.query(["frame.jpg"])[0].answer          # label, x, y, heading, confidence
    report = placerec.evaluate("idx", "queries.csv")     # recall@k, accuracy, error, latency
    fixes = placerec.track("idx", "drive/manifest.csv")  # a robot over a sequence of frames

also ``add_to_index``, ``evaluate_track``, ``lidar_odometry``, ``score_trajectory``, and the types
``Trajectory`` (with ``read_tum`` / ``write_tum``) and ``PlacerecError``. They are loaded on first
use, so ``import placerec`` stays cheap.

The library is a stack of layers, each importing only those below it (docs/ARCHITECTURE.md):
:mod:`placerec.core`, :mod:`placerec.data`, :mod:`placerec.models`, :mod:`placerec.synth`,
:mod:`placerec.index`, :mod:`placerec.inference`, :mod:`placerec.training`,
:mod:`placerec.evaluation`, :mod:`placerec.tracking`, :mod:`placerec.sensors`,
:mod:`placerec.odometry` and :mod:`placerec.apps`; :mod:`placerec.cli` is the command line.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

_API = {
    "open": "placerec.apps.api", "build_index": "placerec.apps.api", "add_to_index": "placerec.apps.api",
    "evaluate": "placerec.apps.api", "track": "placerec.apps.api", "evaluate_track": "placerec.apps.api",
    "lidar_odometry": "placerec.apps.api", "score_trajectory": "placerec.apps.api",
    "Trajectory": "placerec.evaluation.trajectory", "read_tum": "placerec.evaluation.trajectory",
    "write_tum": "placerec.evaluation.trajectory", "PlacerecError": "placerec.core.errors",
}
__all__ = ["PlacerecError", "Trajectory", "add_to_index", "build_index", "evaluate", "evaluate_track",
           "lidar_odometry", "open", "read_tum", "score_trajectory", "track", "write_tum"]

if TYPE_CHECKING:
    from placerec.apps.api import (
        add_to_index,
        build_index,
        evaluate,
        evaluate_track,
        lidar_odometry,
        open,
        score_trajectory,
        track,
    )
    from placerec.core.errors import PlacerecError
    from placerec.evaluation.trajectory import Trajectory, read_tum, write_tum


def __getattr__(name: str) -> Any:
    """The API's names, imported on first use (PEP 562)."""
    if name in _API:
        value = getattr(importlib.import_module(_API[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'placerec' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_API])
