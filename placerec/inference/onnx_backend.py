"""ONNX export and an ONNX Runtime inference backend for embedders.

``export_onnx`` writes an embedder as ONNX (opset 17, dynamic batch: input ``images``
``[N, 3, S, S]`` float32 normalised RGB, output ``embeddings`` ``[N, D]`` L2-normalised), with
placerec's config and weights digest in the model's metadata. ``ort_session`` returns a cached
ONNX Runtime session for a loaded model (exported once into the cache folder), which
``placerec.inference.embed`` uses as the default CPU backend; torch is the fallback.
"""

from __future__ import annotations

import json
import logging
import os
import warnings
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from placerec.core.cpus import cpu_count
from placerec.core.errors import PlacerecError
from placerec.core.io import atomic_path
from placerec.models.embedder import LoadedModel

log = logging.getLogger(__name__)

OPSET = 17
_sessions: dict[tuple[str, int], Any] = {}  # the most recent sessions, oldest first
MAX_SESSIONS = 2  # each holds its arena of activations: one per model ever run kept them all (evaluate --compare)


def release_sessions() -> None:
    """Drop every kept session (and its arena): for a caller that is done with its models, as
    ``evaluate --compare`` is with each variant (two sessions kept made its peak 2.3 GB instead of 1.6 GB)."""
    _sessions.clear()


def available() -> bool:
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return True


def export_onnx(model: LoadedModel, path: str | Path, opset: int = OPSET) -> Path:
    """Export ``model.embedder`` to ONNX at ``path`` (atomically)."""
    net = model.embedder.eval()
    s = model.config.input_size
    x = torch.zeros(2, 3, s, s)
    path = Path(path)
    with atomic_path(path) as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(net, (x,), str(tmp), input_names=["images"], output_names=["embeddings"],
                          dynamic_axes={"images": {0: "batch"}, "embeddings": {0: "batch"}}, opset_version=opset,
                          dynamo=False)
        _add_metadata(tmp, {"placerec_digest": model.digest, "placerec_config": json.dumps(asdict(model.config)),
                            "placerec_spec": model.source})
    return path


def _add_metadata(path: Path, meta: dict[str, str]) -> None:
    try:
        import onnx
    except ImportError:
        return
    m = onnx.load(str(path))
    for k, v in meta.items():
        p = m.metadata_props.add()
        p.key, p.value = k, v
    onnx.save(m, str(path))


def session_options(threads: int | None = None) -> Any:
    """ONNX Runtime options for placerec's sessions (fp32 exports and int8 models alike): all cores
    within an operator, one across, subnormals flushed (as :func:`placerec.inference.backends.flush_denormals`),
    and threads that sleep between runs: a spinning pool held the cores the search needs next (query p50 on
    the demo's map 91.7 -> 42.6 ms from this alone, benchmarks/query_latency.py; batch throughput unchanged)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads or cpu_count()
    opts.add_session_config_entry("session.set_denormal_as_zero", "1")
    opts.inter_op_num_threads = 1
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return opts


def ort_session(model: LoadedModel, cache_dir: Path | None, threads: int | None = None) -> Any:
    """A cached ONNX Runtime session for the model (exported on first use).

    A cached export is trusted only when the digest in its metadata is the model's and it
    reproduces the torch output on a probe input; otherwise it is exported again, so a wrong
    file in the cache can never put wrong vectors into an index or the embedding cache.
    """
    import onnxruntime as ort

    key = (model.digest, model.config.input_size)
    if key in _sessions:
        _sessions[key] = _sessions.pop(key)  # the most recent last
        return _sessions[key]
    folder = (cache_dir or Path(os.environ.get("TMPDIR", "/tmp")) / "placerec-onnx") / "onnx"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{model.digest[:24]}_{model.config.input_size}.onnx"
    opts = session_options(threads)
    sess = None
    if path.is_file():
        try:
            sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
            problem = _verify(sess, model)
        except Exception as e:  # a damaged cached export
            problem = f"unreadable ({type(e).__name__})"
        if problem:
            log.warning("cached ONNX model %s %s; exporting it again", path, problem)
            sess = None
    if sess is None:
        export_onnx(model, path)
        sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        problem = _verify(sess, model)
        if problem:
            raise RuntimeError(f"fresh ONNX export {problem}")
    _sessions[key] = sess
    while len(_sessions) > MAX_SESSIONS:
        del _sessions[next(iter(_sessions))]
    return sess


def _verify(sess: Any, model: LoadedModel, tol: float = 1e-3) -> str | None:
    """None when the session is this model's export, else what is wrong with it."""
    import numpy as np

    meta = sess.get_modelmeta().custom_metadata_map
    if meta.get("placerec_digest") != model.digest:
        return f"was exported from another model (digest {str(meta.get('placerec_digest'))[:12]})"
    s = model.config.input_size
    x = np.random.default_rng(0).normal(size=(1, 3, s, s)).astype(np.float32)
    with torch.inference_mode():
        ref = model.embedder.eval()(torch.from_numpy(x)).numpy()
    got = sess.run(["embeddings"], {"images": x})[0]
    if got.shape != ref.shape or not np.abs(got - ref).max() < tol:
        return "does not reproduce the model's output"
    return None


def run_ort(session: Any, batch: torch.Tensor) -> Any:
    x = batch.contiguous().numpy()
    return session.run(["embeddings"], {"images": x})[0]


def check_parity(model: LoadedModel, path: str | Path, n: int = 4, seed: int = 0) -> float:
    """Max abs difference between torch and ONNX Runtime outputs on random inputs."""
    import numpy as np
    import onnxruntime as ort

    s = model.config.input_size
    x = torch.from_numpy(np.random.default_rng(seed).normal(size=(n, 3, s, s)).astype(np.float32))
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    with torch.inference_mode():
        ref = model.embedder.eval()(x).numpy()
    got = sess.run(["embeddings"], {"images": x.numpy()})[0]
    if got.shape != ref.shape:
        raise PlacerecError(f"{path}: ONNX output {got.shape} differs from torch {ref.shape}")
    return float(np.abs(got - ref).max())
