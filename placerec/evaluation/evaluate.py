"""Stage: how well does it localise? recall@k, voted accuracy, metric error, latency
(docs/DESIGN.md §7; ``placerec evaluate``).

A query counts at k when any of its top-k candidates is a positive: same cell, same
section, or within r metres. Queries with no positive anywhere in the map are counted and
reported apart, not folded into recall.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from placerec.core import progress
from placerec.core.errors import OptionError, PlacerecError
from placerec.data.camera import camera_json, resolve_geometry
from placerec.data.manifest import Manifest, read_manifest, sample_folders
from placerec.data.omni import CameraGeometry, ModelOnly
from placerec.evaluation.report import Scored, claim_report, write_report
from placerec.evaluation.viewer import ViewerTarget, open_viewer, record_queries
from placerec.inference.localizer import STAGES, Localizer, QueryResult, usable_rotations
from placerec.inference.options import EmbedOptions
from placerec.inference.vote import Answer

log = logging.getLogger(__name__)

KS = (1, 5, 10, 20)
WITHIN_M = (0.5, 1.0, 2.0)


@dataclass(frozen=True)
class Positives:
    """What makes a reference a correct match: same ``cell``, ``section`` or ``grid:SIZE`` cell, or
    within ``radius:R`` metres."""

    kind: str
    radius: float = 0.0

    @classmethod
    def parse(cls, text: str) -> Positives:
        if text in ("cell", "section"):
            return cls(text)
        if text.startswith("grid:"):
            from placerec.data.grid import Grid

            try:
                Grid.parse(text)
            except ValueError as e:
                raise OptionError(f"bad --positives: {e}") from None
            return cls(text)
        if text.startswith("radius:"):
            try:
                r = float(text.split(":", 1)[1])
            except ValueError:
                r = -1.0
            if r > 0 and np.isfinite(r):
                return cls("radius", r)
        raise OptionError(f"bad --positives {text!r}: use cell, section, grid:SIZE or radius:R (metres)")


def hits_by_label(cand_labels: np.ndarray, query_labels: np.ndarray) -> np.ndarray:
    """``[Q, K]`` bool: candidate label equals the query's (padding '' never matches)."""
    q = np.asarray(query_labels, dtype=object)[:, None]
    return (cand_labels == q) & (cand_labels != "")


def hits_by_ids(cand_ids: np.ndarray, listed: list[np.ndarray]) -> np.ndarray:
    """``[Q, K]`` bool: candidate id is among the query's listed positive ids (padding -1 never matches)."""
    hits = np.zeros(cand_ids.shape, bool)
    for i, p in enumerate(listed):
        hits[i] = np.isin(cand_ids[i], p) & (cand_ids[i] >= 0)
    return hits


def hits_by_radius(cand_xy: np.ndarray, query_xy: np.ndarray, radius: float) -> np.ndarray:
    """``[Q, K]`` bool: candidate within ``radius`` metres of the query (NaN never matches)."""
    d = np.linalg.norm(cand_xy - query_xy[:, None, :], axis=2)
    return np.nan_to_num(d, nan=np.inf) <= radius


def recall_at_k(hits: np.ndarray, has_positive: np.ndarray, ks: tuple[int, ...] = KS) -> dict[int, float]:
    """Share of queries (with a positive in the map) whose top-k holds a positive.

    Args:
        hits: ``[Q, K]`` bool, candidate j of query i is a positive.
        has_positive: ``[Q]`` bool, the map holds a positive for query i at all.
    """
    cum = np.cumsum(hits, axis=1) > 0
    n = int(has_positive.sum())
    out = {}
    for k in ks:
        kk = min(k, hits.shape[1])
        out[k] = float(cum[has_positive, kk - 1].mean()) if n and kk else float("nan")
    return out


def error_stats(errors: np.ndarray) -> dict[str, float]:
    """Mean, median, p95 and share within 0.5/1/2 m of metric errors (NaN = no estimate, counted as a miss
    in the shares and left out of the averages)."""
    e = np.asarray(errors, dtype=np.float64)
    fin = e[np.isfinite(e)]
    out = {"mean_m": float(fin.mean()) if fin.size else float("nan"),
           "median_m": float(np.median(fin)) if fin.size else float("nan"),
           "p95_m": float(np.percentile(fin, 95)) if fin.size else float("nan"),
           "count": int(fin.size)}
    for r in WITHIN_M:
        out[f"within_{r:g}m"] = float((np.nan_to_num(e, nan=np.inf) <= r).mean()) if e.size else float("nan")
    return out


