"""Classification and regression checkpoints answering queries without an index.

:class:`CheckpointLocalizer` implements :class:`placerec.inference.localizer.Localizer`: a ``classify``
checkpoint ranks places by probability (its top-k are the candidates that recall@k counts) and
answers with the top place and its centre; a ``regress`` checkpoint answers x,y directly (one
candidate, no label). ``embed`` and ``pretext`` checkpoints need an index (``placerec index build``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from placerec.core.errors import OptionError, PlacerecError
from placerec.data.omni import CameraGeometry
from placerec.inference.backends import prepare_model
from placerec.inference.localizer import Candidates, ImageLocalizer, outputs_of_files
from placerec.inference.options import EmbedOptions
from placerec.inference.views import embed_views
from placerec.inference.vote import Answer
from placerec.models.embedder import LoadedModel, load_model
from placerec.models.heads import task_net


class CheckpointLocalizer(ImageLocalizer):
    """A trained ``classify`` or ``regress`` checkpoint, ready for images.

    Args:
        rotations: average the outputs over this many yaw rotations of the image (test-time
            augmentation: a heading change alone should not change the place).
    """

    result_key = "candidates"

    def __init__(self, path: str | Path, k: int = 5, options: EmbedOptions = EmbedOptions(),
                 geometry: CameraGeometry | None = None, rotations: int = 1) -> None:
        if rotations < 1:
            raise OptionError(f"--rotations must be >= 1, got {rotations}")
        self.source = str(path)
        if k < 1:
            raise OptionError(f"--k must be >= 1, got {k}")
        self.rotations = rotations
        self.k = k
        self.path = Path(path)
        self.model: LoadedModel = load_model(str(path))
        ck = self.model.checkpoint or {}
        task = ck.get("task")
        if task not in ("classify", "regress"):
            from placerec.core.io import with_article

            raise PlacerecError(f"{path} is {with_article(str(task))} checkpoint: it answers through an index; run "
                                f"placerec index build MANIFEST --model {path} --out INDEX first")
        self.mode = str(task)
        self.head_cfg = ck["head"]
        self.net = task_net(self.model.embedder, self.head_cfg, ck["head_state"], str(path))
        self.classes = np.array(self.head_cfg.get("classes", []), dtype=object)
        self.class_xy = np.array([[np.nan if v is None else v for v in c] for c in self.head_cfg.get("class_xy", [])],
                                 dtype=np.float64).reshape(-1, 2)
        self.label_kind = self.head_cfg.get("label", "cell")
        geo = geometry or (CameraGeometry.from_dict(ck["geometry"]) if ck.get("geometry") else None)
        if geo is None:
            raise PlacerecError(f"{path}: checkpoint has no camera geometry; pass --geometry")
        self.geometry = geo
        self.options = options
        prepare_model(self.model, options)

    @property
    def place_xy(self) -> np.ndarray:
        return self.class_xy

    def place_labels(self, kind: str) -> np.ndarray:
        if kind != self.label_kind or self.mode == "regress":
            raise PlacerecError(f"{self.path} ranks {self.label_kind} labels; use --positives {self.label_kind} "
                                "or radius:R")
        return self.classes

    @torch.inference_mode()
    def outputs(self, batch: torch.Tensor) -> np.ndarray:
        """Class probabilities ``[B, C]`` or positions ``[B, 2]`` (metres)."""
        if self.options.channels_last:
            batch = batch.contiguous(memory_format=torch.channels_last)
        # a single image's views in one call of the network (embed_views bounds the calls)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.options.bf16):
            flat = embed_views(lambda x: self.net(x).float().numpy(), batch, self.rotations, self.geometry,
                               self.options.batch_size)
        out = torch.from_numpy(flat).reshape(len(batch), self.rotations, -1).transpose(0, 1)  # [R, B, C]
        if self.mode == "classify":
            return F.softmax(out, dim=2).mean(0).numpy()
        return out.mean(0).numpy() * self.head_cfg["scale"] + np.asarray(self.head_cfg["mean"])

    def outputs_for_files(self, files: list[Path], desc: str = "predicting", skip_bad: bool = False,
                          use_cache: bool = False, where: Callable[[int], str] | None = None
                          ) -> tuple[np.ndarray, np.ndarray]:
        return outputs_of_files(self.model, self.input_geometry(files), files, replace(self.options, skip_bad=skip_bad),
                                desc, self.outputs, where=where)

    def search(self, outputs: np.ndarray, n: int) -> Candidates:
        q = len(outputs)
        if self.mode == "regress":
            return Candidates(np.full((q, 1), -1), np.full((q, 1), np.nan), np.full((q, 1), "", dtype=object),
                              outputs[:, None, :].astype(np.float64))
        kk = min(n, outputs.shape[1])
        top = np.argsort(-outputs, axis=1, kind="stable")[:, :kk]
        return Candidates(top, np.take_along_axis(outputs, top, 1), self.classes[top], self.class_xy[top])

    def answer(self, cands: Candidates, i: int) -> tuple[Answer, list[dict[str, Any]]]:
        if self.mode == "regress":
            x, y = cands.xy[i, 0]
            return Answer(None, float(x), float(y), float("nan"), False), []  # a regressor has no confidence
        kk = min(self.k, cands.ids.shape[1])
        labels, probs, xy = cands.labels[i, :kk], cands.scores[i, :kk], cands.xy[i, :kk]
        ans = Answer(str(labels[0]), float(xy[0, 0]), float(xy[0, 1]), float(probs[0]), False,
                     {str(lab): float(p) for lab, p in zip(labels, probs)})
        cands_ = [{"rank": j + 1, "label": str(labels[j]), "probability": float(probs[j]),
                   "x": _num(xy[j, 0]), "y": _num(xy[j, 1])} for j in range(kk)]
        return ans, cands_


def _num(v: float) -> float | None:
    return None if not np.isfinite(v) else float(v)
