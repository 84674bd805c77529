"""Re-ranking a query's shortlist by local matches (issue #41 §2; docs/RESULTS.md §11).

The global descriptor ranks every reference; the first ``shortlist`` of them are then ordered again by how
many of the query's local features find a *mutual* nearest neighbour in the reference's, summed over the
cosines of those pairs. The local features are the backbone's mid-level map (EfficientNet-Lite0's ``mb5``,
14 x 14 positions of 112 channels at 224 px), each position L2-normalised. A mutual match does not care
where in the frame a thing is, so a place framed differently from its reference (a walk seen from further
on, a photo from one step aside) still counts its shared things; the grid descriptor that made the
shortlist keeps the layout. Chosen on the real development suite and the built-in warehouse
(``python benchmarks/rerank_study.py``; through the library: ``benchmarks/descriptors.py``'s ``/rerank`` rows;
docs/RESULTS.md §11a).

An index keeps its references' maps in ``local.npy`` (float16, ``[N, positions, channels]``; 44 KB a
reference for Lite0 at 224 px), memory-mapped when it is searched; meta.json's ``rerank`` records the stage
and the shortlist. A query, or a batch whose maps fit in memory and whose descriptors are not cached, gets its
descriptor and every yaw view's map from one pass (:class:`DescriptorAndLocal`); otherwise its images are
decoded again and their maps computed for the views its shortlists came from (:class:`LocalNet`).
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from placerec.core import progress
from placerec.core.cpus import one_blas_thread
from placerec.core.errors import PlacerecError
from placerec.core.workers import make_loader
from placerec.data.omni import CameraGeometry
from placerec.inference.backends import run_model
from placerec.inference.options import EmbedOptions
from placerec.models.base import Backbone
from placerec.models.embedder import Embedder, LoadedModel

log = logging.getLogger(__name__)

SHORTLIST = 10  # candidates re-ranked per query: evaluate's deepest recall (measured: 5 loses on the IE floors)
MAX_REFERENCES = 100_000  # above it an index build leaves re-ranking off: 44 KB a reference on disk
LOCAL_STAGES = {"efficientnet_lite0": "mb5", "resnet18": "layer3"}  # stride 16: 14 x 14 positions at 224 px


def local_stage(model: LoadedModel) -> str | None:
    """The backbone stage whose map the re-ranking matches, or None for a backbone without one."""
    return LOCAL_STAGES.get(model.config.backbone)


def local_bytes(model: LoadedModel) -> int:
    """Bytes of one reference's local map (float16; the stage has stride 16)."""
    stage = local_stage(model)
    if stage is None:
        return 0
    side = -(-model.config.input_size // 16)
    return side * side * int(model.embedder.backbone.width(stage)) * 2


class LocalNet(nn.Module):
    """An embedder's backbone up to its local stage: ``[B, 3, S, S] -> [B, positions * channels]``, each
    position's feature L2-normalised (flat, so it runs through the embedder's own backends: ONNX Runtime or
    torch, :func:`placerec.inference.backends.run_model`)."""

    def __init__(self, embedder: Embedder, stage: str) -> None:
        super().__init__()
        self.backbone: Backbone = embedder.backbone
        self.stage, self.config = stage, embedder.config

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return flat_positions(self.backbone.forward_stages(x, (self.stage,))[0])


def flat_positions(m: torch.Tensor) -> torch.Tensor:
    """``[B, C, h, w]`` -> ``[B, h * w * C]``: each position's feature L2-normalised, positions row by row."""
    return F.normalize(m.flatten(2).transpose(1, 2), dim=2).flatten(1)


class DescriptorAndLocal(nn.Module):
    """The descriptor and the local map from one pass: ``[B, 3, S, S] -> [B, D + positions * channels]`` (a
    single query's path, where the map would otherwise cost a second pass of most of the network)."""

    def __init__(self, embedder: Embedder, stage: str) -> None:
        super().__init__()
        self.embedder, self.stage, self.config = embedder, stage, embedder.config

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        d, m = self.embedder.forward_with(x, self.stage)
        return torch.cat([d, flat_positions(m)], 1)


_local_models: dict[tuple[str, str, bool], LoadedModel] = {}


def local_model(model: LoadedModel, stage: str, descriptor: bool = False) -> LoadedModel:
    """The :class:`LocalNet` (or with ``descriptor`` the :class:`DescriptorAndLocal`) of ``model`` as a model
    of its own, its digest derived from the embedder's (its ONNX export is cached and checked as any other)."""
    key = (model.digest, stage, descriptor)
    if key not in _local_models:
        what = "descriptor+local" if descriptor else "local"
        digest = hashlib.sha256(f"{model.digest}:{what}:{stage}".encode()).hexdigest()
        net = (DescriptorAndLocal if descriptor else LocalNet)(model.embedder, stage).eval()
        for k in [k for k in _local_models if k[0] != model.digest]:  # one index's model at a time
            del _local_models[k]
        _local_models[key] = LoadedModel(net, f"{model.source}#{what}:{stage}", digest)  # type: ignore[arg-type]
    return _local_models[key]


def descriptors_and_maps(model: LoadedModel, batch: torch.Tensor, stage: str, options: EmbedOptions,
                         rotations: int = 1, geometry: CameraGeometry | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``[B, 3, S, S]`` inputs -> the descriptors of their ``rotations`` R yaw views side by side ``[B, R * D]``
    (view 0 first, as :func:`~placerec.inference.views.embed_views`) and those views' local maps
    ``[B, R, positions, channels]`` (float16), from one pass (:class:`DescriptorAndLocal`; fp32 backends only:
    an int8 index's descriptors come from its int8 network)."""
    from placerec.inference.views import embed_views

    net = local_model(model, stage, descriptor=True)
    flat = embed_views(lambda x: run_model(net, x, options), batch, rotations, geometry, options.batch_size)
    b, dim, width = len(batch), model.embedder.dim, int(model.embedder.backbone.width(stage))
    per_view = flat.reshape(b, rotations, -1)
    return (np.ascontiguousarray(per_view[:, :, :dim]).reshape(b, -1),
            per_view[:, :, dim:].reshape(b, rotations, -1, width).astype(np.float16))


def local_maps(model: LoadedModel, batch: torch.Tensor, stage: str, options: EmbedOptions) -> np.ndarray:
    """``[B, 3, S, S]`` inputs -> ``[B, positions, channels]`` float16 local maps (``options``' backend; an
    int8 index's maps come from its fp32 network, as its references' did)."""
    if options.backend not in ("auto", "onnx", "torch"):
        options = replace(options, backend="auto", int8="")
    flat = run_model(local_model(model, stage), batch, options)
    width = int(model.embedder.backbone.width(stage))
    return flat.reshape(len(batch), -1, width).astype(np.float16)


def reference_maps(model: LoadedModel, files: Sequence[Path], geometry: CameraGeometry, stage: str,
                   options: EmbedOptions, into: Path | None = None) -> np.ndarray:
    """The local maps of image files (decoded in the workers of ``options``, as the embedding was), in order;
    with ``into``, written into that ``.npy`` file as they come (memory-mapped: a large map is never held)."""
    from placerec.inference.embed import ImageDataset, collate_images

    size = options.batch_size
    loader = make_loader(ImageDataset(files, geometry, model.config), size,
                         options.workers if len(files) >= 64 else 0, collate_fn=collate_images)
    out: np.ndarray | None = None
    for rows, batch, errors in progress.track(loader, total=(len(files) + size - 1) // size, desc="local features"):
        if errors:  # the embedding read these very files a moment ago
            raise PlacerecError(f"{files[errors[0][0]]}: {errors[0][1]}")
        maps = local_maps(model, batch, stage, options)
        if out is None:
            shape = (len(files), *maps.shape[1:])
            out = np.zeros(shape, np.float16) if into is None else \
                np.lib.format.open_memmap(into, mode="w+", dtype=np.float16, shape=shape)
        out[rows] = maps
    assert out is not None
    if isinstance(out, np.memmap):
        out.flush()
    return out


def mutual_scores(query: np.ndarray, refs: np.ndarray) -> np.ndarray:
    """``[positions, C]`` query map and ``[K, positions', C]`` reference maps -> ``[K]``: the summed cosine
    of the pairs of positions that are each other's nearest neighbour."""
    q = np.ascontiguousarray(query, dtype=np.float32)
    r = np.asarray(refs, dtype=np.float32)
    with one_blas_thread():
        sim = r @ q.T  # [K, reference positions, query positions]: one small BLAS call per reference
    to_ref = sim.argmax(1)  # [K, query positions]: each query position's nearest reference position
    to_query = sim.argmax(2)  # [K, reference positions]
    mutual = np.take_along_axis(to_query, to_ref, 1) == np.arange(sim.shape[2])[None]
    best = np.take_along_axis(sim, to_ref[:, None, :], 1)[:, 0, :]
    return (best * mutual).sum(1)


def reorder(ids: np.ndarray, scores: np.ndarray, shortlist: int) -> np.ndarray:
    """The order of one query's candidates: its first ``shortlist`` (valid ids) by ``scores`` (higher first,
    ties in their old order), the rest as they were."""
    n = min(shortlist, int((ids >= 0).sum()), len(scores))
    head = np.argsort(-scores[:n], kind="stable")
    return np.concatenate([head, np.arange(n, len(ids))])
