"""Running the embedder on a batch: ONNX Runtime (:mod:`placerec.inference.onnx_backend`) or torch, fp32 or
bf16 autocast.

``--backend auto`` (the default) is chosen **by measurement on the machine at hand**
(:func:`choose`): the candidates are ONNX Runtime fp32, torch fp32 and, where the CPU has bf16
units (AVX-512 BF16 or AMX), torch bf16 autocast; each runs a few batches of the embedder at its
input size, and the fastest whose embeddings match torch fp32 (cosine >= 0.999 for every vector)
wins. The choice is cached per machine (CPU model and flags, cores, library versions) and
embedder digest in ``$PLACEREC_CACHE/backends.json``; ``placerec bench`` shows the timings.
A forced ``--backend onnx|torch`` or ``--bf16`` is taken as given. An ONNX export or session
failure falls back to torch for that model for the rest of the process.

A bf16 choice is also checked on labelled references at ``index build`` (:func:`placerec.inference.build.bf16_check`:
recall@1 as for int8) where the map has at least 100 of them; a smaller map is built in fp32 (too few
to see bf16's shifts). Queries run in bf16 only against an index whose references were embedded
in bf16 (``meta.json`` ``backend.built_with``), so that both sides of a distance share a precision.

int8 is not a candidate of ``auto``: it needs calibration images and moves vectors further than bf16
(cosine 0.985 to fp32 for EfficientNet-Lite0 on rendered warehouse images), so it is an explicit
``index build --int8`` with its own recall check (:mod:`placerec.inference.quantize`); an index built so runs
its int8 network (``backend="onnx-int8"``) for every later query.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import platform
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from placerec.core.errors import PlacerecError
from placerec.models.embedder import LoadedModel

if TYPE_CHECKING:
    from placerec.inference.options import EmbedOptions

log = logging.getLogger(__name__)

_ONNX_FAILED: set[str] = set()  # digests whose ONNX export or session failed in this process


def onnx_failed(model: LoadedModel) -> bool:
    """Whether ONNX Runtime failed for this model in this process (it runs on torch since)."""
    return model.digest in _ONNX_FAILED


def use_onnx(options: EmbedOptions, digest: str = "") -> bool:
    """Whether :func:`run_model` runs ONNX Runtime for a model of this digest under ``options``."""
    if options.backend == "torch" or (options.backend == "auto" and options.bf16) or digest in _ONNX_FAILED:
        return False
    from placerec.inference import onnx_backend

    if not onnx_backend.available():
        if options.backend == "onnx":
            raise PlacerecError("--backend onnx needs onnxruntime; pip install onnxruntime or use --backend torch")
        return False
    return True


def run_model(model: LoadedModel, batch: torch.Tensor, options: EmbedOptions) -> np.ndarray:
    """``[B, 3, S, S]`` -> ``[B, D]`` float32 descriptors (ONNX Runtime or torch, see
    :class:`~placerec.inference.embed.EmbedOptions`)."""
    if options.backend == "onnx-int8":
        from placerec.inference import quantize

        return quantize.run(options.int8, batch)
    if use_onnx(options, model.digest):
        from placerec.inference import onnx_backend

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


# --------------------------------------------------------------------------- choosing by measurement

MIN_COSINE = 0.999  # a backend whose vectors differ more from torch fp32 is never chosen
PROBE_BATCH = 8
_CHOICES: dict[str, BackendChoice] = {}  # this process's choices, by cache key


@dataclass(frozen=True)
class BackendChoice:
    """The backend ``auto`` runs an embedder with on this machine, and why.

    Attributes:
        backend: ``onnx`` or ``torch``.
        bf16: bf16 autocast (torch only).
        source: ``measured`` (now, and cached), ``measured (not cached)`` (the cache folder is not
            writable), ``cached`` (an earlier measurement on this machine) or ``forced``.
        ms_per_image: per candidate (``onnx``, ``torch``, ``torch-bf16``): milliseconds per image.
        cosine: per candidate: the smallest cosine similarity to torch fp32 over the probe batch.
    """

    backend: str
    bf16: bool
    source: str = "measured"
    ms_per_image: dict[str, float] = field(default_factory=dict)
    cosine: dict[str, float] = field(default_factory=dict)
    machine: str = ""

    @property
    def name(self) -> str:
        return self.backend + ("-bf16" if self.bf16 else "")

    def describe(self) -> str:
        if self.source == "forced":
            return f"{self.name} (forced)"
        others = ", ".join(f"{k} {v:.2f}" for k, v in sorted(self.ms_per_image.items()) if k != self.name)
        return (f"{self.name}: {self.ms_per_image.get(self.name, float('nan')):.2f} ms/image ({others}; cosine to "
                f"fp32 >= {min(self.cosine.values()) if self.cosine else 1.0:.4f}), {self.source} on this machine")


@functools.lru_cache(maxsize=1)
def _cpuinfo() -> tuple[str, frozenset[str]]:
    """``(model name, feature flags)`` from Linux ``/proc/cpuinfo``, read once per process."""
    fields: dict[str, str] = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():  # the first core's lines
            key, _, value = line.partition(":")
            fields.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    return fields.get("model name", platform.processor()), frozenset(fields.get("flags", "").split())


def cpu_flags() -> set[str]:
    """The CPU's feature flags (Linux ``/proc/cpuinfo``; empty elsewhere)."""
    return set(_cpuinfo()[1])


