"""Task ``adapt``: a retrieval embedding learnt from unlabelled drives, by their order alone.

A robot that has driven its site knows, without any position label, which of its frames were
taken close together: those a moment apart in one drive (``timestamp`` or file order), or, where
the drive has wheel odometry, those whose odometry positions lie within ``pos_m`` metres of each
other less than ``max_gap_s`` seconds apart (a place passed again on the way back). Frames of one
drive whose odometry lies ``neg_m`` or more apart are different places. Nothing is assumed about
frames of different drives (a warehouse robot passes the same aisle every day), so no pair across
drives is used.

A batch is built from one drive: ``P`` anchors that are pairwise different places, each with
``K - 1`` of its positives, labelled by group. Every pair inside a group is then a positive and
every pair across groups a negative by the rules above (the groups' members lie within ``pos_m``
of their anchors, and the anchors ``neg_m`` apart), so any label-based metric-learning loss and
miner applies: pytorch-metric-learning's batch-hard triplets (``triplet``, the same loss as
``placerec train --task embed --embed-loss triplet``) or its multi-similarity loss and miner
(``ms``), both mined in the current embedding.

Drives of other days do pass the same places, and only those pairs teach what changes from day to
day (light, boxes moved). So revisits across drives are mined in the embedding
(:func:`mine_revisits`): a frame matches a frame of another drive when the stretches of
``window`` frames around them match better, by a ``ratio``, than any other stretch of that drive,
and the match is mutual: sequence matching in the manner of SeqSLAM, which on the built-in drives
finds 5,900 matches of 3,300 frames, 99% of them within 0.5 m (docs/RESULTS.md §7). A group's
positives are then half its anchor's matches in other drives, half its neighbours in its own.

What it cannot know: without odometry, a place passed twice in one drive is a negative of itself
when the passes lie ``neg_s`` seconds apart (say so with odometry columns); odometry drift over
``max_gap_s`` seconds bounds how far back a revisit is trusted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import torch

from placerec.core.errors import OptionError, PlacerecError
from placerec.data.manifest import Manifest
from placerec.training.tasks.labelled import LabelledTask

LOSSES = ("triplet", "ms")


@dataclass(frozen=True)
class PairRules:
    """Which frames of one drive are the same place (positives) and which are not (negatives).

    Attributes:
        pos_m: odometry distance of a positive, metres (drives with odometry).
        neg_m: odometry distance from which two frames are different places, metres.
        pos_s: time apart of a positive without odometry, seconds.
        neg_s: time apart from which two frames are different places without odometry, seconds.
        max_gap_s: with odometry, positives lie at most this far apart in time (drift).
        max_turn_deg: with an odometry heading, positives face within this many degrees of each
            other (a place passed the other way round is the same place, but its picture is turned:
            learning that invariance is the yaw augmentation's job, and costs discrimination).
    """

    pos_m: float = 0.3
    neg_m: float = 1.0
    pos_s: float = 0.5
    neg_s: float = 10.0
    max_gap_s: float = 60.0
    max_turn_deg: float = 45.0

    def __post_init__(self) -> None:
        if not 0 < self.pos_m < self.neg_m or not 0 < self.pos_s < self.neg_s or self.max_gap_s <= 0:
            raise OptionError("adaptation pairs need 0 < --pos-m < --neg-m, 0 < --pos-s < --neg-s and --max-gap-s > 0; "
                              f"got {self.pos_m}, {self.neg_m}, {self.pos_s}, {self.neg_s}, {self.max_gap_s}")


@dataclass
class Drive:
    """One drive's rows (manifest indices, in time order), their times (s) and odometry path (m, or None)."""

    rows: np.ndarray
    t: np.ndarray
    xy: np.ndarray | None
    heading: np.ndarray | None = None

    def relations(self, rules: PairRules, margin: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """``[n, n]`` boolean positives (self excluded) and negatives of this drive's frames; with
        ``margin``, negatives farther apart by two positive radii (anchors of different groups,
        so that any two of their positives are negatives too)."""
        dt = np.abs(self.t[:, None] - self.t[None])
        if self.xy is not None:
            d = np.hypot(*(self.xy[:, None, :] - self.xy[None, :, :]).transpose(2, 0, 1))
            pos = (d <= rules.pos_m) & (dt <= rules.max_gap_s)
            neg = d >= rules.neg_m + (2 * rules.pos_m if margin else 0.0)
            if self.heading is not None:
                turn = np.abs((self.heading[:, None] - self.heading[None] + 180.0) % 360.0 - 180.0)
                pos &= turn <= rules.max_turn_deg
        else:
            pos = dt <= rules.pos_s
            neg = dt >= rules.neg_s + (2 * rules.pos_s if margin else 0.0)
        np.fill_diagonal(pos, False)
        return pos, neg


def odometry_path(manifest: Manifest, rows: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None]:
    """``[n, 2]`` positions (m) and ``[n]`` headings (degrees) of ``rows`` in their drive's own
    odometry frame, integrated from the manifest's odometry columns
    (:func:`placerec.tracking.track.motions`); None where the odometry has no positions or no heading."""
    from placerec.data.sequences import motions

    ms = motions(manifest.subset(rows))
    if ms[-1].frame == "none" if len(ms) > 1 else True:
        return None, None
    xy, heading = np.zeros((len(rows), 2)), np.zeros(len(rows))
    for i, m in enumerate(ms):
        if i == 0:
            continue
        h = heading[i - 1]
        if m.frame == "robot":
            mid = math.radians(h + m.turn / 2)
            c, s_ = math.cos(mid), math.sin(mid)
            step = (-s_ * m.forward - c * m.left, c * m.forward - s_ * m.left)
            h += m.turn
        else:
            step = (m.forward, m.left)
        xy[i], heading[i] = xy[i - 1] + step, h
    return xy, (heading if ms[-1].frame == "robot" else None)


def drives_of(manifest: Manifest) -> list[Drive]:
    """The manifest's drives (``sequence`` column; one drive without it) in time order, with their
    times (``timestamp`` seconds, else 0.1 s per row) and odometry paths."""
    from placerec.data.sequences import sequences_of

    out = []
    for rows in sequences_of(manifest):
        if "timestamp" in manifest.columns:
            t = np.array([float(manifest.rows[i]["timestamp"]) for i in rows])
        else:
            t = np.arange(len(rows)) * 0.1
        out.append(Drive(rows, t - t[0], *odometry_path(manifest, rows)))
    return out


def sequence_scores(d: np.ndarray, window: int) -> np.ndarray:
    """``[n, m]`` mean of the distances ``d[i + k, j + k]`` over ``k`` in ``[-window, window]``
    (the pairs inside both drives): how well the stretch around frame i matches the one around j."""
    kernel = np.eye(2 * window + 1, dtype=np.float32)
    num = cv2.filter2D(d.astype(np.float32), -1, kernel, borderType=cv2.BORDER_CONSTANT)
    cnt = cv2.filter2D(np.ones(d.shape, dtype=np.float32), -1, kernel, borderType=cv2.BORDER_CONSTANT)
    return num / np.maximum(cnt, 1.0)


def mine_revisits(emb: np.ndarray, drives: list[Drive], window: int = 10, ratio: float = 0.7,
                  exclude: int = 10) -> dict[int, list[int]]:
    """Frames of different drives that show the same place, from the embedding ``emb`` (rows:
    manifest rows, L2-normalised): for each frame i of drive A and each other drive B, the frame j
    of B whose stretch matches i's best (:func:`sequence_scores`), kept when that score is below
    ``ratio`` times the best score outside ``exclude`` frames of j and i is also j's best match.
    Returns manifest row -> matched manifest rows (symmetric)."""
    out: dict[int, set[int]] = {}
    for a, da in enumerate(drives):
        for b in range(a + 1, len(drives)):
            db = drives[b]
            if len(da.rows) < 2 * exclude + 2 or len(db.rows) < 2 * exclude + 2:
                continue
            s = sequence_scores(2.0 - 2.0 * emb[da.rows] @ emb[db.rows].T, window)
            j = s.argmin(1)
            best = s[np.arange(len(j)), j]
            cols = np.arange(s.shape[1])
            second = np.array([s[i][np.abs(cols - j[i]) > exclude].min() for i in range(len(j))])
            mutual = s.argmin(0)[j] == np.arange(len(j))
            for i in np.flatnonzero(mutual & (best < ratio * second)):
                ra, rb = int(da.rows[i]), int(db.rows[j[i]])
                out.setdefault(ra, set()).add(rb)
                out.setdefault(rb, set()).add(ra)
    return {k: sorted(v) for k, v in out.items()}


def propagate_revisits(revisits: dict[int, list[int]], drives: list[Drive], reach_m: float = 1.5,
                       tol_m: float = 0.1) -> dict[int, list[int]]:
    """More revisits by odometry: a match of frame i (drive A) with frame j (drive B) pairs every
    frame of A within ``reach_m`` of path length from i with the frame of B as far from j along
    B's path (same sense), where one lies within ``tol_m`` of that. Drives without odometry keep
    their matches. Returns the matches and the new ones (symmetric)."""
    where = {int(r): (k, n) for k, d in enumerate(drives) for n, r in enumerate(d.rows)}
    path: list[np.ndarray | None] = [
        None if d.xy is None else np.r_[0.0, np.cumsum(np.hypot(*np.diff(d.xy, axis=0).T))] for d in drives]
    out = {k: set(v) for k, v in revisits.items()}
    for a_row, matches in revisits.items():
        ka, i = where[a_row]
        sa = path[ka]
        if sa is None:
            continue
        near = np.flatnonzero(np.abs(sa - sa[i]) <= reach_m)
        for b_row in matches:
            kb, j = where[b_row]
            sb = path[kb]
            if sb is None:
                continue
            want = sb[j] + (sa[near] - sa[i])
            jj = np.clip(np.searchsorted(sb, want), 1, len(sb) - 1)
            jj = np.where(np.abs(sb[jj - 1] - want) < np.abs(sb[jj] - want), jj - 1, jj)
            for n, m, w in zip(near, jj, want):
                if abs(sb[m] - w) <= tol_m:
                    ra, rb = int(drives[ka].rows[n]), int(drives[kb].rows[m])
                    out.setdefault(ra, set()).add(rb)
                    out.setdefault(rb, set()).add(ra)
    return {k: sorted(v) for k, v in out.items()}


def group_batches(drives: list[Drive], rules: PairRules, groups: int, per_group: int, n_batches: int,
                  rng: np.random.Generator, revisits: dict[int, list[int]] | None = None, share: float = 0.5
                  ) -> list[list[int]]:
    """``n_batches`` batches of ``groups`` x ``per_group`` manifest rows (group-major), each from one
    drive: anchors pairwise negatives with a margin of two positive radii (so any two frames of
    different groups are negatives), each group the anchor and ``per_group - 1`` of its positives
    (drawn with replacement where it has fewer). With ``revisits`` (:func:`mine_revisits`), a
    ``share`` of a group's positives (rounded up) are its anchor's matches in other drives where it
    has any.
    Drives are drawn in proportion to their length; a drive without ``groups`` mutually distant
    anchors with positives is not used."""
    rel = [(d.relations(rules)[0], d.relations(rules, margin=True)[1]) for d in drives]
    usable = [k for k, (pos, neg) in enumerate(rel) if _max_anchors(pos, neg, groups, rng) >= groups]
    if not usable:
        if all(d.xy is not None for d in drives):
            apart = rules.neg_m + 2 * rules.pos_m
            rule, flag = f"positives within {rules.pos_m:g} m of odometry, anchors {apart:g} m apart", "--neg-m"
        else:
            apart = rules.neg_s + 2 * rules.pos_s
            rule, flag = f"no odometry: positives within {rules.pos_s:g} s, anchors {apart:g} s apart", "--neg-s"
        raise PlacerecError(f"no drive has {groups} frames that are pairwise different places with a positive each "
                            f"({rule}); record longer drives, or lower --groups or {flag}")
    w = np.array([len(drives[k].rows) for k in usable], dtype=np.float64)
    batches = []
    for _ in range(n_batches):
        k = usable[int(rng.choice(len(usable), p=w / w.sum()))]
        pos, neg = rel[k]
        anchors = _anchors(pos, neg, groups, rng)
        rows = drives[k].rows
        batch = []
        for a in anchors:
            p = np.flatnonzero(pos[a])
            cross = (revisits or {}).get(int(rows[a]), [])
            n_cross = min(len(cross), int(np.ceil(share * (per_group - 1)))) if cross else 0
            own = rows[rng.choice(p, per_group - 1 - n_cross, replace=len(p) < per_group - 1 - n_cross)]
            other = rng.choice(cross, n_cross, replace=False) if n_cross else np.zeros(0, dtype=np.int64)
            batch += [int(rows[a]), *map(int, own), *map(int, other)]
        batches.append(batch)
    return batches


def _anchors(pos: np.ndarray, neg: np.ndarray, groups: int, rng: np.random.Generator, tries: int = 20) -> list[int]:
    """Up to ``groups`` frames with a positive each that are pairwise negatives (random greedy)."""
    cand = np.flatnonzero(pos.any(1))
    best: list[int] = []
    for _ in range(tries):
        chosen: list[int] = []
        ok = np.ones(len(pos), dtype=bool)
        for i in rng.permutation(cand):
            if ok[i]:
                chosen.append(int(i))
                ok &= neg[i]
                if len(chosen) == groups:
                    return chosen
        if len(chosen) > len(best):
            best = chosen
    return best


def _max_anchors(pos: np.ndarray, neg: np.ndarray, groups: int, rng: np.random.Generator) -> int:
    return len(_anchors(pos, neg, groups, rng))


def metric_loss(name: str, margin: float = 0.2) -> Any:
    """``(embeddings, labels) -> loss`` of pytorch-metric-learning: ``triplet`` (batch-hard
    triplets, mean over the anchors that have both) or ``ms`` (multi-similarity loss and miner)."""
    from pytorch_metric_learning import distances, losses, miners, reducers

    if name == "triplet":  # Euclidean distances of the embeddings as they are (the embedder normalises them)
        dist = distances.LpDistance(normalize_embeddings=False)
        miner = miners.BatchHardMiner(distance=dist)
        loss = losses.TripletMarginLoss(margin=margin, distance=dist, reducer=reducers.MeanReducer())
    elif name == "ms":
        miner, loss = miners.MultiSimilarityMiner(epsilon=0.1), losses.MultiSimilarityLoss(alpha=2, beta=50, base=0.5)
    else:
        raise OptionError(f"unknown metric-learning loss {name!r}; known: {', '.join(LOSSES)}")

    def fn(emb: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        return loss(emb, labels, miner(emb, labels))

    return fn


def fit_whitening(x: np.ndarray, dim: int, shrink: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """PCA whitening of the rows of ``x`` (L2-normalised features of unlabelled frames): the
    mean ``mu`` and ``[D, dim]`` projection ``P`` such that ``(x - mu) @ P`` has uncorrelated
    components, each scaled by ``1 / (std + shrink)`` (the shrinkage keeps the weakest of them,
    mostly noise, from being blown up). Jegou and Chum, "Negative evidences and co-occurrences in
    image retrieval", ECCV 2012."""
    x = np.asarray(x, dtype=np.float64)
    dim = min(dim, x.shape[1], len(x) - 1)
    mu = x.mean(0)
    xc = x - mu
    # the covariance's eigenvectors: LAPACK's SVD (gesdd) fails to converge on such matrices when
    # denormals are flushed to zero, as placerec does for speed (backends.flush_denormals)
    var, vec = np.linalg.eigh(xc.T @ xc / len(x))
    top = np.argsort(var)[::-1][:dim]
    std = np.sqrt(np.clip(var[top], 0.0, None))
    return mu, vec[:, top] / (std + shrink)


def fit_pair_whitening(x: np.ndarray, pairs: np.ndarray, dim: int, reg: float = 0.3
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Whitening learnt from matching pairs (Radenovic, Tolias and Chum, "Fine-tuning CNN image
    retrieval with no human annotation", TPAMI 2018, section 4): the mean ``mu`` and ``[D, dim]``
    projection ``P`` that first whiten the covariance ``S`` of the differences ``x[i] - x[j]``
    over ``pairs`` (frames of one place: what varies between them is nuisance, and is shrunk), then
    rotate to the principal components of the data so whitened, keeping the ``dim`` strongest (what
    varies across the site most, relative to the nuisance). ``reg`` adds that share of ``S``'s mean
    eigenvalue to its diagonal (a few thousand pairs estimate a 1,280-dimensional ``S`` poorly)."""
    x = np.asarray(x, dtype=np.float64)
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    if len(pairs) == 0:
        raise ValueError("no pairs to learn a whitening from")
    mu = x.mean(0)
    df = x[pairs[:, 0]] - x[pairs[:, 1]]
    s = df.T @ df / len(df)
    s += reg * np.trace(s) / len(s) * np.eye(len(s))
    var, vec = np.linalg.eigh(s)  # eigh, not SVD: see fit_whitening
    p1 = vec / np.sqrt(np.clip(var, 1e-12, None))  # S^(-1/2), up to a rotation
    z = (x - mu) @ p1
    var2, vec2 = np.linalg.eigh(z.T @ z / len(z))
    top = np.argsort(var2)[::-1][: min(dim, x.shape[1])]
    return mu, p1 @ vec2[:, top]


def positive_pairs(drives: list[Drive], rules: PairRules, revisits: dict[int, list[int]] | None = None
                   ) -> np.ndarray:
    """``[n, 2]`` manifest rows of frames of one place: positives within each drive by
    :meth:`Drive.relations`, and ``revisits`` across drives (each pair once)."""
    out = []
    for d in drives:
        pos, _ = d.relations(rules)
        i, j = np.nonzero(np.triu(pos, 1))
        out.append(np.stack([d.rows[i], d.rows[j]], 1))
    if revisits:
        out.append(np.array([(a, b) for a, bs in revisits.items() for b in bs if a < b], dtype=np.int64).reshape(-1, 2))
    return np.concatenate(out).astype(np.int64) if out else np.zeros((0, 2), np.int64)


class AdaptTask(LabelledTask):
    """The training loop's view of adaptation: batches from :func:`group_batches`, the labels of a
    batch its group numbers. The checkpoint is an ordinary ``embed`` checkpoint (no head)."""

    kind = "embed"
    monitor = "val_loss"
    mode = "min"
    pooling = "gem"

    def setup(self, drives: list[Drive], val_drives: list[Drive], rules: PairRules, groups: int, per_group: int,
              loss: str, revisits: dict[int, list[int]] | None = None, share: float = 0.5,
              remine: Any = None) -> None:
        """``remine``: a callable (embedder -> revisits) run before every epoch after the first, so
        that the revisits follow the embedding as it learns (None: mined once, before training)."""
        self.name = "adapt"
        self.drives, self.val_drives, self.rules, self.revisits = drives, val_drives, rules, revisits
        self.share, self.remine = share, remine
        self.groups, self.per_group = groups, per_group
        self.loss_fn = metric_loss(loss)
        n = sum(len(d.rows) for d in drives)
        self.n_batches = max(1, n // (groups * per_group))
        if not val_drives:
            self.monitor = None  # type: ignore[assignment]
        else:
            rng = np.random.default_rng([self.optim.seed, 11])
            n_val = max(2, min(16, sum(len(d.rows) for d in val_drives) // (groups * per_group)))
            self.val_batches = group_batches(val_drives, rules, groups, per_group, n_val, rng)

    def batch_labels(self, n: int) -> torch.Tensor:
        return torch.arange(n) // self.per_group

    def order(self, epoch: int) -> list[int]:
        if self.remine is not None and epoch > 0:
            self.revisits = self.remine(self.net.embedder)
        rng = np.random.default_rng([self.optim.seed, epoch, 5])
        return [i for b in group_batches(self.drives, self.rules, self.groups, self.per_group, self.n_batches, rng,
                                         self.revisits, self.share) for i in b]

    freeze_bn = True  # batch statistics of one drive (one day's light) are not the site's: keep ImageNet's

    def step(self, batch: Any) -> tuple[torch.Tensor, dict[str, float]]:
        x, _rows = batch
        if self.freeze_bn:
            for m in self.net.modules():
                if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                    m.eval()
        return self.loss_fn(self.forward(x), self.batch_labels(len(x))), {"n": len(x)}

    def validate(self, epoch: int) -> dict[str, float]:
        if not self.drives or self.monitor is None:
            return {}
        losses = []
        for b in self.val_batches:
            emb, _ = self.outputs(np.array(b), self.net.embedder)
            losses.append(float(self.loss_fn(emb, self.batch_labels(len(b)))))
        return {"loss": float(np.mean(losses))}

    def title(self) -> str:
        return f"adapt ({self.net.embedder.config.backbone}, init {self.net.embedder.config.init})"
