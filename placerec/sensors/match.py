"""Camera place matching as an index does it: the training rows' image descriptors kept as references, a query
compared at every yaw turn of its image (``--camera-encoder match``, nothing learnt).

A robot that passes a place facing the other way sees the same ceiling turned about the image centre; the
index's yaw search (placerec.inference.views) embeds each query at ``rotations`` turns and keeps its best
view per reference. :class:`ViewMatcher` scores places with that distance, so the camera joins a late fusion
as a posterior over places, calibrated like every other member.
"""

from __future__ import annotations

import numpy as np

SHORTLIST = 200  # nearest references per view a class's distance is read from (the rest: the shortlist's largest)


class ViewMatcher:
    """Place posteriors of yaw-searched image descriptors from their distance to reference descriptors. A
    class's logit is minus the smallest squared L2 distance between any of the query's views and any of its
    references, over ``scale`` (the typical nearest distance) and the temperature calibrated on validation rows;
    classes off every view's shortlist get the largest distance seen, so one missing match never rules a place
    out of a fusion."""

    def __init__(self, refs: np.ndarray, labels: np.ndarray, n_classes: int, scale: float = 1.0,
                 shortlist: int = SHORTLIST) -> None:
        import faiss

        self.refs = np.ascontiguousarray(refs, np.float32)
        self.dim = self.refs.shape[1]
        self.labels, self.n_classes, self.scale = np.asarray(labels, np.int64), n_classes, float(scale)
        self.shortlist = min(shortlist, len(self.refs))
        self.index = faiss.IndexFlatL2(self.dim)
        self.index.add(self.refs)

    def distances(self, views: np.ndarray) -> np.ndarray:
        """``[N, classes]`` per-class distances of ``[N, R * D]`` queries (R views side by side, R >= 1)."""
        q = np.asarray(views, np.float32)
        r = q.shape[1] // self.dim
        if r < 1 or q.shape[1] != r * self.dim:
            raise ValueError(f"queries of width {q.shape[1]} are not views of {self.dim}-d descriptors")
        d, ids = self.index.search(np.ascontiguousarray(q.reshape(-1, self.dim)), self.shortlist)
        d, ids = d.reshape(len(q), -1), ids.reshape(len(q), -1)  # every view's shortlist side by side
        out = np.empty((len(q), self.n_classes))
        for i in range(len(q)):
            ok = ids[i] >= 0
            out[i] = d[i, ok].max()
            np.minimum.at(out[i], self.labels[ids[i, ok]], d[i, ok])
        return np.maximum(out, 0.0)

    def logits(self, views: np.ndarray, temperature: float = 1.0) -> np.ndarray:
        return -self.distances(views) / (self.scale * temperature)
