"""int8 embedders: static post-training quantisation calibrated on the user's own reference images
(``placerec index build --int8``).

The embedder is exported to ONNX (:mod:`placerec.inference.onnx_backend`) and quantised by ONNX Runtime
(``quantize_static``: QDQ format, int8 weights per output channel, uint8 activations whose ranges
come from running the calibration images through the network). ONNX Runtime runs the result with
VNNI / AMX int8 instructions where the CPU has them.

int8 changes the vectors more than bf16 does, so it is never chosen silently: :func:`check` embeds
probe references (not used for calibration) both ways and reports the cosine of each int8 vector
to its fp32 vector and recall@1 by place label (leave-one-out among the probes) for both. The
build keeps int8 only when recall@1 is not more than :data:`MAX_RECALL_DROP` below fp32 and every
cosine is at least :data:`MIN_COSINE`; otherwise it says so and builds in fp32.

The quantised model travels inside the index directory (``embedder.int8.onnx``, its SHA-256 in
``meta.json``), so ``query``, ``evaluate``, ``serve`` and ``index add`` run the same int8 network
without flags.
"""

from __future__ import annotations

import hashlib
import logging
import tempfile
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from placerec.core.errors import PlacerecError
from placerec.models.embedder import LoadedModel

log = logging.getLogger(__name__)

INT8_FILE = "embedder.int8.onnx"
CALIBRATION_IMAGES = 64
PROBE_IMAGES = 512
MIN_COSINE = 0.98
MAX_RECALL_DROP = 0.005  # 0.5 points of recall@1
MIN_PROBES = 50  # fewer counted probes cannot show a change of recall@1: int8 is refused then
_SESSIONS: dict[str, Any] = {}  # sha256 of the model bytes -> ONNX Runtime session
_BYTES: dict[str, bytes] = {}  # sha256 -> the model bytes (sent to Ray actors, which register them again)


def available() -> bool:
    try:
        import onnx  # noqa: F401
        import onnxruntime.quantization  # noqa: F401
    except ImportError:
        return False
    return True


def quantize(model: LoadedModel, calibration: np.ndarray, batch: int = 8) -> bytes:
    """The int8 ONNX model of ``model``, calibrated on ``calibration`` ``[N, 3, S, S]`` (preprocessed
    images as the embedder sees them)."""
    if not available():
        raise PlacerecError("--int8 needs onnx and onnxruntime; pip install onnx onnxruntime")
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    from placerec.inference.onnx_backend import export_onnx

    class Reader(CalibrationDataReader):  # type: ignore[misc]
        def __init__(self) -> None:
            self.batches = iter([calibration[i:i + batch] for i in range(0, len(calibration), batch)])

        def get_next(self) -> dict[str, np.ndarray] | None:
            x = next(self.batches, None)
            return None if x is None else {"images": np.ascontiguousarray(x, dtype=np.float32)}

    with tempfile.TemporaryDirectory(prefix="placerec-int8-") as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fp32, pre, q = Path(tmp) / "fp32.onnx", Path(tmp) / "pre.onnx", Path(tmp) / "int8.onnx"
        export_onnx(model, fp32)
        quant_pre_process(str(fp32), str(pre))
        root = logging.getLogger()
        handlers, level = list(root.handlers), root.level
        try:
            quantize_static(str(pre), str(q), Reader(), quant_format=QuantFormat.QDQ, per_channel=True,
                            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                            calibrate_method=CalibrationMethod.MinMax)
        finally:  # ORT's quantiser calls logging.basicConfig: every later line would print twice
            for h in root.handlers[:]:
                if h not in handlers:
                    root.removeHandler(h)
            root.setLevel(level)
        return q.read_bytes()


def digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def register(data: bytes) -> str:
    """Open an ONNX Runtime session for int8 model bytes (once per process); returns its key."""
    key = digest(data)
    if key not in _SESSIONS:
        import onnxruntime as ort

        from placerec.inference.onnx_backend import session_options

        try:
            _SESSIONS[key] = ort.InferenceSession(data, session_options(), providers=["CPUExecutionProvider"])
        except Exception as e:  # damaged bytes
            raise PlacerecError(f"the index's int8 model ({INT8_FILE}) does not load ({type(e).__name__}); "
                                "rebuild the index with placerec index build --int8") from None
        _BYTES[key] = data
    return key


def registered_bytes(key: str) -> bytes:
    """The int8 model bytes registered under ``key`` (for another process to :func:`register`)."""
    if key not in _BYTES:
        raise PlacerecError("the int8 embedder is not loaded in this process; open the index it belongs to")
    return _BYTES[key]


