"""Helpers shared by the benchmarks: machine description, timing, JSON + markdown output."""

from __future__ import annotations

import json
import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from placerec.core.cpus import cpu_count  # noqa: E402

OUT = Path(__file__).parent / "results"


def machine() -> dict[str, Any]:
    import faiss
    import torch

    cpu = platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    flags = ""
    try:
        txt = Path("/proc/cpuinfo").read_text()
        flags = " ".join(sorted({f for f in ("avx2", "avx512f", "avx512_bf16", "avx512_vnni", "amx_bf16", "amx_int8") if f" {f}" in txt}))
    except OSError:
        pass
    return {"cpu": cpu, "cores": cpu_count(), "simd": flags, "python": platform.python_version(),
            "torch": torch.__version__, "torch_threads": torch.get_num_threads(), "faiss": faiss.__version__,
            "numpy": np.__version__}


def timeit(fn: Callable[[], Any], repeat: int = 5, warmup: int = 1) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def write(name: str, data: dict[str, Any], table: str) -> Path:
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / f"{name}.json").write_text(json.dumps(data, indent=2, default=float) + "\n")
    m = data["machine"]
    md = (f"# {name}\n\nMachine: {m['cpu']}, {m['cores']} cores ({m['simd'] or 'no AVX-512/AMX'}), "
          f"torch {m['torch']}, faiss {m['faiss']}. Command: `{data['command']}`.\n\n{table}\n")
    (OUT / f"{name}.md").write_text(md)
    print(md)
    return OUT / f"{name}.md"
