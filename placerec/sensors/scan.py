"""LiDAR place matching that a turn cannot fool: range images compared over every circular azimuth shift.

A spinning LiDAR's range image of a robot that faces another way at the same spot is the same image shifted
along its azimuth axis (columns wrap around). So two sweeps are compared at the best of all their relative
shifts, which is exact and cheap with the FFT along azimuth (the idea of Scan Context, Kim and Kim, IROS 2018,
on the range image itself):

- :func:`scan_descriptor`: the magnitudes of the first Fourier coefficients along azimuth of ``log(1 + r)``,
  per channel. A circular shift changes only their phases, so the descriptor is the same at every heading; an
  L2 index (Faiss) shortlists references with it.
- :func:`shift_distances`: for a query and some references, the squared L2 distance of ``log(1 + r)`` at the
  best circular shift, and that shift (the heading difference): re-ranks the shortlist exactly.

Chosen and measured in benchmarks/lidar_scan.py (docs/RESULTS.md §13; 438 cells, 16 x 360 range images): on a
tuning split (one training sweep against the others) every coefficient and a shortlist of 50 won (86.1%; 32
coefficients 85.6%); on the held-out robot revisits, half facing back, that is 66.2% cell accuracy (the exact
search over every reference 66.8%, the same images compared without a shift 15.5%, the range-image CNN 16.3%).
"""

from __future__ import annotations

import numpy as np

SHORTLIST = 50  # references re-ranked by the exact shift distance (chosen on the tuning split)


def _log_range(r: np.ndarray) -> np.ndarray:
    return np.log1p(np.maximum(np.asarray(r, np.float32), 0))  # 0 (no return) stays 0


def scan_descriptor(ranges: np.ndarray, freqs: int | None = None) -> np.ndarray:
    """``[N, channels, bins]`` range images in metres (0: no return) -> ``[N, channels * freqs]`` float32
    descriptors (``freqs`` None: all ``bins // 2 + 1`` coefficients), the same for every circular shift of an
    image along its bins (its heading)."""
    return _descriptor(_log_range(ranges), freqs)


def shift_distances(query: np.ndarray, refs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The squared L2 distance of ``log(1 + r)`` between one ``[channels, bins]`` query and each of ``[M,
    channels, bins]`` references at their best circular shift, and that shift: ``(d [M], s [M])`` such that
    the query matches ``np.roll(ref, s, axis=1)``: the query's heading is the reference's minus ``s * 360 / bins``
    degrees (mod 360; placerec's headings, a turn to the left positive)."""
    return _shift(_log_range(query), _log_range(refs))


def _descriptor(x: np.ndarray, freqs: int | None = None) -> np.ndarray:
    if x.ndim != 3:
        raise ValueError(f"range images must be [N, channels, bins], got shape {x.shape}")
    mag = np.abs(np.fft.rfft(x, axis=2))[:, :, :freqs]
    return np.ascontiguousarray(mag.reshape(len(x), -1), dtype=np.float32)


def _shift(q: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if q.shape != r.shape[1:]:
        raise ValueError(f"query {q.shape} and references {r.shape[1:]} differ in shape")
    bins = q.shape[1]
    # corr[m, s] = sum over channels and bins of q[c, b] * r[m, c, b - s]: the dot product at shift s
    spec = np.fft.rfft(q, axis=1)[None] * np.conj(np.fft.rfft(r, axis=2))
    corr = np.fft.irfft(spec.sum(1), n=bins, axis=1)
    d = (q**2).sum() + (r**2).sum((1, 2))[:, None] - 2 * corr
    s = d.argmin(1)
    return np.maximum(d[np.arange(len(r)), s], 0.0), s


class ScanMatcher:
    """Place posteriors of LiDAR sweeps from their match to reference sweeps over circular shifts (the
    ``--lidar-encoder scan`` sensor model: nothing learnt). A class's logit is minus the smallest exact shift
    distance among its references on the query's shortlist, over ``scale`` (the references' typical nearest
    distance) and the temperature calibrated on validation rows; classes off the shortlist get the
    shortlist's largest distance, so one missing match never rules a place out of a fusion."""

    def __init__(self, log_ranges: np.ndarray, labels: np.ndarray, n_classes: int, scale: float = 1.0,
                 shortlist: int = SHORTLIST) -> None:
        import faiss

        self.refs = np.asarray(log_ranges, np.float32)
        self.labels, self.n_classes, self.scale = np.asarray(labels, np.int64), n_classes, float(scale)
        self.shortlist = min(shortlist, len(self.refs))
        desc = _descriptor(self.refs)
        self.index = faiss.IndexFlatL2(desc.shape[1])
        self.index.add(desc)

    def distances(self, log_ranges: np.ndarray) -> np.ndarray:
        """``[N, classes]`` per-class distances of ``[N, channels, bins]`` query images in ``log(1 + r)``."""
        q = np.asarray(log_ranges, np.float32)
        top = self.index.search(_descriptor(q), self.shortlist)[1]
        out = np.empty((len(q), self.n_classes))
        for i, cand in enumerate(top):
            d, _ = _shift(q[i], self.refs[cand])
            out[i] = d.max()
            np.minimum.at(out[i], self.labels[cand], d)
        return out

    def logits(self, log_ranges: np.ndarray, temperature: float = 1.0) -> np.ndarray:
        return -self.distances(log_ranges) / (self.scale * temperature)
