"""The Python API: what ``import placerec`` gives a script (docs/api.md walks through each).

Every function takes paths (an index directory, a checkpoint, a manifest CSV, an image folder) and
plain keyword options with the command line's defaults, writes only where it is told to (under the
write rule: a new path, or an earlier result of its own kind with ``overwrite=True``), and raises
:class:`placerec.PlacerecError` with the command line's one-line message on bad input.

=====================  ==========================================================================
``open``               a :class:`~placerec.inference.localizer.Localizer` of an index or checkpoint;
                       ``.query(paths)`` answers images (:class:`~placerec.inference.localizer.QueryResult`)
``build_index``        embed a manifest's images into a new index directory
``add_to_index``       append a manifest's new images to an index
``evaluate``           recall@k, accuracy, metric error and latency of a target on labelled queries
``track``              localise a robot over a sequence of frames (one :class:`FrameResult` each)
``evaluate_track``     track labelled sequences and score them (evo's APE and RPE included)
``lidar_odometry``     LiDAR odometry of a sequence of sweeps (CNN, ICP or KISS-ICP), scored
``score_trajectory``   evo's APE and RPE of an estimated trajectory against the truth
=====================  ==========================================================================
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from placerec.apps.targets import add_references, build_references, evaluate_target, open_localizer
from placerec.core.errors import OptionError
from placerec.evaluation.trajectory import RPE_DELTA_M, Trajectory, associate, pooled
from placerec.evaluation.viewer import ViewerTarget
from placerec.index.store import PlaceIndex
from placerec.inference.localizer import Localizer
from placerec.inference.options import EmbedOptions
from placerec.tracking.places import FrameResult

PathLike = str | Path


def _options(workers: int, backend: str = "auto") -> EmbedOptions:
    return EmbedOptions(workers=workers, backend=backend)


def open(target: PathLike, k: int = 5, *, rotations: int | None = None, threshold: float | None = None,
         workers: int = 0, backend: str = "auto") -> Localizer:  # noqa: A001 (placerec.open, as a file is opened)
    """The localizer of an index directory or a classify/regress checkpoint (or a sensor model).

    Args:
        k: neighbours (candidates) that vote.
        rotations: yaw rotations each query is matched at (default: the index's own; 1 for a checkpoint).
        threshold: an L2 distance beyond which the answer is *unknown* (indexes).
        workers: image-decoding processes (0: in this process).
        backend: ``auto`` (measured at build time), ``torch`` or ``onnx``.

    Returns:
        a :class:`~placerec.inference.localizer.Localizer`: ``loc.query([path, ...])`` gives one
        :class:`~placerec.inference.localizer.QueryResult` per image, whose ``answer`` has ``label``,
        ``x``, ``y``, ``confidence``, ``heading`` and ``unknown``.
    """
    kw: dict[str, Any] = {"rotations": rotations}
    if threshold is not None:
        kw["threshold"] = threshold
    return open_localizer(target, k=k, options=_options(workers, backend=backend), **kw)


def build_index(manifest: PathLike, out: PathLike, model: str = "efficientnet_lite0", *,
                weights: str | None = None, input_size: int | None = None, label: str = "cell",
                split: str | None = None, rotations: int | None = None, workers: int = 2,
                overwrite: bool = False) -> PlaceIndex:
    """Embed every image of ``manifest`` (a CSV with ``path`` and ``x,y`` or ``cell`` columns) and write
    an index directory at ``out``.

    Args:
        model: a backbone name (``efficientnet_lite0``, ``resnet18``, ...) or a placerec checkpoint.
        weights: for a backbone name: ``imagenet`` (the default where shipped), ``random`` or a file.
        input_size: network input side in pixels for a backbone name (checkpoints carry their own).
        label: what queries vote on: ``cell``, ``section`` or ``grid:SIZE``.
        split: only the rows of this ``split`` (e.g. ``train``).
        rotations: yaw rotations stored per reference or matched per query (default 4).
        overwrite: replace an earlier index at ``out``.
    """
    kw: dict[str, Any] = {"weights": weights, "input_size": input_size, "label": label, "split": split,
                          "rotations": rotations, "overwrite": overwrite}
    return build_references(manifest, out, model, options=_options(workers), **kw)


def add_to_index(index_dir: PathLike, manifest: PathLike, *, split: str | None = None, workers: int = 2) -> int:
    """Append the images of ``manifest`` not yet in the index, embedded by the index's own model;
    returns how many were added."""
    return add_references(index_dir, manifest, _options(workers), split)[1]


def evaluate(target: PathLike, queries: PathLike, *, k: int = 5, positives: str | None = None,
             split: str | None = None, out: PathLike | None = None, rerun: PathLike | None = None, workers: int = 2,
             latency_samples: int = 20, overwrite: bool = False) -> dict[str, Any]:
    """Score ``target`` (index or checkpoint) on labelled ``queries``: the report ``placerec evaluate``
    writes to ``report.json`` (``recall``, ``accuracy``, ``error_m``, ``latency``, ...).

    Args:
        positives: ``cell``, ``section``, ``grid:SIZE`` or ``radius:R`` (default: a checkpoint's label, else cell).
        split: only the queries of this ``split`` (e.g. ``test``).
        out: also write the report folder (JSON, CSV, plots) there.
        rerun: also record every query for the Rerun viewer: ``FILE.rrd``, ``spawn`` or a viewer's URL.
    """
    return evaluate_target(target, queries, _options(workers), k=k, positives=positives, split=split, out_dir=out,
                           latency_samples=latency_samples, overwrite=overwrite, rerun=ViewerTarget.parse(rerun))


def track(target: PathLike | Localizer, frames: PathLike, *, method: str = "auto", k: int = 10,
          use_odometry: bool = True, rate: float = 10.0, rerun: PathLike | None = None,
          tum: PathLike | None = None, overwrite: bool = False) -> list[FrameResult]:
    """Localise a robot over ``frames`` (a manifest CSV in time order, or an image folder): one
    :class:`~placerec.tracking.places.FrameResult` per frame, whose ``fix`` has ``label``, ``x``, ``y``,
    ``heading``, ``confidence`` and ``lost`` (a lost frame's position is not to be used).

    Args:
        method: ``auto`` (the particle filter where the frames have odometry columns, else sequence
            matching), ``filter`` or ``seqslam``.
        use_odometry: use the frames' odometry columns (``dx,dy,dheading`` or ``x_odom,y_odom``).
        rate: frames per second where the manifest has no ``timestamp``.
        rerun: also record the run for the Rerun viewer (``FILE.rrd``, ``spawn`` or a viewer's URL).
        tum: also write the fixes (and the truth, where the frames have x,y) as TUM files for evo.
    """
    from placerec.tracking.track import track_frames

    loc = target if isinstance(target, Localizer) else open_localizer(target, k=k, options=_options(0))
    return track_frames(loc, frames, method, tum=tum, rerun=ViewerTarget.parse(rerun), overwrite=overwrite,
                        rate=rate, use_odometry=use_odometry)[0]


def evaluate_track(target: PathLike, frames: PathLike, *, method: str = "auto", k: int = 10,
                   use_odometry: bool = True, out: PathLike | None = None, rerun: PathLike | None = None,
                   overwrite: bool = False) -> dict[str, Any]:
    """Track the labelled sequences of ``frames`` and score them: per-frame accuracy, error
    percentiles, first fix, kidnap recovery, latency, and evo's APE and RPE (``trajectory``);
    ``out``: also write the report folder (``report.json``, ``frames.csv``, ``trajectory.png``)."""
    from placerec.tracking.track import evaluate_track as run

    loc = open_localizer(target, k=k, options=_options(2))
    return run(loc, frames, method, out, overwrite=overwrite, rerun=ViewerTarget.parse(rerun),
               use_odometry=use_odometry)


def lidar_odometry(sequences: PathLike, methods: str | tuple[str, ...] | list[str] | None = None, *,
             model: PathLike | None = None, out: PathLike | None = None, tum: PathLike | None = None,
             rerun: PathLike | None = None, overwrite: bool = False) -> dict[str, Any]:
    """LiDAR odometry of the sweeps of ``sequences`` (a manifest with a ``lidar`` column): per method
    (``cnn`` with ``model``, ``icp``, ``kiss-icp``; a list, or ``"icp,kiss-icp"`` as on the command
    line) the per-pair errors and evo's APE and drift where the manifest has the truth. ``out``: the
    manifest again with the first method's odometry columns (what :func:`track` uses); ``tum``: its
    trajectory as TUM files. (Not ``placerec.odometry``: that name is the LiDAR odometry subpackage.)"""
    from placerec.odometry.lidar import run_odometry

    if isinstance(methods, str):
        methods = [m.strip() for m in methods.split(",") if m.strip()]
    return run_odometry(model, sequences, out, methods, overwrite=overwrite, tum=tum, rerun=ViewerTarget.parse(rerun))


def score_trajectory(truth: Trajectory, estimate: Trajectory, delta_m: float = RPE_DELTA_M,
                     max_diff_s: float = 0.01) -> dict[str, Any]:
    """evo's APE (metres) and RPE over ``delta_m`` metres of path (translation in metres, rotation in
    degrees) of ``estimate`` against ``truth``, their poses paired by timestamp as ``evo_ape`` pairs
    them (nearest within ``max_diff_s``; an estimate may leave frames out): ``ape_m``, ``rpe_m``,
    ``rpe_deg``, each with ``rmse``, ``mean``, ``median``, ``max`` and ``pairs``, and ``matched``."""
    ref, est = associate(truth, estimate, max_diff_s)
    return {**pooled([(ref, est)], _positive(delta_m)), "matched": len(ref)}


def _positive(delta_m: float) -> float:
    if not delta_m > 0:
        raise OptionError(f"delta_m={delta_m}: the RPE's distance must be more than 0 metres")
    return float(delta_m)