def run(key: str, batch: Any) -> np.ndarray:
    """``[B, 3, S, S]`` (torch or numpy) -> ``[B, D]`` float32 through a registered int8 session."""
    sess = _SESSIONS.get(key)
    if sess is None:
        raise PlacerecError("the int8 embedder is not loaded in this process; open the index it belongs to")
    x = batch.contiguous().numpy() if hasattr(batch, "contiguous") else np.ascontiguousarray(batch)
    return sess.run(["embeddings"], {"images": x.astype(np.float32, copy=False)})[0]


def recall_at_1(vectors: np.ndarray, labels: np.ndarray) -> tuple[float, int]:
    """Leave-one-out recall@1 by label among ``vectors``, over the rows whose label occurs at least
    twice (the others cannot be found). Returns ``(recall, rows counted)``."""
    v = vectors / np.maximum(np.linalg.norm(vectors, axis=1, keepdims=True), 1e-12)
    d = -(v @ v.T)
    np.fill_diagonal(d, np.inf)
    _, inverse, counts = np.unique(labels, return_inverse=True, return_counts=True)
    rows = np.flatnonzero(counts[inverse] >= 2)
    if len(rows) == 0:
        return float("nan"), 0
    nn = np.argmin(d[rows], axis=1)
    return float(np.mean(labels[nn] == labels[rows])), int(len(rows))


def position_labels(xy: np.ndarray) -> np.ndarray | None:
    """Labels that group probes lying within 1.5x the median nearest-neighbour spacing of each other
    (connected groups), for maps where each place was seen once; None without finite x,y."""
    if not np.isfinite(xy).all() or len(xy) < 2:
        return None
    d = np.linalg.norm(xy[:, None] - xy[None], axis=2)
    np.fill_diagonal(d, np.inf)
    r = 1.5 * float(np.median(d.min(1)))
    near = d <= r
    label = -np.ones(len(xy), np.int64)
    for i in range(len(xy)):  # flood fill
        if label[i] >= 0:
            continue
        label[i], stack = i, [i]
        while stack:
            j = stack.pop()
            for k in np.flatnonzero(near[j] & (label < 0)):
                label[k] = i
                stack.append(int(k))
    return label.astype(str)


def check(fp32: np.ndarray, int8: np.ndarray, labels: np.ndarray | None) -> dict[str, Any]:
    """How far int8 vectors are from fp32 ones on the same probe images (see the module docstring).

    ``labels``: what counts as the same place for recall@1: place labels, or (where every place was
    seen once) labels of position neighbourhoods (:func:`position_labels`)."""
    a = fp32 / np.maximum(np.linalg.norm(fp32, axis=1, keepdims=True), 1e-12)
    b = int8 / np.maximum(np.linalg.norm(int8, axis=1, keepdims=True), 1e-12)
    cos = (a * b).sum(1)
    out: dict[str, Any] = {"probes": int(len(cos)), "cosine_min": float(cos.min()), "cosine_mean": float(cos.mean())}
    d32, d8 = -(a @ a.T), -(b @ b.T)
    np.fill_diagonal(d32, np.inf)
    np.fill_diagonal(d8, np.inf)
    out["top1_agreement"] = float(np.mean(d32.argmin(1) == d8.argmin(1)))
    n = 0
    if labels is not None:
        r32, n = recall_at_1(fp32, labels)
        r8, _ = recall_at_1(int8, labels)
        out.update({"recall_at_1_fp32": r32 if n else None, "recall_at_1_int8": r8 if n else None})
    out["recall_rows"] = n
    reasons = []
    if out["cosine_min"] < MIN_COSINE:
        reasons.append(f"smallest cosine to fp32 {out['cosine_min']:.4f} < {MIN_COSINE}")
    if n < MIN_PROBES:
        reasons.append(f"only {n} probes could be counted (at least {MIN_PROBES} are needed to see recall@1 move "
                       "by a few points: a map with more references, or places seen more than once)")
    elif out["recall_at_1_fp32"] - out["recall_at_1_int8"] > max(MAX_RECALL_DROP, 1.0 / n) + 1e-9:
        reasons.append(f"recall@1 {100 * out['recall_at_1_int8']:.1f}% vs fp32 {100 * out['recall_at_1_fp32']:.1f}%")
    out["accepted"] = not reasons
    out["why_not"] = "; ".join(reasons)
    return out
