"""What ``--backend auto`` picks on this machine, and what it buys (issue #17, item 1).

For each embedder, :func:`placerec.inference.backends.choose` times ONNX Runtime fp32, torch fp32 and (where
the CPU has bf16 units) torch bf16 autocast on a probe batch of 8 and keeps the fastest whose
vectors match torch fp32 (cosine >= 0.999). Reported as ratios to the anchors measured in the
same run (the old default, ONNX Runtime fp32; and eager torch fp32), with the CPU's flags.

    python benchmarks/backend_choice.py
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402

from placerec.inference.backends import choose, has_bf16_units  # noqa: E402
from placerec.inference.options import EmbedOptions
from placerec.models.embedder import load_model  # noqa: E402

MODELS = (("resnet18", 224), ("resnet18", 64), ("efficientnet_lite0", 224), ("efficientnet_lite0", 64))


def main() -> None:
    rows = []
    for name, size in MODELS:
        m = load_model(name, input_size=size)
        c = choose(m, EmbedOptions(cache_dir=Path(tempfile.mkdtemp())), remeasure=True)
        rows.append({"model": name, "input": size, "chosen": c.name, "ms_per_image": c.ms_per_image,
                     "cosine": c.cosine, "speedup_vs_onnx": c.ms_per_image.get("onnx", float("nan"))
                     / c.ms_per_image[c.name], "speedup_vs_torch_fp32": c.ms_per_image["torch"]
                     / c.ms_per_image[c.name]})
        print(rows[-1], flush=True)
    t = [f"bf16 units: {'yes' if has_bf16_units() else 'no'}. Probe batch 8, median of 5 runs.", "",
         "| model | input | chosen | ms/image: onnx / torch / torch-bf16 | bf16 cosine to fp32 | chosen vs ONNX | "
         "chosen vs torch fp32 |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        ms = r["ms_per_image"]
        t.append(f"| {r['model']} | {r['input']} | {r['chosen']} | "
                 + " / ".join(f"{ms[k]:.2f}" if k in ms else "-" for k in ("onnx", "torch", "torch-bf16"))
                 + f" | {r['cosine'].get('torch-bf16', float('nan')):.5f} | {r['speedup_vs_onnx']:.2f}x | "
                 f"{r['speedup_vs_torch_fp32']:.2f}x |")
    write("backend_choice", {"machine": machine(), "command": "python benchmarks/backend_choice.py", "rows": rows},
          "\n".join(t))


if __name__ == "__main__":
    main()