def latency_stats(timings: list[dict[str, float]]) -> dict[str, dict[str, float]]:
    """p50/p95/mean milliseconds per stage the timings have (a stage a localizer does not run, e.g.
    search for a classifier, is left out, never filled with the total) and in total."""
    if not timings:
        return {}
    out = {}
    for s in (*STAGES, "total"):
        if s != "total" and not all(s in t for t in timings):
            continue
        v = np.array([t[s] if s != "total" else sum(t.values()) for t in timings]) * 1e3
        out[s] = {"p50_ms": float(np.percentile(v, 50)), "p95_ms": float(np.percentile(v, 95)),
                  "mean_ms": float(v.mean())}
    return out


def evaluate_index(
    index_dir: str | Path,
    query_manifest: str | Path,
    positives: str | None = None,
    k: int = 5,
    out_dir: str | Path | None = None,
    options: EmbedOptions = EmbedOptions(),
    weighting: str = "inverse",
    threshold: float | None = None,
    latency_samples: int = 20,
    worst: int = 6,
    split: str | None = None,
    search_params: str | None = None,
    geometry: CameraGeometry | None = None,
    rotations: int | None = None,
    overwrite: bool = False,
    rerun: ViewerTarget | None = None,
    pairs: str | Path | None = None,
) -> dict[str, Any]:
    """Evaluate an index on a labelled query manifest; write a report folder when ``out_dir`` is set
    (a new folder, or an earlier report with ``overwrite``: :func:`claim_report`); with ``rerun``
    record every query for the Rerun viewer (:func:`placerec.evaluation.viewer.record_queries`); with
    ``pairs`` write hloc's retrieval pairs of every query (:mod:`placerec.inference.pairs`).
    ``rotations``: yaw rotations each query is matched at (default: the index's, meta.json).
    ``positives``: default a benchmark folder's own ground truth, else the index's label (``cell``,
    ``section`` or ``grid:S``, what it votes on); given, it is used as it is.

    The queries are cropped with ``geometry``, else the ``camera.json`` beside the query manifest,
    else the index's geometry. Returns the report dict (also written as ``report.json``).
    """
    from placerec.inference.query import IndexLocalizer

    if positives is not None:
        Positives.parse(positives)  # bad options fail before the index and its embedder load
    check_counts(latency_samples)
    claim_report(out_dir, [index_dir, query_manifest, *sample_folders(query_manifest)], overwrite)
    if rerun is not None:
        rerun.claim([index_dir, query_manifest, out_dir], overwrite)
    if pairs is not None:
        from placerec.inference.pairs import claim_pairs

        claim_pairs(pairs, [index_dir, query_manifest, out_dir], overwrite)
    loc = IndexLocalizer(index_dir, k=k, weighting=weighting, threshold=threshold, options=options,
                         search_params=search_params, geometry=geometry, rotations=rotations)
    if options.features is not None and loc.rotations > 1:
        raise OptionError(f"--features {options.features}: holds one unturned vector per image, and {index_dir} "
                          f"matches each query at {loc.rotations} yaw rotations; drop --features, or pass "
                          "--rotations 1 to match the stored vectors as they are")
    from placerec.data.layouts import detect_layout, listed_ids, read_layout

    layout = read_layout(query_manifest) if detect_layout(query_manifest) else None
    listed = None
    if layout is not None:  # a public benchmark's folder: its queries; by default its own ground truth
        manifest = layout.queries.split(split)
        if positives is None and layout.radius is not None:
            positives = f"radius:{layout.radius:g}"
        elif positives is None and layout.positives is not None:
            positives = "listed"
            listed = listed_ids(layout, [str(r.get("path", "")) for r in loc.index.references], str(index_dir))
    else:
        manifest = read_manifest(query_manifest, skip_bad=options.skip_bad).split(split)
    positives = positives or loc.label_kind  # what the index votes on (a section index was scored by cell)
    if (geometry is None and camera_json(manifest).is_file()) or isinstance(geometry, ModelOnly):
        loc.geometry = resolve_geometry(manifest, geometry)  # the queries' own camera, when they say so
        loc.rotations = usable_rotations(loc.rotations, loc.geometry)  # turned only if that camera turns
    shared = warn_if_queries_are_references(manifest, loc.index.references, str(index_dir))
    config = {"index": str(Path(index_dir).resolve()), "queries": str(Path(query_manifest).resolve()),
              "split": split, "positives": positives, "k": k, "weighting": weighting, "threshold": threshold,
              "mode": "retrieval", "rotations": loc.rotations, "queries_in_index": shared, "label": loc.label_kind,
              "model": loc.index.meta["model"]["spec"],
              "backend": "torch-bf16" if loc.options.bf16 else loc.options.backend}
    return evaluate(loc, manifest, positives, config, out_dir, latency_samples, worst, str(index_dir), listed,
                    inputs=[index_dir, query_manifest], overwrite=overwrite, skip_bad=options.skip_bad, rerun=rerun,
                    pairs=pairs)


