"""Multi-scale pooling (issue #32 part 1: "an option if it pays"): does averaging the descriptors of
one image seen at two network input sizes beat either size alone on the built-in hard split?

Descriptors of the 8 training sweeps (references) and the 3 held-out days (robot queries) at 64 and
96 px (EfficientNet-Lite0, ImageNet, GeM, the model's own normalisation, one view), and their
L2-normalised sum; exact L2 search; recall@1 within 1 m. The untrained control beside it.

    python benchmarks/multiscale.py --data /tmp/b/wh
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import faiss
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402

from placerec.data.camera import resolve_geometry  # noqa: E402
from placerec.data.manifest import read_manifest  # noqa: E402
from placerec.inference.embed import embed_manifest  # noqa: E402
from placerec.inference.options import EmbedOptions  # noqa: E402
from placerec.models.embedder import load_model  # noqa: E402


def recall(refs: np.ndarray, qs: np.ndarray, ref_xy: np.ndarray, q_xy: np.ndarray) -> float:
    index = faiss.IndexFlatL2(refs.shape[1])
    index.add(np.ascontiguousarray(refs, dtype=np.float32))
    _, ids = index.search(np.ascontiguousarray(qs, dtype=np.float32), 1)
    return float((np.hypot(*(ref_xy[ids[:, 0]] - q_xy).T) <= 1.0).mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, required=True)
    args = ap.parse_args()
    m = read_manifest(args.data / "manifest.csv")
    train, test = m.split("train"), m.split("test")
    geo = resolve_geometry(m)
    opts = EmbedOptions(workers=2, cache_dir=None)
    rows = []
    for name, model, weights in (("EfficientNet-Lite0 (ImageNet)", "efficientnet_lite0", None),
                                 ("ResNet18 (random: untrained control)", "resnet18", "random")):
        vec = {}
        for size in (64, 96):
            lm = load_model(model, weights=weights, input_size=size)
            vec[size] = (embed_manifest(lm, train, geo, opts)[0], embed_manifest(lm, test, geo, opts)[0])
        both = [v / np.linalg.norm(v, axis=1, keepdims=True) for v in
                (vec[64][0] + vec[96][0], vec[64][1] + vec[96][1])]
        row = {"model": name, "64 px": recall(*vec[64], train.xy(), test.xy()),
               "96 px": recall(*vec[96], train.xy(), test.xy()),
               "64 + 96 px": recall(both[0], both[1], train.xy(), test.xy())}
        print(row, flush=True)
        rows.append(row)
    cols = ["64 px", "96 px", "64 + 96 px"]
    md = (f"Hard split, {len(test)} robot queries, {len(train)} references; recall@1 within 1 m, one view, GeM.\n\n"
          "| embedder | " + " | ".join(cols) + " |\n|---|---|---|---|\n"
          + "".join(f"| {r['model']} | " + " | ".join(f"{100 * r[c]:.1f}%" for c in cols) + " |\n" for r in rows))
    write("multiscale", {"machine": machine(), "command": "python benchmarks/multiscale.py " + " ".join(sys.argv[1:]),
                         "rows": rows}, md)


if __name__ == "__main__":
    main()
