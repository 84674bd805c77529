"""KISS-ICP (Vizzo et al., RA-L 2023; the ``kiss-icp`` package) on the same sweeps: the LiDAR odometry
a robotics user picks first, as ``odometry run --method kiss-icp``.

Each sweep's range image becomes its 3-D points (every channel,
:func:`placerec.odometry.lidar.points_3d`, in the sensor's frame: x forward, y left, z up) and goes
to KISS-ICP's own pipeline (voxel map, adaptive threshold, constant-velocity start) in time order.
The pipeline starts afresh at each sequence and at each ``kidnap`` row (the motion across a kidnap
is unknown and given as zero; it is never scored). The
motion of a pair is the later pose in the earlier's frame, as our CNN and ICP give it.

Settings are KISS-ICP's defaults but for the range: ``max_range`` is the longest return of the run's
sweeps (KISS-ICP's default of 100 m gives a 1 m voxel, too coarse for a warehouse aisle), so the
voxel is a hundredth of it as KISS-ICP sets it; no deskewing (the sweeps carry no per-point time).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from placerec.core.errors import PlacerecError

EXTRA = "KISS-ICP is not installed: pip install 'placerec[kiss]' (the kiss-icp package)"


def pipeline(max_range: float) -> Any:
    """A fresh KISS-ICP odometry (its defaults, ``max_range`` and a voxel of ``max_range / 100``)."""
    try:
        from kiss_icp.config import KISSConfig
        from kiss_icp.kiss_icp import KissICP
    except ImportError:
        raise PlacerecError(EXTRA) from None
    cfg = KISSConfig()
    cfg.data.max_range = float(max_range)
    cfg.data.deskew = False
    cfg.mapping.voxel_size = float(max_range) / 100.0
    return KissICP(cfg)


def kiss_icp_motions(points: list[np.ndarray], sequence: np.ndarray, kidnap: np.ndarray, pairs: np.ndarray
                     ) -> tuple[np.ndarray, float]:
    """``(motions [P, 3] dx, dy, dheading deg, median ms per sweep)`` of each of ``pairs`` (consecutive
    rows of one sequence) from KISS-ICP's poses, run over every row's ``points [Q, 3]`` in order."""
    max_range = max((float(np.linalg.norm(p, axis=1).max()) for p in points if len(p)), default=0.0)
    if max_range <= 0:
        raise PlacerecError("KISS-ICP: every sweep is empty (no return > 0)")
    poses = np.tile(np.eye(4), (len(points), 1, 1))
    fresh = np.ones(len(points), dtype=bool)  # where the pipeline started afresh
    odo, ms = None, []
    for i, pts in enumerate(points):
        if odo is None or i == 0 or sequence[i] != sequence[i - 1] or kidnap[i]:
            odo = pipeline(max_range)
        else:
            fresh[i] = False
        t = time.perf_counter()
        odo.register_frame(pts, np.zeros(len(pts)))
        ms.append(1000 * (time.perf_counter() - t))
        poses[i] = odo.last_pose
    mot = np.zeros((len(pairs), 3))
    for k, (a, b) in enumerate(pairs):
        if fresh[b]:
            continue  # a kidnap: the motion is unknown
        rel = np.linalg.inv(poses[a]) @ poses[b]
        mot[k] = rel[0, 3], rel[1, 3], math.degrees(math.atan2(rel[1, 0], rel[0, 0]))
    return mot, float(np.median(ms)) if ms else float("nan")