def evaluate_checkpoint(
    checkpoint: str | Path,
    query_manifest: str | Path,
    positives: str | None = None,
    k: int = 5,
    out_dir: str | Path | None = None,
    options: EmbedOptions = EmbedOptions(),
    latency_samples: int = 20,
    split: str | None = None,
    rotations: int = 1,
    geometry: CameraGeometry | None = None,
    overwrite: bool = False,
    rerun: ViewerTarget | None = None,
) -> dict[str, Any]:
    """Evaluate a ``classify`` checkpoint (top-k places as candidates) or a ``regress`` checkpoint
    (metric error, mean L1 per coordinate) on a labelled query manifest, without an index."""
    from placerec.inference.predict import CheckpointLocalizer

    check_counts(latency_samples)
    claim_report(out_dir, [checkpoint, query_manifest, *sample_folders(query_manifest)], overwrite)
    if rerun is not None:
        rerun.claim([checkpoint, query_manifest, out_dir], overwrite)
    loc = CheckpointLocalizer(checkpoint, k=k, options=options, rotations=rotations, geometry=geometry)
    manifest = read_manifest(query_manifest, skip_bad=options.skip_bad).split(split)
    if isinstance(geometry, ModelOnly):
        loc.geometry = resolve_geometry(manifest, geometry)
    kind = positives or loc.label_kind
    config = {"checkpoint": str(Path(checkpoint).resolve()), "queries": str(Path(query_manifest).resolve()),
              "split": split, "positives": kind, "k": k, "mode": loc.mode, "label": loc.label_kind,
              "rotations": rotations}
    return evaluate(loc, manifest, kind, config, out_dir, latency_samples, 0, str(checkpoint),
                    inputs=[checkpoint, query_manifest], overwrite=overwrite, skip_bad=options.skip_bad, rerun=rerun)


def evaluate(loc: Localizer, manifest: Manifest, positives: str, config: dict[str, Any],
             out_dir: str | Path | None = None, latency_samples: int = 20, worst: int = 6,
             source: str = "", listed: list[np.ndarray] | None = None, inputs: Sequence[str | Path] = (),
             overwrite: bool = False, skip_bad: bool = False, rerun: ViewerTarget | None = None,
             pairs: str | Path | None = None) -> dict[str, Any]:
    """Evaluate any :class:`~placerec.inference.localizer.Localizer` on a labelled manifest: recall@k of its
    ranked candidates, accuracy and metric error of its answers (:func:`score`), latency at batch 1; the
    report folder (:func:`placerec.evaluation.report.write_report`) when ``out_dir`` is set. ``listed``:
    per query, the reference ids that are its positives (a benchmark's ground truth; ``positives`` is
    then ``"listed"``). ``rerun``: record every query for the Rerun viewer (claimed by the caller)."""
    check_counts(latency_samples)
    scored = score(loc, manifest, positives, config, source, listed, skip_bad)
    if pairs is not None:  # claimed by the caller
        from placerec.inference.pairs import write_pairs

        src = Path(scored.manifest.source)
        write_pairs(pairs, loc, scored.results, query_root=src if src.is_dir() else src.parent)
    with open_viewer(rerun, f"placerec evaluate {source}") as viewer:
        if viewer is not None:
            record_queries(viewer, loc, scored.manifest, scored.results, int(config.get("k", 5)),
                           scored.report["_per_query"]["correct"])
    return finish(loc, scored, out_dir, latency_samples, worst, inputs, overwrite)


