"""How an embedder runs: :class:`EmbedOptions` (batch, workers, backend, precision, cache), and the
options an index imposes on the queries embedded against it (its int8 embedder, bf16 references).

Imports only :mod:`placerec.core`, the index layer and (for int8) :mod:`placerec.inference.quantize`, so
every stage of inference can take options without importing another stage.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path

from placerec.core.engine import Engine
from placerec.core.errors import OptionError
from placerec.index.store import PlaceIndex

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EmbedOptions:
    """How to run the embedder.

    Attributes:
        batch_size: images per forward pass.
        workers: DataLoader worker processes decoding images (0: decode in this process).
        bf16: bf16 autocast on CPU (about twice the throughput where the CPU supports it).
        channels_last: NHWC memory layout (faster convolutions on CPU).
        cache_dir: embedding cache folder, or None to disable caching.
        skip_bad: warn about and skip unreadable images instead of stopping.
        backend: ``onnx`` (ONNX Runtime), ``torch``, or ``auto``: the fastest of ONNX Runtime fp32,
            torch fp32 and (where the CPU has bf16 units) torch bf16 whose vectors match fp32,
            measured once per machine and embedder (:func:`placerec.inference.backends.choose`).
        features: an embeddings folder (:mod:`placerec.inference.features`) to read vectors from and append new
            ones to, in place of the cache; it must have been made by the same embedder.
        int8: key of a loaded int8 embedder (:mod:`placerec.inference.quantize`); set with ``backend="onnx-int8"``
            by an index built with ``--int8``. Its vectors never enter the cache or a features folder.
    """

    batch_size: int = 32
    workers: int = 2
    bf16: bool = False
    channels_last: bool = True
    cache_dir: Path | None = None
    skip_bad: bool = False
    backend: str = "auto"
    features: Path | None = None
    int8: str = ""
    engine: Engine = Engine()

    def __post_init__(self) -> None:
        if self.batch_size < 1:
            raise OptionError(f"--batch must be >= 1, got {self.batch_size}")
        if self.workers < 0:
            raise OptionError(f"--workers must be >= 0, got {self.workers}")
        if self.backend not in ("auto", "onnx", "torch") and not (self.backend == "onnx-int8" and self.int8):
            raise OptionError(f"--backend must be auto, onnx or torch, got {self.backend!r}")


def refs_in_bf16(index: PlaceIndex) -> bool:
    """The index's references were embedded in bf16 (``auto`` then queries in bf16 too)."""
    return str((index.meta.get("backend") or {}).get("built_with", "")).endswith("-bf16")


def index_options(index: PlaceIndex, options: EmbedOptions, where: str = "the index") -> EmbedOptions:
    """``options`` for embedding with an index's own embedder: its int8 model where it was built with
    ``--int8`` (a forced ``--backend onnx|torch`` runs fp32 instead, with a warning: its vectors do not
    match the references exactly), else as given. ``--bf16`` and ``--features`` do not apply to int8
    and are dropped with a warning."""
    from placerec.inference import quantize

    data = index.attachments.get(quantize.INT8_FILE)
    if data is None:
        return options
    if options.backend != "auto":
        log.warning("%s runs an int8 embedder; --backend %s embeds in fp32 instead, whose vectors differ slightly "
                    "from its int8 references (drop --backend to use int8)", where, options.backend)
        return options
    for flag, on in (("--bf16", options.bf16), ("--features", options.features is not None)):
        if on:
            log.warning("%s runs its int8 embedder: %s does not apply and is ignored", where, flag)
    log.info("embedder: int8 (%s in %s)", quantize.INT8_FILE, where)
    return replace(options, backend="onnx-int8", int8=quantize.register(data), cache_dir=None, features=None,
                   bf16=False)
