"""Running the embedder on a batch: ONNX Runtime (:mod:`placerec.onnx_backend`) or torch.

``auto`` uses ONNX Runtime when it is installed and bf16 is off; an export or session failure falls
back to torch for that model for the rest of the process.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

import numpy as np
import torch

from placerec.errors import PlacerecError
from placerec.models.embedder import LoadedModel

if TYPE_CHECKING:
    from placerec.embed import EmbedOptions

log = logging.getLogger(__name__)

_ONNX_FAILED: set[str] = set()  # digests whose ONNX export or session failed in this process


def use_onnx(options: EmbedOptions, digest: str = "") -> bool:
    """Whether :func:`run_model` runs ONNX Runtime for a model of this digest under ``options``."""
    if options.backend == "torch" or (options.backend == "auto" and options.bf16) or digest in _ONNX_FAILED:
        return False
    from placerec import onnx_backend

    if not onnx_backend.available():
        if options.backend == "onnx":
            raise PlacerecError("--backend onnx needs onnxruntime; pip install onnxruntime or use --backend torch")
        return False
    return True


def run_model(model: LoadedModel, batch: torch.Tensor, options: EmbedOptions) -> np.ndarray:
    """``[B, 3, S, S]`` -> ``[B, D]`` float32 descriptors (ONNX Runtime or torch, see
    :class:`~placerec.embed.EmbedOptions`)."""
    if use_onnx(options, model.digest):
        from placerec import onnx_backend

        try:
            sess = onnx_backend.ort_session(model, options.cache_dir)
            return onnx_backend.run_ort(sess, batch)
        except PlacerecError:
            raise
        except Exception as e:  # export or runtime problem: torch still works
            log.warning("ONNX Runtime backend failed (%s: %s); falling back to torch", type(e).__name__, e)
            _ONNX_FAILED.add(model.digest)
    net = model.embedder
    if options.channels_last:
        batch = batch.contiguous(memory_format=torch.channels_last)
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=options.bf16):
        out = net(batch)
    return out.float().numpy()


def flush_denormals() -> None:
    """Treat subnormal floats as zero in this process (CPU). Trained networks can carry activations
    below 1e-38 for some images; x86 computes on those ~100x slower: a classifier checkpoint took
    350 ms instead of 15 ms per query on such images (measured, 2-core Xeon). Results change only
    below float32's normal range."""
    torch.set_flush_denormal(True)


def prepare_model(model: LoadedModel, options: EmbedOptions) -> None:
    """Eval mode, channels-last weights where ``options`` ask for that layout, subnormals flushed."""
    flush_denormals()
    model.embedder.eval()
    if options.channels_last:
        model.embedder.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