def finish(loc: Localizer, scored: Scored, out_dir: str | Path | None, latency_samples: int, worst: int = 6,
           inputs: Sequence[str | Path] = (), overwrite: bool = False) -> dict[str, Any]:
    """The latency of ``latency_samples`` queries added to a scored evaluation, and its report folder
    (``worst``: queries shown beside their nearest references, image indexes only); returns the report."""
    scored.report["latency"] = latency(loc, scored.manifest, latency_samples)
    if out_dir is not None:
        write_report(out_dir, scored, worst if loc.mode == "retrieval" and loc.inputs == "images" else 0,
                     inputs=inputs, overwrite=overwrite)
    else:
        scored.report.pop("_per_query")
    return scored.report


def score(loc: Localizer, manifest: Manifest, positives: str, config: dict[str, Any], source: str = "",
          listed: list[np.ndarray] | None = None, skip_bad: bool = False) -> Scored:
    """Answer every query of ``manifest`` and score the answers (see :func:`evaluate`)."""
    pos = Positives.parse(positives) if listed is None else Positives("listed")
    if pos.kind == "radius" and not manifest.has_xy:
        raise PlacerecError(f"{manifest.source}: --positives radius needs x,y columns; add them or use cell")
    if pos.kind == "radius" and loc.mode != "regress" and not np.isfinite(loc.place_xy).all():
        raise PlacerecError(f"{source}: some references have no x,y; --positives radius needs them")
    results, ok = loc.locate(manifest, max(max(KS), config.get("k", 5)), skip_bad, use_cache=True)
    if not ok.all():
        manifest = manifest.subset(np.flatnonzero(ok))
        listed = None if listed is None else [listed[i] for i in np.flatnonzero(ok)]
    q_xy = manifest.xy()
    if loc.mode == "regress" and positives != loc.label_kind:
        log.warning("--positives %s is ignored for a regress model: it answers x,y, not ranked places; see the "
                    "position error", positives)
    hits, has_pos = _hits(loc, manifest, q_xy, results, pos, listed, source)
    vote_labels, vote_truth = _vote_truth(manifest, loc)
    report = summarise(hits=hits, has_pos=has_pos, answers=[r.answer for r in results], vote_truth=vote_truth,
                       q_xy=q_xy, config=config, ranked=loc.mode != "regress")
    if loc.mode == "regress":
        report["error"]["l1_m"] = float(np.nanmean(np.abs(report["_per_query"]["est"] - q_xy)))
        report["recall"] = {}
        report["queries_without_positive"] = 0
    by_radius = recall_by_radius(results, loc, q_xy) if loc.mode != "regress" else {}
    if by_radius:
        report["recall_radius"] = by_radius
    heading = heading_errors(manifest, results)
    if heading:
        report["heading"] = heading
    return Scored(report, manifest, results, hits, has_pos, vote_labels, vote_truth)


def heading_errors(manifest: Manifest, results: list[QueryResult]) -> dict[str, Any] | None:
    """Median, p95 and share within 5 and 15 degrees of the answers' heading errors, over every query with a
    true ``heading`` and a measured one in the map's frame (right place or not); None where there are none
    (no ``heading`` column, or no answer measured one)."""
    from placerec.inference.heading import angle_error

    if "heading" not in manifest.columns:
        return None
    truth, est, conf = [], [], []
    for row, r in zip(manifest.rows, results):
        h = r.answer.heading
        try:
            t = float(row["heading"])
        except (TypeError, ValueError):
            continue
        if h is None or r.answer.heading_relative or not np.isfinite(t):
            continue
        truth.append(t)
        est.append(h)
        conf.append(r.answer.heading_confidence or 0.0)
    if not truth:
        return None
    e = angle_error(np.array(est), np.array(truth))
    return {"queries": len(e), "median_deg": float(np.median(e)), "p95_deg": float(np.percentile(e, 95)),
            "within_5deg": float((e <= 5).mean()), "within_15deg": float((e <= 15).mean()),
            "mean_confidence": float(np.mean(conf))}