def has_bf16_units(flags: set[str] | None = None) -> bool:
    """AVX-512 BF16 or AMX bf16: where bf16 autocast can be faster than fp32."""
    f = cpu_flags() if flags is None else flags
    return bool({"avx512_bf16", "amx_bf16"} & f)


def machine_key() -> str:
    """What a measurement depends on besides the model: CPU model and vector flags, cores, versions."""
    model, all_flags = _cpuinfo()
    flags = sorted(f for f in all_flags if f.startswith(("avx", "amx", "fma", "sse4")))
    try:
        import onnxruntime

        ort = onnxruntime.__version__
    except ImportError:
        ort = "none"
    return json.dumps([model, flags, os.cpu_count(), torch.get_num_threads(), torch.__version__, ort])


def candidates(allow_bf16: bool = True) -> list[tuple[str, bool]]:
    from placerec.inference import onnx_backend

    out = [("onnx", False)] if onnx_backend.available() else []
    out.append(("torch", False))
    if allow_bf16 and has_bf16_units():
        out.append(("torch", True))
    return out


def _cache_file(options: EmbedOptions) -> Path:
    from placerec.inference.features import default_cache_dir

    return (options.cache_dir or default_cache_dir()) / "backends.json"


def _key(model: LoadedModel, options: EmbedOptions, allow_bf16: bool) -> str:
    return json.dumps([machine_key(), model.digest, model.config.input_size, options.channels_last, allow_bf16,
                       min(PROBE_BATCH, options.batch_size)])


def _read_cache(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}  # none yet, or damaged: measure again and rewrite


@functools.lru_cache(maxsize=4)
def _probe_images(size: int, n: int) -> np.ndarray:
    """``n`` images of the built-in warehouse (fisheye, ``size`` px, poses along the aisle, sensor noise):
    real-looking inputs for the fidelity check, where random noise would exercise other activations."""
    from placerec.synth.scene import SceneConfig
    from placerec.synth.warehouse import WarehouseScene

    scene = WarehouseScene(SceneConfig(rows=8, cols=3, size=size, seed=11))
    rng = np.random.default_rng(0)
    return np.stack([scene.render(0.3 + 0.3 * (i % 3), 0.3 + 0.6 * i / max(n - 1, 1) * 2, 45.0 * i, 0, rng)
                     for i in range(n)])


def probe_batch(model: LoadedModel, n: int) -> torch.Tensor:
    """``[n, 3, S, S]``: :func:`_probe_images` normalised for ``model``."""
    from placerec.data.omni import normalise

    imgs = _probe_images(model.config.input_size, n)
    cfg = model.config
    return torch.from_numpy(np.stack([normalise(im, cfg.mean, cfg.std, cfg.photometric) for im in imgs]))


