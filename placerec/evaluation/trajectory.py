"""Trajectories in the robotics toolbox's terms: TUM files and evo's APE and RPE.

Every trajectory placerec writes or scores (``track``'s fixes, ``odometry run``'s integrated poses,
the ground truth of a manifest) is a :class:`Trajectory`: seconds, x, y and a heading in placerec's
convention (degrees counter-clockwise, 0 = facing +y). :func:`to_evo` turns it into evo's
``PoseTrajectory3D`` with the body's x axis forward (yaw = heading + 90 degrees, z = 0), so
``evo_ape tum truth.tum est.tum`` reads what :func:`write_tum` writes.

The errors are evo's (``evo.core.metrics``), never computed here:

* :func:`ape`: absolute pose error, translation part, without alignment (both trajectories are in
  the map's frame already; an odometry trajectory starts at its segment's true pose);
* :func:`rpe`: relative pose error over ``delta`` metres of the true path (pairs from the
  reference, all pairs), translation in metres and rotation in degrees; :func:`drift` is its
  translation mean per metre.

A run of several drives, or one cut by a kidnap, is scored segment by segment (a trajectory must be
continuous) and the errors of all segments pooled (:func:`pooled`).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from placerec.core.errors import OptionError, PlacerecError
from placerec.core.io import atomic_path, name_part
from placerec.core.outputs import Kind, claim, text_head

TUM_TAG = "# placerec trajectory"  # the first line of every TUM file placerec writes
RPE_DELTA_M = 1.0  # tracking's RPE: over 1 m of the true path
DRIFT_DELTA_M = 10.0  # odometry's drift: RPE over 10 m of the true path, per metre


@dataclass
class Trajectory:
    """One continuous trajectory: ``t [N]`` seconds, ``xy [N, 2]`` metres, ``heading [N]`` degrees
    (placerec's convention; NaN or None where unknown: the pose then faces +y)."""

    name: str
    t: np.ndarray
    xy: np.ndarray
    heading: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.t = np.asarray(self.t, np.float64).reshape(-1)
        self.xy = np.asarray(self.xy, np.float64)
        n = len(self.t)
        if self.xy.shape != (n, 2):
            raise OptionError(f"trajectory {self.name!r}: xy has shape {self.xy.shape}, needs ({n}, 2) for its {n} "
                              "timestamps")
        if self.heading is not None:
            self.heading = np.asarray(self.heading, np.float64).reshape(-1)
            if len(self.heading) != n:
                raise OptionError(f"trajectory {self.name!r}: {len(self.heading)} headings for {n} timestamps")

    def __len__(self) -> int:
        return len(self.t)

    def subset(self, keep: np.ndarray) -> Trajectory:
        h = None if self.heading is None else self.heading[keep]
        return Trajectory(self.name, self.t[keep], self.xy[keep], h)


def to_evo(tr: Trajectory) -> Any:
    """evo's ``PoseTrajectory3D`` of ``tr``: z = 0, roll = pitch = 0, yaw = heading + 90 degrees."""
    from evo.core.trajectory import PoseTrajectory3D

    n = len(tr)
    h = np.zeros(n) if tr.heading is None else np.nan_to_num(np.asarray(tr.heading, np.float64))
    yaw = np.radians(h) + math.pi / 2
    quat = np.stack([np.cos(yaw / 2), np.zeros(n), np.zeros(n), np.sin(yaw / 2)], 1)  # w, x, y, z
    xyz = np.column_stack([np.asarray(tr.xy, np.float64), np.zeros(n)])
    return PoseTrajectory3D(positions_xyz=xyz, orientations_quat_wxyz=quat, timestamps=np.asarray(tr.t, np.float64))


def from_evo(traj: Any, name: str = "") -> Trajectory:
    """The inverse of :func:`to_evo` (heading from the yaw; roll and pitch are dropped)."""
    q = traj.orientations_quat_wxyz
    yaw = np.arctan2(2 * (q[:, 0] * q[:, 3] + q[:, 1] * q[:, 2]), 1 - 2 * (q[:, 2] ** 2 + q[:, 3] ** 2))
    return Trajectory(name, np.asarray(traj.timestamps), traj.positions_xyz[:, :2].copy(),
                      (np.degrees(yaw) - 90.0) % 360.0)


def associate(ref: Trajectory, est: Trajectory, max_diff_s: float = 0.01) -> tuple[Trajectory, Trajectory]:
    """The poses of ``ref`` and ``est`` paired by timestamp (evo's ``associate_trajectories``: the
    nearest within ``max_diff_s`` seconds), as two trajectories of the same length."""
    from evo.core import sync

    try:
        a, b = sync.associate_trajectories(to_evo(ref), to_evo(est), max_diff=max_diff_s)
    except sync.SyncException as e:
        raise OptionError(f"trajectories {ref.name!r} and {est.name!r}: no poses within {max_diff_s:g} s of each "
                          f"other ({e}); are both timestamps in seconds?") from None
    return from_evo(a, ref.name), from_evo(b, est.name)


def _stats(errors: np.ndarray) -> dict[str, float | int | None]:
    e = errors[np.isfinite(errors)]
    if not e.size:
        return {"rmse": None, "mean": None, "median": None, "max": None, "pairs": 0}
    return {"rmse": float(np.sqrt((e ** 2).mean())), "mean": float(e.mean()), "median": float(np.median(e)),
            "max": float(e.max()), "pairs": int(e.size)}


def ape_errors(ref: Trajectory, est: Trajectory) -> np.ndarray:
    """evo's APE (translation part, metres) of each pose of ``est`` against the same row of ``ref``."""
    from evo.core import metrics

    if len(ref) != len(est):
        raise ValueError(f"{len(ref)} reference poses against {len(est)} estimated ones")
    if not len(ref):
        return np.zeros(0)
    m = metrics.APE(metrics.PoseRelation.translation_part)
    m.process_data((to_evo(ref), to_evo(est)))
    return np.asarray(m.error, np.float64)


def rpe_errors(ref: Trajectory, est: Trajectory, delta_m: float = RPE_DELTA_M,
               rotation: bool = False) -> np.ndarray:
    """evo's RPE over ``delta_m`` metres of ``ref``'s path (all pairs): the translation error in metres,
    or with ``rotation`` the rotation error in degrees; empty where the path is shorter than that."""
    from evo.core import filters, metrics

    rel = metrics.PoseRelation.rotation_angle_deg if rotation else metrics.PoseRelation.translation_part
    m = metrics.RPE(rel, delta=delta_m, delta_unit=metrics.Unit.meters, all_pairs=True, pairs_from_reference=True)
    try:
        m.process_data((to_evo(ref), to_evo(est)))
    except (metrics.MetricsException, filters.FilterException):  # no pair of poses delta_m apart along the path
        return np.zeros(0)
    return np.asarray(m.error, np.float64)


def pooled(pairs: Iterable[tuple[Trajectory, Trajectory]], delta_m: float = RPE_DELTA_M) -> dict[str, Any]:
    """APE and RPE (``delta_m``) of every (reference, estimate) segment, their errors pooled: ``ape_m``,
    ``rpe_m`` (translation) and ``rpe_deg`` (rotation) statistics, each rmse, mean, median, max and
    the number of poses or pairs scored."""
    pairs = list(pairs)
    ape = [ape_errors(r, e) for r, e in pairs]
    rpe = [rpe_errors(r, e, delta_m) for r, e in pairs]
    rot = [rpe_errors(r, e, delta_m, rotation=True) for r, e in pairs]

    def cat(xs: list[np.ndarray]) -> np.ndarray:
        return np.concatenate(xs) if xs else np.zeros(0)

    return {"tool": "evo", "segments": len(pairs), "rpe_delta_m": delta_m, "ape_m": _stats(cat(ape)),
            "rpe_m": _stats(cat(rpe)), "rpe_deg": _stats(cat(rot))}


def drift(metrics_: dict[str, Any]) -> float:
    """The RPE translation mean of :func:`pooled` per metre of its ``rpe_delta_m`` (NaN without pairs)."""
    mean = metrics_["rpe_m"]["mean"]
    return float("nan") if mean is None else float(mean) / float(metrics_["rpe_delta_m"])


# ----------------------------------------------------------------------------- TUM files


def _tum_own(path: Path) -> str | None:
    head = text_head(path)
    return None if head is not None and head.startswith(TUM_TAG) else "no '# placerec trajectory' first line"


TUM = Kind("TUM trajectory", False, _tum_own)


def tum_files(out: str | Path, names: Sequence[str], truth: bool) -> dict[tuple[str, str], Path]:
    """Where ``--tum OUT`` writes: ``OUT`` for the estimate of a run of one sequence, ``STEM.SEQ.SUFFIX``
    for each of several; the ground truth beside each as ``STEM[.SEQ].truth.SUFFIX``. Keys:
    (sequence, ``estimate`` | ``truth``)."""
    out = Path(out)
    suffix = out.suffix or ".tum"
    stem = out.name[: -len(out.suffix)] if out.suffix else out.name
    files: dict[tuple[str, str], Path] = {}
    for name in names:
        base = stem if len(names) == 1 else f"{stem}.{name_part(name)}"
        files[(name, "estimate")] = out if len(names) == 1 else out.with_name(base + suffix)
        if truth:
            files[(name, "truth")] = out.with_name(f"{base}.truth{suffix}")
    return files


def check_tum_out(out: str | Path, names: Sequence[str], truth: bool, inputs: Iterable[str | Path | None] = (),
                  overwrite: bool = False) -> dict[tuple[str, str], Path]:
    """The write rule (:func:`placerec.core.outputs.claim`) for every file ``--tum OUT`` writes."""
    if not names:
        raise PlacerecError("no trajectory to write (no frames)")
    inputs = list(inputs)
    given = Path(out)
    if given.is_dir() or not given.name or given.name in (".", ".."):
        raise OptionError(f"--tum {out}: is a folder; name the TUM file to write (e.g. {given / 'run.tum'})")
    if any(i is not None and Path(i).resolve() == given.resolve() for i in inputs):  # its files are named after it
        raise OptionError(f"--tum {out}: is an input of this command; name a new TUM file (e.g. run.tum)")
    files = tum_files(out, names, truth)
    for f in files.values():
        claim(f, TUM, inputs, overwrite, option="--tum")
    return files


def write_tum(path: str | Path, tr: Trajectory, overwrite: bool = False) -> Path:
    """``tr`` as a TUM file at ``path`` under the write rule (a new file, or with ``overwrite`` one
    placerec wrote; never another program's)."""
    claim(path, TUM, (), overwrite, option="--tum")
    return _write(path, tr)


def _write(path: str | Path, tr: Trajectory, what: str = "") -> Path:
    """``tr`` as a TUM file (``timestamp x y z qx qy qz qw`` per line, by evo's writer), atomically,
    after a comment line that marks it placerec's and says what it holds (claimed by the caller)."""
    from evo.tools import file_interface

    with atomic_path(path) as tmp:
        with tmp.open("w", encoding="utf-8") as f:
            f.write(f"{TUM_TAG}: {what or tr.name} (x forward; heading + 90 deg = yaw)\n")
            if len(tr.t):  # evo refuses an empty trajectory: the file is then its comment line alone
                file_interface.write_tum_trajectory_file(f, to_evo(tr))
            else:
                logging.getLogger(__name__).warning("%s: no pose to write (%s: no frame has a position: every "
                                                    "frame lost, or the references have no x,y); the file holds "
                                                    "its comment line only", path, what or tr.name)
    return Path(path)


def read_tum(path: str | Path) -> Trajectory:
    """A TUM file (placerec's or any other) read by evo's reader."""
    from evo.tools import file_interface

    try:
        traj = file_interface.read_tum_trajectory_file(str(path))
    except (OSError, ValueError, file_interface.FileInterfaceException) as e:
        raise OptionError(f"{path}: not a TUM trajectory ({e}); expected 'timestamp x y z qx qy qz qw' lines") from None
    return from_evo(traj, Path(path).stem)


def write_trajectories(files: dict[tuple[str, str], Path], trajectories: dict[tuple[str, str], Trajectory]
                       ) -> list[Path]:
    """Write each of ``trajectories`` (keys as :func:`tum_files`) to its file; return the files written."""
    written = []
    for key, tr in trajectories.items():
        written.append(_write(files[key], tr, f"{key[1]} of sequence {key[0] or '0'}"))
    return written