def _hits(loc: Localizer, manifest: Manifest, q_xy: np.ndarray, results: list[QueryResult], pos: Positives,
          listed: list[np.ndarray] | None, source: str) -> tuple[np.ndarray, np.ndarray]:
    """(``hits [Q, K]``, ``has_pos [Q]``) of ranked results under ``pos`` (none for a regressor)."""
    if loc.mode == "regress":
        return np.zeros((len(manifest), 1), bool), np.zeros(len(manifest), bool)
    if pos.kind == "radius":
        hits = hits_by_radius(np.stack([r.xy for r in results]) if results else np.zeros((0, 1, 2)), q_xy, pos.radius)
        return hits, any_within(loc.place_xy, q_xy, pos.radius)
    if listed is not None:
        hits = hits_by_ids(np.stack([r.ids for r in results]) if results else np.zeros((0, 1), np.int64), listed)
        return hits, np.array([len(p) > 0 for p in listed], bool)
    places = loc.place_labels(pos.kind)
    q_labels = manifest.labels(pos.kind)
    cand_labels = np.stack([r.labels for r in results]) if results else np.zeros((0, 1), dtype=object)
    if pos.kind != loc.label_kind:  # an index voting on cells, scored on sections: relabel the candidates
        ids = np.stack([r.ids for r in results])
        cand_labels = np.where(ids >= 0, places[np.maximum(ids, 0)], "")
    has_pos = np.isin(q_labels, list(set(places.tolist())))
    if (loc.mode == "classify" or loc.inputs == "readings") and len(q_labels) and not has_pos.any():
        raise PlacerecError(
            f"{manifest.source}: none of its {pos.kind} labels (e.g. {q_labels[0]}) is among the "
            f"{len(set(places.tolist()))} {'classes' if loc.mode == 'classify' else 'places'} of {source} (e.g. "
            f"{places[0]}); evaluate it on data labelled like its training set or references")
    return hits_by_label(cand_labels, q_labels), has_pos


def latency(loc: Localizer, manifest: Manifest, samples: int) -> dict[str, Any]:
    """Milliseconds per stage of ``samples`` queries spread over the manifest, each alone at batch 1."""
    n = min(samples, len(manifest))
    picks: list[int] = np.linspace(0, len(manifest) - 1, n).round().astype(int).tolist() if n else []
    timings = [loc.locate_timed(manifest, i).timings for i in progress.track(picks, desc="timing queries")]
    return {**latency_stats(timings), "samples": int(n)}


def warn_if_queries_are_references(manifest: Manifest, references: list[dict[str, str]], source: str) -> int:
    """How many queries are references of the index (the same files); warned about: a query that is its
    own reference finds itself at distance 0, and its recall says nothing."""
    refs = {str(r.get("path", "")) for r in references}
    shared = sum(str(f) in refs for f in manifest.files)
    if shared:
        log.warning("%d of %d queries are reference images (or rows) of %s: their recall is trivially "
                    "high; evaluate on rows the index does not hold (e.g. build with --split train, evaluate "
                    "with --split test)", shared, len(manifest.files), source)
    return shared


def recall_by_radius(results: list[Any], loc: Localizer, q_xy: np.ndarray,
                     radii: tuple[float, ...] = WITHIN_M) -> dict[str, dict[str, float]]:
    """recall@k with positives = the references within each radius (metres) of the query's true
    position, beside whatever ``--positives`` scores: ``{"0.5": {"1": r1, "5": r5, ...}, ...}``.
    Empty where the queries or the references have no x,y."""
    ok = np.isfinite(q_xy).all(axis=1)
    if not results or not ok.any() or not np.isfinite(loc.place_xy).all():
        return {}
    cand_xy = np.stack([r.xy for r in results])[ok]
    out: dict[str, dict[str, float]] = {}
    for r in radii:
        has = any_within(loc.place_xy, q_xy[ok], r)
        rec = recall_at_k(hits_by_radius(cand_xy, q_xy[ok], r), has)
        out[f"{r:g}"] = {**{str(k): v for k, v in rec.items()}, "queries": int(has.sum())}
    return out


def check_counts(latency_samples: int) -> None:
    if latency_samples < 0:
        raise OptionError(f"--latency-samples must be >= 0, got {latency_samples}")


def _vote_truth(manifest: Manifest, loc: Localizer) -> tuple[np.ndarray, np.ndarray]:
    """(every label the localizer can answer, sorted; each query's true label or "")."""
    if loc.mode == "regress":
        return np.array([], dtype=object), np.array([""] * len(manifest), dtype=object)
    try:
        truth = manifest.labels(loc.label_kind)
    except PlacerecError:
        truth = np.array([""] * len(manifest), dtype=object)
    return np.array(sorted(set(loc.place_labels(loc.label_kind).tolist())), dtype=object), truth