def _measure(model: LoadedModel, options: EmbedOptions, cands: list[tuple[str, bool]]
             ) -> tuple[dict[str, float], dict[str, float]]:
    """Milliseconds per image and smallest cosine to torch fp32, per candidate, on a probe batch of
    rendered warehouse images (:func:`probe_batch`)."""
    x = probe_batch(model, min(PROBE_BATCH, options.batch_size))
    ref = run_model(model, x, replace(options, backend="torch", bf16=False))
    ref = ref / np.maximum(np.linalg.norm(ref, axis=1, keepdims=True), 1e-12)
    ms: dict[str, float] = {}
    cos: dict[str, float] = {}
    for backend, bf16 in cands:
        name = backend + ("-bf16" if bf16 else "")
        opt = replace(options, backend=backend, bf16=bf16)
        try:
            out = run_model(model, x, opt)  # warm-up (an ONNX export happens here, once)
            run_model(model, x, opt)
            ts = []
            for _ in range(5):
                t = time.perf_counter()
                out = run_model(model, x, opt)
                ts.append(time.perf_counter() - t)
        except PlacerecError:
            continue
        if backend == "onnx" and onnx_failed(model):
            continue  # it fell back to torch: not a measurement of ONNX Runtime
        o = out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)
        ms[name] = 1000 * float(np.median(ts)) / len(x)
        cos[name] = float((o * ref).sum(1).min())
    return ms, cos


def choose(model: LoadedModel, options: EmbedOptions, allow_bf16: bool = True, remeasure: bool = False
           ) -> BackendChoice:
    """The backend for ``model`` on this machine (see the module docstring)."""
    if options.backend != "auto" or options.bf16:
        return BackendChoice("torch" if options.bf16 and options.backend == "auto" else options.backend,
                             options.bf16, "forced")
    key = _key(model, options, allow_bf16)
    if key in _CHOICES and not remeasure:
        return _CHOICES[key]
    path = _cache_file(options)
    cache = _read_cache(path)
    hit = cache.get(key)
    if isinstance(hit, dict) and not remeasure:
        try:
            c = BackendChoice(**{**hit, "source": "cached"})
            if (c.backend, c.bf16) in candidates(allow_bf16):
                _CHOICES[key] = c
                return c
        except TypeError:
            pass  # an older layout: measure again
    cands = candidates(allow_bf16)
    ms, cos = _measure(model, options, cands)
    names = {b + ("-bf16" if f else "") for b, f in cands}
    ok = [n for n in ms if n in names and cos[n] >= MIN_COSINE]
    best = min(ok, key=lambda n: ms[n]) if ok else "torch"
    c = BackendChoice(best.split("-")[0], best.endswith("-bf16"), "measured", ms, cos, machine_key())
    cache = _read_cache(path)  # another process may have written meanwhile
    cache[key] = asdict(c)
    try:
        from placerec.core.io import write_json

        path.parent.mkdir(parents=True, exist_ok=True)
        write_json(path, cache)
    except OSError as e:  # a read-only cache folder: measure again next time
        log.warning("could not cache the backend choice in %s (%s)", path, e)
        c = replace(c, source="measured (not cached)")
    log.info("backend: %s", c.describe())
    _CHOICES[key] = c
    return c


def effective_options(model: LoadedModel, options: EmbedOptions, allow_bf16: bool = True) -> EmbedOptions:
    """``options`` with ``auto`` replaced by the measured choice (:func:`choose`). bf16 is a
    candidate only where ``allow_bf16`` (queries of an index whose references were embedded in bf16)
    and without a features folder (whose vectors must keep one precision)."""
    if options.backend != "auto" or options.bf16:
        return options
    c = choose(model, options, allow_bf16=allow_bf16 and options.features is None)
    return replace(options, backend=c.backend, bf16=c.bf16)
