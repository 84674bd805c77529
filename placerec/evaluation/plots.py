"""PNG plots for reports (matplotlib, Agg backend, written atomically)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from placerec.core.figures import plt, save_figure
from placerec.core.io import atomic_path, tag_figure
from placerec.data.manifest import natural_key


def recall_curve(path: str | Path, hits: np.ndarray, has_pos: np.ndarray) -> Path:
    """recall@k for k = 1..K."""
    cum = np.cumsum(hits, axis=1) > 0
    ks = np.arange(1, hits.shape[1] + 1)
    rec = cum[has_pos].mean(0) if has_pos.any() else np.zeros(len(ks))
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot(ks, 100 * rec, marker="o", ms=3)
    ax.set_xlabel("k")
    ax.set_ylabel("recall@k (%)")
    ax.set_ylim(0, 101)
    ax.grid(alpha=0.3)
    ax.set_title(f"recall@k ({int(has_pos.sum())} queries)")
    return save_figure(fig, path)


def error_histogram(path: str | Path, errors: np.ndarray) -> Path:
    e = errors[np.isfinite(errors)]
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.hist(e, bins=40, color="tab:blue")
    for r in (0.5, 1.0, 2.0):
        ax.axvline(r, color="grey", ls="--", lw=0.8)
    ax.set_xlabel("position error (m)")
    ax.set_ylabel("queries")
    ax.set_title(f"median {np.median(e):.2f} m, p95 {np.percentile(e, 95):.2f} m" if e.size else "no estimates")
    return save_figure(fig, path)


def confusion(path: str | Path, truth: np.ndarray, pred: np.ndarray, labels: np.ndarray) -> Path:
    """Confusion matrix of voted labels (rows: true, columns: predicted; labels in natural order)."""
    labs = sorted(set(labels.tolist()) | set(t for t in truth.tolist() if t), key=natural_key)
    pos = {lab: i for i, lab in enumerate(labs)}
    m = np.zeros((len(labs), len(labs)), dtype=np.int64)
    for t, p in zip(truth, pred):
        if t in pos and p in pos:
            m[pos[t], pos[p]] += 1
    size = min(10, 3 + len(labs) * 0.25)
    fig, ax = plt.subplots(figsize=(size, size))
    ax.imshow(np.log1p(m), cmap="magma_r", interpolation="nearest")
    if len(labs) <= 30:
        ax.set_xticks(range(len(labs)), labs, rotation=90, fontsize=7)
        ax.set_yticks(range(len(labs)), labs, fontsize=7)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    ax.set_title(f"confusion ({len(labs)} places, log scale)")
    return save_figure(fig, path)


TILE = 160  # px: the width of each picture in the worst-queries mosaic
CAPTION = 30  # px of caption under each picture


def worst_queries(path: str | Path, results: Sequence[Any], truth: Sequence[str], n_neighbors: int = 4) -> Path:
    """Each row: a query, then its top neighbours with label and distance, as one mosaic drawn with OpenCV
    (a matplotlib figure of this many panels took ~2.8 s of every evaluate). A picture that cannot be
    read leaves its tile grey."""
    import cv2

    from placerec.data.omni import read_image

    cols = 1 + n_neighbors
    rows: list[np.ndarray] = []
    for res, t in zip(results, truth):
        items = [(res.query, f"query ({t})", f"voted {res.answer.label}")]
        items += [(nb["path"], f"#{nb['rank']} {nb.get('cell') or nb.get('section')}", f"d={nb['distance']:.3f}")
                  for nb in res.neighbors[:n_neighbors]]
        tiles = []
        for c in range(cols):
            pic = np.full((TILE, TILE, 3), 235, np.uint8)
            cap = np.full((CAPTION, TILE, 3), 255, np.uint8)
            if c < len(items):
                p, line1, line2 = items[c]
                try:
                    img = read_image(p)
                    h = max(1, min(TILE, round(TILE * img.shape[0] / img.shape[1])))
                    pic[:h] = cv2.resize(img, (TILE, h), interpolation=cv2.INTER_AREA)
                except Exception:
                    pass
                for k, line in enumerate((line1, line2)):
                    cv2.putText(cap, str(line)[:28], (3, 12 + 14 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.36, (0, 0, 0), 1,
                                cv2.LINE_AA)
            tiles.append(np.vstack([pic, cap]))
        rows.append(np.hstack(tiles))
    mosaic = np.vstack(rows) if rows else np.full((TILE + CAPTION, cols * TILE, 3), 255, np.uint8)
    path = Path(path)
    ok, buf = cv2.imencode(".png", mosaic)
    if not ok:
        raise OSError(f"could not encode {path}")
    with atomic_path(path) as tmp:
        tmp.write_bytes(tag_figure(buf.tobytes()))
    return path


def trajectory(path: str | Path, sequences: Sequence[str], a: dict[str, np.ndarray]) -> Path:
    """A tracked drive: the along-track coordinate (the axis the truth varies most on) per frame,
    truth, tracker and single image, lost frames hollow; one panel per sequence (at most 4).
    ``sequences``: each frame's sequence; ``a``: ``truth_xy``, ``est``, ``single``, ``err``,
    ``s_err``, ``lost`` per frame (:func:`placerec.tracking.track.track_report`'s arrays)."""
    seqs = list(dict.fromkeys(sequences))[:4]
    axis = int(np.argmax(np.nanstd(a["truth_xy"], 0)))
    fig, axes = plt.subplots(len(seqs), 1, figsize=(9, 2.6 * len(seqs)), squeeze=False)
    for ax, s in zip(axes[:, 0], seqs):
        idx = np.array([j for j, q in enumerate(sequences) if q == s])
        t = np.arange(len(idx))
        ax.plot(t, a["truth_xy"][idx, axis], "k-", lw=1.5, label="truth")
        ax.plot(t, a["single"][idx, axis], ".", color="tab:orange", ms=3, alpha=0.6, label="single image")
        lost = a["lost"][idx]
        ax.plot(t[~lost], a["est"][idx][~lost, axis], ".", color="tab:blue", ms=3, label="tracker")
        ax.plot(t[lost], a["est"][idx][lost, axis], "o", mfc="none", color="tab:blue", ms=3, label="tracker (lost)")
        ax.set_ylabel(f"{'xy'[axis]} (m)")
        ax.set_title(f"sequence {s or '(one)'}: tracker p50 error {np.nanmedian(a['err'][idx]):.2f} m, "
                     f"single image {np.nanmedian(a['s_err'][idx]):.2f} m", fontsize=9)
        ax.grid(alpha=0.3)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=8, loc="upper center", ncol=4, bbox_to_anchor=(0.5, 1.0), frameon=False)
    axes[-1, 0].set_xlabel("frame")
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    return save_figure(fig, path)