def any_within(ref_xy: np.ndarray, q_xy: np.ndarray, r: float) -> np.ndarray:
    from sklearn.neighbors import KDTree

    tree = KDTree(ref_xy)
    d, _ = tree.query(q_xy, k=1)
    return d[:, 0] <= r


def summarise(hits: np.ndarray, has_pos: np.ndarray, answers: list[Answer], vote_truth: np.ndarray,
              q_xy: np.ndarray, config: dict[str, Any], ranked: bool = True) -> dict[str, Any]:
    """Recall, accuracy and metric error of a set of answered queries, as a report dict (``ranked``:
    the answers come with ranked candidates, so recall is scored)."""
    rec = recall_at_k(hits, has_pos)
    if ranked and len(has_pos) and not has_pos.any():
        log.warning("none of the %d queries has a positive in the map (%s): recall cannot be scored; check "
                    "that the queries and the index describe the same places, or choose other --positives",
                    len(has_pos), config.get("positives"))
    pred = np.array([a.label if a.label is not None else "" for a in answers], dtype=object)
    est = np.array([[a.x, a.y] for a in answers], dtype=np.float64)
    labelled = vote_truth != ""
    correct = (pred == vote_truth) & labelled
    err = np.linalg.norm(est - q_xy, axis=1) if np.isfinite(q_xy).any() else np.full(len(answers), np.nan)
    return {
        "config": config,
        "queries": int(len(answers)),
        "queries_without_positive": int((~has_pos).sum()),
        "recall": {str(k): v for k, v in rec.items()},
        "accuracy": float(correct[labelled].mean()) if labelled.any() else float("nan"),
        "unknown": int(sum(a.unknown for a in answers)),
        "mean_confidence": float(np.mean([a.confidence for a in answers])) if answers and ranked else float("nan"),
        "error": error_stats(err if np.isfinite(q_xy).any() else np.zeros(0)),  # no truth: nulls, not 0%
        "_per_query": {"pred": pred, "est": est, "err": err, "correct": correct},
    }


def format_summary(report: dict[str, Any]) -> str:
    """The recall@k table and localisation summary as plain text."""
    lines = []
    rec = report["recall"]
    if rec and all(v is None or not np.isfinite(v) for v in rec.values()):
        lines.append(f"recall@k  n/a: none of the {report['queries']} queries has a positive in the map")
    elif rec:
        lines.append("recall@k  " + "  ".join(f"@{k}: {100 * v:5.1f}%" for k, v in rec.items()))
    for r, rr in (report.get("recall_radius") or {}).items():
        n = rr.get("queries", 0)
        if not n:
            lines.append(f"within {r} m  n/a: no query has a reference within {r} m")
            continue
        lines.append(f"within {r} m  " + "  ".join(f"@{k}: {100 * v:5.1f}%" for k, v in rr.items()
                                                  if k != "queries" and v is not None and np.isfinite(v))
                     + (f"  (the {n} of {report['queries']} queries with a reference within {r} m)"
                        if n < report["queries"] else ""))
    e = report["error"]
    if report["accuracy"] is not None and np.isfinite(report["accuracy"]):
        lines.append(f"voted accuracy: {100 * report['accuracy']:.1f}%   unknown: {report['unknown']}   "
                     f"mean confidence: {report['mean_confidence']:.2f}")
    if "l1_m" in e:
        lines.append(f"mean L1 per coordinate: {e['l1_m']:.3f} m")
    if e["count"]:
        lines.append(f"position error: mean {e['mean_m']:.3f} m  median {e['median_m']:.3f} m  p95 {e['p95_m']:.3f} m  "
                     + "  ".join(f"<={r:g} m: {100 * e[f'within_{r:g}m']:.1f}%" for r in WITHIN_M))
    h = report.get("heading")
    if h:
        lines.append(f"heading error: median {h['median_deg']:.1f} deg  p95 {h['p95_deg']:.1f} deg  "
                     f"<=5 deg: {100 * h['within_5deg']:.1f}%  <=15 deg: {100 * h['within_15deg']:.1f}% "
                     f"({h['queries']} queries with a heading)")
    lines.append(f"queries: {report['queries']} ({report['queries_without_positive']} without a positive in the map)")
    lat = report.get("latency") or {}
    if "total" in lat:
        lines.append("latency p50/p95 ms: " + "  ".join(
            f"{s} {lat[s]['p50_ms']:.1f}/{lat[s]['p95_ms']:.1f}" for s in (*STAGES, "total") if s in lat))
    return "\n".join(lines)
