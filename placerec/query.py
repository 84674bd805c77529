"""Stage: where is this image? Embed, search the index, vote (``placerec query``).

:class:`IndexLocalizer` is the index implementation of :class:`placerec.localizer.Localizer`.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from placerec.embed import EmbedOptions, embed_files, prepare_model, run_model
from placerec.errors import PlacerecError
from placerec.index import PlaceIndex
from placerec.index.store import STAGE_META, set_search_params
from placerec.localizer import Candidates, Localizer
from placerec.manifest import place_labels
from placerec.models.embedder import LoadedModel, load_recorded_model
from placerec.omni import CameraGeometry
from placerec.vote import Answer, check_vote_options, vote


class IndexLocalizer(Localizer):
    """An index with its embedder: embed, k-NN search, vote (:class:`~placerec.localizer.Localizer`).

    Args:
        index_dir: an index directory; its ``meta.json`` names the embedder, geometry and labels.
        k: neighbours that vote.
        threshold: L2 distance above which the answer is "unknown place".
    """

    mode = "retrieval"
    result_key = "neighbors"

    def __init__(self, index_dir: str | Path, k: int = 5, weighting: str = "inverse",
                 threshold: float | None = None, options: EmbedOptions = EmbedOptions(),
                 geometry: CameraGeometry | None = None, search_params: str | None = None) -> None:
        check_vote_options(k, threshold)
        self.index_dir = Path(index_dir)
        self.index = PlaceIndex.load(self.index_dir, require=STAGE_META)
        if len(self.index) == 0:
            raise PlacerecError(f"{index_dir}: the index holds no references; add some with placerec index add")
        if search_params:
            set_search_params(self.index.index, search_params)
        self.model: LoadedModel = load_recorded_model(self.index.meta["model"], str(self.index_dir))
        self.geometry = geometry or CameraGeometry.from_dict(self.index.meta["geometry"])
        self.label_kind = self.index.meta.get("label", "cell")
        self.labels = place_labels(self.index.references, self.index.columns, self.label_kind, str(index_dir))
        self.xy = self.index.xy()
        self.k = k
        self.weighting = weighting
        self.threshold = threshold
        from placerec.backends import effective_options
        from placerec.build import index_options, refs_in_bf16

        prepare_model(self.model, options)
        options = index_options(self.index, options, str(index_dir))  # its int8 embedder, if it has one
        # auto: measured on this machine at batch 1, as frames arrive (ResNet18 224 px, 2-core Xeon with AMX:
        # bf16 is 2x faster than ONNX Runtime at batch 8, slower at batch 1)
        self.options = replace(effective_options(self.model, replace(options, batch_size=1),
                                                 allow_bf16=refs_in_bf16(self.index)),
                               batch_size=options.batch_size)

    @property
    def place_xy(self) -> np.ndarray:
        return self.xy

    def place_labels(self, kind: str) -> np.ndarray:
        if kind == self.label_kind:
            return self.labels
        return place_labels(self.index.references, self.index.columns, kind, str(self.index_dir))

    def outputs(self, batch: torch.Tensor) -> np.ndarray:
        return run_model(self.model, batch, self.options)

    def outputs_for_files(self, files: list[Path], desc: str = "embedding queries", skip_bad: bool = False,
                          use_cache: bool = False) -> tuple[np.ndarray, np.ndarray]:
        opts = replace(self.options, skip_bad=skip_bad)
        if not use_cache:
            opts = replace(opts, cache_dir=None, features=None)
        return embed_files(self.model, files, self.input_geometry(files), opts, desc=desc)

    def search(self, outputs: np.ndarray, n: int) -> Candidates:
        dist, ids = self.index.search(outputs, n)
        return Candidates.of_references(ids, dist, self.labels, self.xy)

    def answer(self, cands: Candidates, i: int) -> tuple[Answer, list[dict[str, Any]]]:
        ids, dist = cands.ids[i, : self.k], cands.scores[i, : self.k]
        return vote(ids, dist, self.labels, self.xy, self.weighting, self.threshold), self.neighbors(ids, dist)

    def neighbors(self, ids: np.ndarray, dist: np.ndarray) -> list[dict[str, Any]]:
        out = []
        for rank, (i, d) in enumerate(zip(ids, dist)):
            if i < 0:
                continue
            r = self.index.references[int(i)]
            x, y = self.xy[int(i)]
            out.append({"rank": rank + 1, "id": int(i), "path": r.get("path"), "distance": float(d),
                        "x": None if not np.isfinite(x) else float(x),
                        "y": None if not np.isfinite(y) else float(y),
                        "cell": r.get("cell") or (self.labels[int(i)] if self.label_kind != "section" else None),
                        "section": r.get("section")})
        return out
