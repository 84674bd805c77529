"""The one report writer: a report folder is claimed by the write rule (:func:`claim_report`), filled
in a temporary folder and published whole (:func:`publish_report`). ``evaluate`` (images and sensors)
writes ``report.json``, ``per_query.csv`` and its plots through :func:`write_report`; ``evaluate
--track`` writes ``frames.csv`` and its trajectory through :func:`publish_report` too."""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from placerec.core.errors import OptionError
from placerec.core.io import atomic_dir, write_json
from placerec.core.outputs import REPORT, claim
from placerec.data.manifest import Manifest, write_manifest
from placerec.index.store import is_index_dir
from placerec.inference.localizer import QueryResult
from placerec.inference.vote import Answer


@dataclass
class Scored:
    """A localizer's answers to a labelled manifest, scored: the report and what its files are made of.

    ``manifest``: the rows that could be used; ``hits [Q, K]``: candidate j of query i is a positive;
    ``has_pos [Q]``: the map holds a positive for query i; ``vote_truth [Q]``: each query's true label
    ("" unknown) among ``vote_labels``, every label the localizer can answer."""

    report: dict[str, Any]
    manifest: Manifest
    results: list[QueryResult]
    hits: np.ndarray
    has_pos: np.ndarray
    vote_labels: np.ndarray
    vote_truth: np.ndarray

    @property
    def answers(self) -> list[Answer]:
        return [r.answer for r in self.results]


def write_report(out_dir: str | Path, scored: Scored, worst: int = 6, inputs: Sequence[str | Path] = (),
                 overwrite: bool = False) -> Path:
    """``report.json``, ``per_query.csv`` and PNG plots of a scored evaluation in ``out_dir``; ``worst``:
    how many of the worst queries to show beside their nearest references (image indexes only)."""
    return publish_report(out_dir, lambda tmp: _write_report_files(tmp, scored, worst), inputs, overwrite)


def claim_report(out_dir: str | Path | None, inputs: Sequence[str | Path | None], overwrite: bool) -> None:
    """The write-safety rule (:func:`placerec.core.outputs.claim`) for a report folder: new or empty, or
    an earlier placerec report holding only report files (replaced whole with ``overwrite``); never
    an input, never inside an index directory."""
    if out_dir is None:
        return
    out = Path(out_dir)
    for d in (out, *out.resolve().parents):
        if is_index_dir(d):
            raise OptionError(f"--out {out}: is (or lies inside) the index directory {d}; write the report to a "
                              "folder of its own")
    claim(out, REPORT, inputs, overwrite)


def publish_report(out_dir: str | Path, write: Callable[[Path], None], inputs: Sequence[str | Path | None] = (),
                   overwrite: bool = False) -> Path:
    """Write a report folder whole or not at all: ``write(tmp)`` fills a temporary folder, which then
    replaces ``out_dir`` in one step (:func:`placerec.core.io.atomic_dir`: no file of an earlier report of
    another kind is left behind, and its permissions are kept), after :func:`claim_report`."""
    claim_report(out_dir, inputs, overwrite)
    with atomic_dir(out_dir) as tmp:
        write(tmp)
    return Path(out_dir)


def _write_report_files(out: Path, scored: Scored, worst: int) -> None:
    from placerec.evaluation import plots

    report, manifest, results, hits, has_pos = scored.report, scored.manifest, scored.results, scored.hits, \
        scored.has_pos
    vote_truth, q_xy, answers = scored.vote_truth, manifest.xy(), scored.answers
    pq = report.pop("_per_query")
    first = np.where(hits.any(1), hits.argmax(1) + 1, 0)
    rows = []
    for i, a in enumerate(answers):
        rows.append({
            "query": str(manifest.files[i]), "true_label": vote_truth[i],
            "x": cell_text(q_xy[i, 0]), "y": cell_text(q_xy[i, 1]), "pred_label": pq["pred"][i],
            "est_x": cell_text(pq["est"][i, 0]), "est_y": cell_text(pq["est"][i, 1]),
            "confidence": cell_text(a.confidence),
            "est_heading": cell_text(a.heading), "heading_confidence": cell_text(a.heading_confidence),
            "unknown": int(a.unknown), "correct": int(pq["correct"][i]), "error_m": cell_text(pq["err"][i]),
            "first_positive_rank": int(first[i]), "has_positive": int(has_pos[i]),
            "top1": (results[i].neighbors[0].get("path") or "") if results[i].neighbors else "",
        })
    write_manifest(out / "per_query.csv", rows, list(rows[0].keys()) if rows else ["query"])
    if has_pos.any():
        plots.recall_curve(out / "recall_at_k.png", hits, has_pos)
    if np.isfinite(pq["err"]).any():
        plots.error_histogram(out / "error_histogram.png", pq["err"])
    if (vote_truth != "").any():
        plots.confusion(out / "confusion.png", vote_truth, pq["pred"], scored.vote_labels)
    if len(results) and worst > 0:
        err = np.nan_to_num(pq["err"], nan=np.inf)
        order = np.lexsort((-err, pq["correct"].astype(int)))[:worst]
        plots.worst_queries(out / "worst_queries.png", [results[i] for i in order],
                            [vote_truth[i] for i in order])
    write_json(out / "report.json", report)


def cell_text(v: float | None) -> str:
    return "" if v is None or not np.isfinite(v) else f"{v:.4f}"
