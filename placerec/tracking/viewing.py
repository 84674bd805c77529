"""A tracked run in the Rerun viewer (``track --rerun``, ``evaluate --track --rerun``): the map, then
per frame the image, its top-k references, the fix, the truth, confidence and ``lost``; the
particles or sequence-match costs are logged by the tracker's loop (:func:`placerec.tracking.track.track`)."""

from __future__ import annotations

import numpy as np

from placerec.data.manifest import Manifest
from placerec.evaluation.viewer import Viewer, record_frame, reference_files
from placerec.inference.localizer import Candidates, ImageLocalizer
from placerec.tracking.places import FrameResult


def record_track(viewer: Viewer, loc: ImageLocalizer, manifest: Manifest, results: list[FrameResult],
                 cands: Candidates, times: np.ndarray) -> None:
    """Log ``results`` (in run order; ``cands`` and ``times`` by manifest row) to ``viewer``."""
    viewer.references(loc.place_xy, loc.place_labels(loc.label_kind))
    refs = reference_files(loc)
    truth = manifest.xy() if manifest.has_xy else None
    for j, r in enumerate(results):
        i = r.row
        viewer.at(j, times[i])
        k = loc.k  # a sequence matcher ranks every reference: show the top k
        record_frame(viewer, manifest.files[i], refs, cands.ids[i, :k], cands.scores[i, :k], cands.xy[i, :k])
        f = r.fix
        viewer.fix(f.x, f.y, f.confidence, f.lost, None if truth is None else (float(truth[i, 0]), float(truth[i, 1])),
                   r.sequence, heading=f.heading)
