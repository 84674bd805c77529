"""Scoring and writing a tracked run (``evaluate --track``): per-frame accuracy of the tracker and of
the single image, error percentiles, the first fix, recovery after each kidnap and latency
(:func:`track_report`); ``report.json``, ``frames.csv`` and ``trajectory.png`` through the one report
writer (:func:`write_track_report`); the summary text (:func:`format_track_summary`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from placerec.data.manifest import Manifest, is_number, sample_folders
from placerec.data.sequences import kidnap_frames, row_times
from placerec.evaluation.trajectory import Trajectory, check_tum_out, pooled, write_trajectories
from placerec.tracking.places import FrameResult


def track_report(results: list[FrameResult], manifest: Manifest, label_kind: str, fix_radius: float = 0.5,
                 config: dict[str, Any] | None = None, rate: float = 10.0) -> dict[str, Any]:
    """Per-frame accuracy (tracker and single image), error percentiles, time to first fix,
    recovery after each kidnap, latency per frame, and evo's APE and RPE of the tracked trajectory
    (``trajectory``: the frames not lost, each sequence cut at its kidnaps; :func:`scored_segments`).

    A frame is *fixed* when the tracker is not lost and within ``fix_radius`` metres of the
    truth (its place label equals the truth's where there are no x,y). Accuracy after the first
    fix counts each sequence's frames from its first fixed frame on, kidnap frames included.
    """
    order = np.array([r.row for r in results], dtype=np.int64)  # the manifest row of each result
    truth_lab = manifest.labels(label_kind)[order].astype(str)
    truth_xy = manifest.xy()[order]
    est = np.array([[r.fix.x, r.fix.y] for r in results]).reshape(-1, 2)
    single = np.array([[np.nan if r.single.get("x") is None else r.single["x"],
                        np.nan if r.single.get("y") is None else r.single["y"]] for r in results]).reshape(-1, 2)
    lab = np.array([r.fix.label or "" for r in results], dtype=str)
    s_lab = np.array([str(r.single.get("label") or "") for r in results], dtype=str)
    lost = np.array([r.fix.lost for r in results], dtype=bool)
    err = np.hypot(*(est - truth_xy).T)
    s_err = np.hypot(*(single - truth_xy).T)
    correct = lab == truth_lab
    near = (err <= fix_radius) if manifest.has_xy else correct
    fixed = near & ~lost
    seqs = [r.sequence for r in results]
    after, first_fix, recover, seq_pos = _fixes(fixed, seqs, kidnap_frames(manifest, order))
    tms = np.array([r.track_ms for r in results])
    head_err = _heading_error(results, manifest, order)

    report = {
        "config": config or {},
        "frames": len(results),
        "sequences": len(first_fix),
        "label": label_kind,
        "fix_radius_m": fix_radius,
        "tracker": {
            "accuracy": float(correct.mean()) if len(results) else 0.0,
            "accuracy_after_first_fix": float(correct[after].mean()) if after.any() else None,
            "within_fix_radius": float(near.mean()) if len(results) else 0.0,
            "fixed": float(fixed.mean()) if len(results) else 0.0,  # within it and not lost: what it claims
            "lost": float(lost.mean()) if len(results) else 0.0,
            "error_m": _pct(err),
            "error_after_first_fix_m": _pct(err[after]),
            "heading_error_deg": _pct(head_err) if head_err is not None else None,
        },
        "single_image": {
            "accuracy": float((s_lab == truth_lab).mean()) if len(results) else 0.0,
            "accuracy_after_first_fix": float((s_lab == truth_lab)[after].mean()) if after.any() else None,
            "error_m": _pct(s_err),
            "within_fix_radius": float(((s_err <= fix_radius) if manifest.has_xy else s_lab == truth_lab).mean())
            if len(results) else 0.0,
        },
        "trajectory": pooled(scored_segments(results, manifest, rate)) if manifest.has_xy else None,
        "first_fix_frame": first_fix,
        "kidnaps": recover,
        "latency_ms": {"track_p50": float(np.percentile(tms, 50)) if tms.size else None,
                       "track_p95": float(np.percentile(tms, 95)) if tms.size else None,
                       "embed_per_frame": results[0].embed_ms if results else None},
        "_arrays": {"order": order, "seq_pos": seq_pos, "truth_xy": truth_xy, "truth_lab": truth_lab, "est": est,
                    "single": single, "err": err, "s_err": s_err, "lost": lost, "correct": correct},
    }
    return report


def frame_times(manifest: Manifest, results: list[FrameResult], rate: float) -> np.ndarray:
    """Seconds of each result (:func:`row_times` of its row)."""
    return row_times(manifest, rate)[np.array([r.row for r in results], dtype=np.int64)]


@dataclass
class _Poses:
    t: np.ndarray  # seconds
    est: np.ndarray  # [N, 2] the fixes
    head: np.ndarray  # [N] their headings (NaN unknown)
    ok: np.ndarray  # [N] a position given (not lost)
    truth_xy: np.ndarray | None
    truth_h: np.ndarray | None
    seqs: np.ndarray


def _poses(results: list[FrameResult], manifest: Manifest, rate: float) -> _Poses:
    order = np.array([r.row for r in results], dtype=np.int64)
    est = np.array([[r.fix.x, r.fix.y] for r in results], dtype=np.float64).reshape(-1, 2)
    head = np.array([np.nan if r.fix.heading is None else r.fix.heading for r in results], dtype=np.float64)
    ok = np.array([not r.fix.lost for r in results], dtype=bool) & np.isfinite(est).all(1)
    return _Poses(frame_times(manifest, results, rate), est, head, ok,
                  manifest.xy()[order] if manifest.has_xy else None, _column(manifest, "heading", order),
                  np.array([r.sequence for r in results], dtype=object))


def trajectories(results: list[FrameResult], manifest: Manifest, rate: float = 10.0
                 ) -> dict[tuple[str, str], Trajectory]:
    """Each sequence's tracked trajectory (the frames not lost: a lost frame gives no position) and,
    where the manifest has x,y, its true one (every frame), keyed (sequence, ``estimate`` | ``truth``)."""
    p = _poses(results, manifest, rate)
    out: dict[tuple[str, str], Trajectory] = {}
    for name in dict.fromkeys(p.seqs.tolist()):
        g = p.seqs == name
        out[(name, "estimate")] = Trajectory(name, p.t[g & p.ok], p.est[g & p.ok], p.head[g & p.ok])
        if p.truth_xy is not None:
            out[(name, "truth")] = Trajectory(name, p.t[g], p.truth_xy[g], None if p.truth_h is None else p.truth_h[g])
    return out


def scored_segments(results: list[FrameResult], manifest: Manifest, rate: float = 10.0
                    ) -> list[tuple[Trajectory, Trajectory]]:
    """(truth, estimate) of each stretch of a sequence between kidnaps, on the frames not lost."""
    p = _poses(results, manifest, rate)
    assert p.truth_xy is not None
    ok = p.ok & np.isfinite(p.truth_xy).all(1)
    order = np.array([r.row for r in results], dtype=np.int64)
    cuts = {0, len(results), *kidnap_frames(manifest, order).tolist()}
    cuts |= {j for j in range(1, len(results)) if p.seqs[j] != p.seqs[j - 1]}
    b = sorted(cuts)
    segs = []
    for lo, hi in zip(b[:-1], b[1:]):
        keep = np.arange(lo, hi)[ok[lo:hi]]
        if len(keep) > 1:
            truth_h = None if p.truth_h is None else p.truth_h[keep]
            segs.append((Trajectory(str(p.seqs[lo]), p.t[keep], p.truth_xy[keep], truth_h),
                         Trajectory(str(p.seqs[lo]), p.t[keep], p.est[keep], p.head[keep])))
    return segs


def claim_tum(out: str | Path, manifest: Manifest, inputs: Sequence[str | Path | None] = (),
               overwrite: bool = False) -> dict[tuple[str, str], Path]:
    """The files ``track --tum OUT`` will write (the fixes, and the truth where the frames have x,y),
    checked by the write rule before anything is tracked."""
    names = ([str(v) for v in dict.fromkeys(manifest.column("sequence").tolist())]
             if "sequence" in manifest.columns else [""])
    return check_tum_out(out, names, manifest.has_xy, [*inputs, manifest.source, *manifest.files,
                                                       *sample_folders(manifest.source)], overwrite)


def write_tum(files: dict[tuple[str, str], Path], results: list[FrameResult], manifest: Manifest,
              rate: float = 10.0) -> list[Path]:
    """Each sequence's fixes (and truth) as TUM files (:func:`claim_tum`'s)."""
    return write_trajectories(files, trajectories(results, manifest, rate))


def _column(manifest: Manifest, name: str, order: np.ndarray) -> np.ndarray | None:
    if name not in manifest.columns:
        return None
    return np.array([float(v) if is_number(v) else np.nan for v in manifest.column(name)[order]])


def _heading_error(results: list[FrameResult], manifest: Manifest, order: np.ndarray) -> np.ndarray | None:
    """Degrees between each frame's tracked heading and the manifest's ``heading`` (NaN where either is
    missing); None without a ``heading`` column."""
    from placerec.inference.heading import angle_error

    truth = _column(manifest, "heading", order)
    if truth is None:
        return None
    est = np.array([np.nan if r.fix.heading is None else r.fix.heading for r in results], dtype=np.float64)
    return angle_error(est, truth)


def _pct(e: np.ndarray) -> dict[str, float | None]:
    """Mean, median, p95 and max of the finite values (None where there are none)."""
    e = e[np.isfinite(e)]
    if not e.size:
        return {"mean": None, "p50": None, "p95": None, "max": None}
    return {"mean": float(e.mean()), "p50": float(np.percentile(e, 50)), "p95": float(np.percentile(e, 95)),
            "max": float(e.max())}


def _fixes(fixed: np.ndarray, seqs: list[str], kidnaps: np.ndarray
           ) -> tuple[np.ndarray, dict[str, int | None], list[dict[str, Any]], np.ndarray]:
    """(frames after their sequence's first fix, each sequence's first fixed frame, frames to recover
    after each kidnap, each result's frame number within its sequence); the results come one sequence
    after another."""
    n = len(fixed)
    after = np.zeros(n, dtype=bool)
    first_fix: dict[str, int | None] = {}
    seq_pos = np.zeros(n, dtype=np.int64)  # frame number within its sequence
    seq_end = np.zeros(n, dtype=np.int64)  # one past its sequence's last result
    cuts = [0] + [j for j in range(1, n) if seqs[j] != seqs[j - 1]] + [n]
    for a, b in zip(cuts[:-1], cuts[1:]):
        seq_pos[a:b], seq_end[a:b] = np.arange(b - a), b
        hit = np.flatnonzero(fixed[a:b])
        first_fix[seqs[a]] = int(hit[0]) if hit.size else None
        if hit.size:
            after[a + hit[0]:b] = True
    recover = []
    for k in kidnaps:
        hit = np.flatnonzero(fixed[k:seq_end[k]])
        recover.append({"frame": int(seq_pos[k]), "sequence": seqs[k],
                        "frames_to_recover": int(hit[0]) if hit.size else None})
    return after, first_fix, recover, seq_pos


def write_track_report(out_dir: str | Path, report: dict[str, Any], results: list[FrameResult],
                       manifest: Manifest, inputs: Sequence[str | Path | None] = (), overwrite: bool = False) -> Path:
    """``report.json``, ``frames.csv`` and ``trajectory.png`` in ``out_dir`` (atomically)."""
    from placerec.core.io import write_json
    from placerec.data.manifest import write_manifest
    from placerec.evaluation.report import cell_text as _f
    from placerec.evaluation.report import publish_report

    a = report.pop("_arrays")

    def write(tmp: Path) -> None:
        rows = []
        for j, r in enumerate(results):
            f = r.fix
            rows.append({"sequence": r.sequence, "frame": int(a["seq_pos"][j]), "query": r.query,
                         "true_label": a["truth_lab"][j],
                         "x": _f(a["truth_xy"][j, 0]), "y": _f(a["truth_xy"][j, 1]), "label": f.label or "",
                         "est_x": _f(f.x), "est_y": _f(f.y), "est_heading": _f(f.heading),
                         "heading_confidence": _f(f.heading_confidence), "confidence": _f(f.confidence),
                         "lost": int(f.lost),
                         "error_m": _f(a["err"][j]), "single_label": r.single.get("label") or "",
                         "single_error_m": _f(a["s_err"][j]), "track_ms": f"{r.track_ms:.4f}"})
        write_manifest(tmp / "frames.csv", rows, list(rows[0].keys()) if rows else ["frame"])
        if len(results) and np.isfinite(a["truth_xy"]).all():
            from placerec.evaluation.plots import trajectory

            trajectory(tmp / "trajectory.png", [r.sequence for r in results], a)
        write_json(tmp / "report.json", report)

    return publish_report(out_dir, write, inputs, overwrite)


def _evo_line(tr: dict[str, Any] | None) -> list[str]:
    if not tr or tr["ape_m"]["mean"] is None:
        return []
    ape, rpe, rot = tr["ape_m"], tr["rpe_m"], tr["rpe_deg"]
    line = f"evo APE (frames not lost): rmse {ape['rmse']:.2f} m, median {ape['median']:.2f} m, max {ape['max']:.2f} m"
    if rpe["mean"] is not None:
        line += (f"; RPE over {tr['rpe_delta_m']:g} m: {rpe['mean']:.2f} m, {rot['mean']:.1f} deg mean "
                 f"({rpe['pairs']} pairs)")
    return [line]


def format_track_summary(report: dict[str, Any]) -> str:
    t, s = report["tracker"], report["single_image"]

    def pc(v: float | None) -> str:
        return "n/a" if v is None else f"{100 * v:.1f}%"

    def m(v: float | None) -> str:
        return "n/a" if v is None else f"{v:.2f}"

    fixes = [v for v in report["first_fix_frame"].values()]
    rec = [k["frames_to_recover"] for k in report["kidnaps"]]
    lines = [
        f"{report['frames']} frames in {report['sequences']} sequence(s), places = {report['label']}",
        f"{'':26s}{'tracker':>10s}{'single image':>14s}",
        f"{'accuracy':26s}{pc(t['accuracy']):>10s}{pc(s['accuracy']):>14s}",
        f"{'accuracy after first fix':26s}{pc(t['accuracy_after_first_fix']):>10s}"
        f"{pc(s['accuracy_after_first_fix']):>14s}",
        f"{'error p50 / p95 (m)':26s}{m(t['error_m']['p50']) + ' / ' + m(t['error_m']['p95']):>10s}"
        f"{m(s['error_m']['p50']) + ' / ' + m(s['error_m']['p95']):>14s}",
        f"{'within ' + format(report['fix_radius_m'], 'g') + ' m':26s}{pc(t['within_fix_radius']):>10s}"
        f"{pc(s.get('within_fix_radius')):>14s}",
        f"fixed (within it, not lost): {pc(t.get('fixed'))}; lost: {pc(t['lost'])}; "
        f"method {report.get('config', {}).get('method', '?')}",
        "first fix (frames): " + (", ".join("never" if v is None else str(v) for v in fixes) or "n/a"),
        "kidnap recovery (frames): " + (", ".join("never" if v is None else str(v) for v in rec) or "no kidnaps"),
        *_evo_line(report.get("trajectory")),
        f"tracker {m(report['latency_ms']['track_p50'])} ms per frame (p50), "
        f"embedding {m(report['latency_ms']['embed_per_frame'])} ms per frame (batched, start-up included)",
    ]
    return "\n".join(lines)
