"""kNN voting on places (docs/DESIGN.md §6).

Each of the k neighbours votes for its label (cell or section) with a weight that falls
with distance; the label with the largest total wins, its share of the total weight is the
confidence, and the position is the weighted mean of the winning neighbours' x,y. Ties go
to the label whose best neighbour ranks first, so answers are deterministic.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

WEIGHTINGS = ("inverse", "uniform", "softmax")


@dataclass
class Answer:
    """A voted place.

    Attributes:
        label: winning cell/section label (None when unknown or no neighbour).
        x, y: position estimate, metres (NaN when no neighbour has a position).
        confidence: the winner's share of the vote weight, 0..1.
        unknown: True when the nearest neighbour is farther than the threshold (or none).
        votes: total weight per label, for inspection.
        heading: the robot's heading, degrees counter-clockwise from +y (:mod:`placerec.inference.heading`;
            None where it cannot be measured: a perspective camera, a classifier, no reference image).
        heading_confidence: normalised correlation of the aligned polar images, 0..1 (None with no heading).
        heading_relative: the reference had no heading: ``heading`` is the turn relative to it.
    """

    label: str | None
    x: float
    y: float
    confidence: float
    unknown: bool
    votes: dict[str, float] = field(default_factory=dict)
    heading: float | None = None
    heading_confidence: float | None = None
    heading_relative: bool = False

    def to_dict(self) -> dict[str, object]:
        d = asdict(self)
        d.pop("votes")
        for k in ("x", "y"):
            if not np.isfinite(d[k]):
                d[k] = None
        if not d["heading_relative"]:
            d.pop("heading_relative")
        return d


def check_vote_options(k: int, threshold: float | None) -> None:
    """``--k`` and ``--threshold`` of anything that votes over an index's neighbours."""
    from placerec.core.errors import OptionError

    if k < 1:
        raise OptionError(f"--k must be >= 1, got {k}")
    if threshold is not None and not threshold > 0:
        raise OptionError(f"--threshold must be a positive distance, got {threshold}")


def vote_weights(dist: np.ndarray, weighting: str = "inverse", temperature: float = 0.1) -> np.ndarray:
    """Vote weights from squared L2 distances ``[k]``.

    ``inverse``: 1 / (d + 1e-6) with d the L2 distance; ``uniform``: 1; ``softmax``:
    exp(-(d - d_min) / temperature).
    """
    d = np.sqrt(np.maximum(np.asarray(dist, dtype=np.float64), 0.0))
    if weighting == "inverse":
        return 1.0 / (d + 1e-6)
    if weighting == "uniform":
        return np.ones_like(d)
    if weighting == "softmax":
        return np.exp(-(d - d.min()) / temperature) if d.size else d
    raise ValueError(f"unknown weighting {weighting!r}; known: {', '.join(WEIGHTINGS)}")


def vote(ids: np.ndarray, dist: np.ndarray, labels: np.ndarray, xy: np.ndarray,
         weighting: str = "inverse", threshold: float | None = None, weights: np.ndarray | None = None) -> Answer:
    """Vote over one query's neighbours.

    Args:
        ids: ``[k]`` reference ids by rank (-1 = padding, ignored).
        dist: ``[k]`` squared L2 distances.
        labels: ``[N]`` label of every reference.
        xy: ``[N, 2]`` reference positions, metres (NaN allowed).
        threshold: L2 distance above which the nearest neighbour (the smallest of ``dist``) means "unknown
            place".
        weights: ``[k]`` each neighbour's vote, in place of ``weighting``'s of the distances (a re-ranked
            index votes by its candidates' local matches, the order's own key).
    """
    ids, dist = np.asarray(ids), np.asarray(dist)
    valid = (ids >= 0) & ~np.isnan(dist)  # padding, or a broken (NaN) reference vector: no vote
    ids, dist = ids[valid], dist[valid]
    if ids.size == 0:
        return Answer(None, float("nan"), float("nan"), 0.0, True)
    w = vote_weights(dist, weighting) if weights is None else np.maximum(np.asarray(weights, float)[valid], 1e-9)
    lab = labels[ids]
    totals: dict[str, float] = {}
    first_rank: dict[str, int] = {}
    for r, (lb, wi) in enumerate(zip(lab, w)):
        lb = str(lb)
        totals[lb] = totals.get(lb, 0.0) + float(wi)
        first_rank.setdefault(lb, r)
    best = max(totals.values())
    tied = [lb for lb, t in totals.items() if t >= best * (1 - 1e-9)]
    winner = min(tied, key=lambda lb: first_rank[lb])
    conf = totals[winner] / sum(totals.values())
    m = np.array([str(v) == winner for v in lab])
    pts = xy[ids[m]]
    wm = w[m]
    good = np.isfinite(pts).all(1)
    if good.any():
        x, y = (pts[good] * wm[good, None]).sum(0) / wm[good].sum()
    else:
        x = y = float("nan")
    unknown = threshold is not None and float(np.sqrt(max(dist.min(), 0.0))) > threshold  # the nearest (a
    # re-ranked list need not start with it)
    return Answer(None if unknown else winner, float(x), float(y), float(conf), bool(unknown), totals)
