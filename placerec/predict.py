"""Classification and regression checkpoints answering queries without an index.

A ``classify`` checkpoint ranks places by probability (its top-k are the candidates that
recall@k counts) and answers with the top place's centre; a ``regress`` checkpoint answers
x,y directly. ``embed`` and ``pretext`` checkpoints need an index (``placerec index build``).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from placerec.embed import EmbedOptions, ImageDataset, prepare_model, timed_input
from placerec.errors import OptionError, PlacerecError
from placerec.models.embedder import LoadedModel, load_model
from placerec.omni import CameraGeometry
from placerec.train import TaskNet
from placerec.vote import Answer


class CheckpointPredictor:
    """A trained ``classify`` or ``regress`` checkpoint, ready for images."""

    def __init__(self, path: str | Path, options: EmbedOptions = EmbedOptions(),
                 geometry: CameraGeometry | None = None, rotations: int = 1) -> None:
        if rotations < 1:
            raise OptionError(f"--rotations must be >= 1, got {rotations}")
        self.rotations = rotations
        self.path = Path(path)
        self.model: LoadedModel = load_model(str(path))
        ck = self.model.checkpoint or {}
        self.task = ck.get("task")
        if self.task not in ("classify", "regress"):
            raise PlacerecError(f"{path} is a {self.task} checkpoint: it answers through an index; run "
                                f"placerec index build MANIFEST --model {path} --out INDEX first")
        head = ck["head"]
        self.head_cfg = head
        n_out = len(head["classes"]) if self.task == "classify" else 2
        self.net = TaskNet(self.model.embedder, self.task, n_out)
        self.net.head.load_state_dict(ck["head_state"], strict=True)
        self.net.eval()
        self.classes = np.array(head.get("classes", []), dtype=object)
        self.class_xy = np.array([[np.nan if v is None else v for v in c] for c in head.get("class_xy", [])],
                                 dtype=np.float64).reshape(-1, 2)
        self.label_kind = head.get("label", "cell")
        geo = geometry or (CameraGeometry.from_dict(ck["geometry"]) if ck.get("geometry") else None)
        if geo is None:
            raise PlacerecError(f"{path}: checkpoint has no camera geometry; pass --geometry")
        self.geometry = geo
        self.options = options
        prepare_model(self.model, options)

    @torch.inference_mode()
    def outputs(self, batch: torch.Tensor) -> np.ndarray:
        if self.options.channels_last:
            batch = batch.contiguous(memory_format=torch.channels_last)
        views = rotated_views(batch, self.rotations)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.options.bf16):
            out = torch.stack([self.net(v).float() for v in views])
        if self.task == "classify":
            return F.softmax(out, dim=2).mean(0).numpy()
        mean = np.asarray(self.head_cfg["mean"])
        return out.mean(0).numpy() * self.head_cfg["scale"] + mean

    def predict_files(self, files: list[Path], desc: str = "predicting") -> np.ndarray:
        """Class probabilities ``[Q, C]`` or positions ``[Q, 2]`` (metres)."""
        from torch.utils.data import DataLoader

        from placerec import progress
        from placerec.embed import _collate

        cfg = self.model.config
        ds = ImageDataset(files, self.geometry, cfg.input_size, cfg.mean, cfg.std)
        dl = DataLoader(ds, batch_size=self.options.batch_size, collate_fn=_collate, num_workers=0)
        outs = []
        for _, batch, errors in progress.track(dl, desc=desc):
            if errors:
                raise PlacerecError(errors[0][1])
            outs.append(self.outputs(batch))
        return np.concatenate(outs)

    def answers(self, out: np.ndarray, k: int = 5) -> tuple[list[Answer], np.ndarray, np.ndarray]:
        """``(answers, candidate labels [Q, k], candidate x,y [Q, k, 2])``."""
        if self.task == "regress":
            ans = [Answer(None, float(x), float(y), 1.0, False) for x, y in out]
            return ans, np.full((len(out), 1), "", dtype=object), out[:, None, :]
        kk = min(k, out.shape[1])
        top = np.argsort(-out, axis=1, kind="stable")[:, :kk]
        labels = self.classes[top]
        xy = self.class_xy[top]
        ans = [Answer(str(labels[i, 0]), float(xy[i, 0, 0]), float(xy[i, 0, 1]), float(out[i, top[i, 0]]), False,
                      {str(labels[i, j]): float(out[i, top[i, j]]) for j in range(kk)}) for i in range(len(out))]
        return ans, labels, xy

    def query_timed(self, path: str | Path) -> dict[str, float]:
        x, t_load, t_pre = timed_input(path, self.geometry, self.model.config)
        t2 = time.perf_counter()
        out = self.outputs(x)
        t3 = time.perf_counter()
        self.answers(out)
        t4 = time.perf_counter()
        return {"load": t_load, "preprocess": t_pre, "embed": t3 - t2, "search": 0.0, "vote": t4 - t3}

    def to_dicts(self, files: list[Path], k: int = 5) -> list[dict[str, Any]]:
        out = self.predict_files(files)
        ans, labels, xy = self.answers(out, k)
        res = []
        for i, f in enumerate(files):
            cands = [] if self.task == "regress" else [
                {"rank": j + 1, "label": str(labels[i, j]), "probability": float(ans[i].votes[str(labels[i, j])]),
                 "x": _num(xy[i, j, 0]), "y": _num(xy[i, j, 1])} for j in range(labels.shape[1])]
            res.append({"query": str(f), "candidates": cands, "answer": ans[i].to_dict()})
        return res


def rotated_views(batch: torch.Tensor, n: int) -> list[torch.Tensor]:
    """The batch rotated about the image centre by 0, 360/n, 2*360/n, ... degrees (test-time yaw
    averaging: a heading change alone should not change the place)."""
    if n == 1:
        return [batch]
    views = []
    for i in range(n):
        t = 2 * np.pi * i / n
        theta = torch.tensor([[np.cos(t), -np.sin(t), 0.0], [np.sin(t), np.cos(t), 0.0]], dtype=batch.dtype)
        grid = F.affine_grid(theta.expand(len(batch), 2, 3), list(batch.shape), align_corners=False)
        views.append(F.grid_sample(batch, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
                     .contiguous(memory_format=torch.channels_last))
    return views


def _num(v: float) -> float | None:
    return None if not np.isfinite(v) else float(v)
