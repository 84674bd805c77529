"""What every tracker works with: :class:`Places` (the places a localizer can name, one label and
position each), :class:`Fix` (a tracker's answer for one frame: place, x, y, heading, confidence,
``lost``) and :class:`FrameResult` (a tracked frame with its single-image answer and timings)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from placerec.core.errors import PlacerecError
from placerec.inference.localizer import ImageLocalizer


@dataclass
class Places:
    """The places a tracker names: one label and position each (the mean of its references)."""

    labels: np.ndarray  # [P] str
    xy: np.ndarray  # [P, 2]
    ref_place: np.ndarray  # [N] place index of each reference / candidate id
    ref_heading: np.ndarray | None = None  # [N] degrees, where the references have a heading column

    @classmethod
    def of(cls, loc: ImageLocalizer, need_xy: bool = True) -> Places:
        """The localizer's places; ``need_xy=False`` (a route matcher, which needs only the references'
        order) lets places without x,y through, at NaN."""
        labels = np.asarray(loc.place_labels(loc.label_kind)).astype(str)
        xy = np.asarray(loc.place_xy, dtype=np.float64)
        if need_xy and not np.isfinite(xy).all():
            raise PlacerecError("tracking needs x,y positions for every reference (or class); the index or "
                                "checkpoint has places without them: rebuild it from a manifest with x,y columns")
        names, inv = np.unique(labels, return_inverse=True)
        cxy = np.zeros((len(names), 2))
        np.add.at(cxy, inv, xy)
        cxy /= np.bincount(inv, minlength=len(names))[:, None]
        heading = None
        index = getattr(loc, "index", None)
        if index is not None and "heading" in index.columns:
            try:
                heading = np.array([float(v) for v in index.column("heading")])
            except ValueError:
                heading = None
            if heading is not None and not np.isfinite(heading).all():
                heading = None
        return cls(names, cxy, inv, heading)

    def nearest(self, x: float, y: float) -> int:
        return int(np.argmin((self.xy[:, 0] - x) ** 2 + (self.xy[:, 1] - y) ** 2))


@dataclass(frozen=True)
class Fix:
    """A tracker's answer for one frame."""

    label: str | None
    x: float
    y: float
    confidence: float
    lost: bool
    heading: float | None = None
    heading_confidence: float | None = None
    ref: int | None = None  # the reference a route matcher matched (its row in the index)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        if d["ref"] is None:
            d.pop("ref")
        for k in ("x", "y", "heading", "heading_confidence", "confidence"):
            if d[k] is not None and not np.isfinite(d[k]):
                d[k] = None
        return d


@dataclass
class FrameResult:
    """One tracked frame: the tracker's fix, the single-image answer beside it, timings, and
    which manifest row it is."""

    query: str
    sequence: str
    fix: Fix
    single: dict[str, Any]
    track_ms: float
    embed_ms: float
    row: int = -1  # the manifest row

    def to_dict(self) -> dict[str, Any]:
        return {"query": self.query, "sequence": self.sequence, "answer": self.fix.to_dict(),
                "single": self.single, "track_ms": round(self.track_ms, 4), "embed_ms": round(self.embed_ms, 3)}
