"""Retrieval and a linear probe with the initial weights alone: the control every fine-tuning comparison needs.

Builds an index of the training sweeps with each init's backbone *as it is* (no fine-tuning,
GeM pooling) and evaluates it on the held-out sweeps: recall@1/5 and voted cell accuracy. Then
the standard probe of a self-supervised representation (issue #43): a multinomial logistic
regression (C = 1, each dimension standardised, as MAE's probe puts a BatchNorm before its linear layer)
fitted on the frozen, L2-normalised descriptors of the training sweeps' images at the index's yaw views,
each view labelled with its image's cell (the references face one way, the robot's queries any way),
scored on the held-out queries by the cell most probable on average over their views: cell accuracy
and the share within 1 m of the predicted cell's centre. The probe's protocol (standardising, the
views) was settled on a warehouse of seed 0; report it on another seed. An init that is worse here
than the random init has lost information the place task needs; a fine-tuning run that ends below its
own frozen row has been harmed by it.

    python benchmarks/frozen_features.py --data placerec-demo/warehouse \
        --init random --init imagenet:efficientnet_lite0 --init placerec-demo/pretext.pt

``--init`` takes ``random[:MODEL]``, ``imagenet[:MODEL]`` (bundled weights: EfficientNet-Lite0
only) or a placerec checkpoint (its backbone, model and input size).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402

from placerec.evaluation.evaluate import evaluate_index  # noqa: E402
from placerec.inference.build import build_index  # noqa: E402
from placerec.inference.options import EmbedOptions
from placerec.models.embedder import read_checkpoint  # noqa: E402


def _spec(init: str, size: int, tmp: Path) -> dict:
    """build_index keywords for one --init value (a checkpoint's backbone re-pooled with GeM)."""
    if init.endswith(".pt"):
        ck = read_checkpoint(init)
        cfg = ck["embedder"]
        bb = {k[len("backbone."):]: v for k, v in ck["embedder_state"].items() if k.startswith("backbone.")}
        weights = tmp / f"{Path(init).stem}_{abs(hash(init))}.pt"
        torch.save(bb, weights)
        return dict(model=cfg["backbone"], weights=str(weights), input_size=cfg["input_size"], pooling="gem")
    kind, _, model = init.partition(":")
    return dict(model=model or "resnet18", weights=kind, input_size=size, pooling="gem")


def linear_probe(index_dir: Path, manifest: Path, opts: EmbedOptions) -> dict[str, float]:
    """Logistic regression on the frozen descriptors of the index's references at its yaw views (each view
    with its reference's cell: the references face one way, the queries any way), each dimension standardised;
    a query's cell is the most probable on average over its views."""
    import numpy as np
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    from placerec.data.manifest import read_manifest
    from placerec.inference.query import IndexLocalizer

    loc = IndexLocalizer(index_dir, options=opts)
    rows = read_manifest(manifest)
    refs, queries = rows.split("train"), rows.split("test")
    r = loc.rotations
    x_ref, _ = loc.outputs_for_files(refs.files, desc="probe: references")  # [N, R * D]
    labels = np.repeat(np.array([row["cell"] for row in refs.rows]), r)
    xy_of = {c: np.mean([[float(row["x"]), float(row["y"])] for row in refs.rows if row["cell"] == c], axis=0)
             for c in set(labels.tolist())}
    clf = make_pipeline(StandardScaler(), LogisticRegression(max_iter=3000, C=1.0))
    clf.fit(_unit(x_ref.reshape(len(refs.files) * r, -1)), labels)
    out, _ = loc.outputs_for_files(queries.files, desc="probe: queries")  # [Q, R * D]
    views = out.reshape(len(queries.files), r, -1)
    prob = np.mean([clf.predict_proba(_unit(views[:, v])) for v in range(r)], axis=0)  # [Q, C]
    pred = clf[-1].classes_[prob.argmax(axis=1)]
    truth = np.array([row["cell"] for row in queries.rows])
    qxy = np.array([[float(row["x"]), float(row["y"])] for row in queries.rows])
    err = np.linalg.norm(np.array([xy_of[c] for c in pred]) - qxy, axis=1)
    return {"probe_accuracy": float(np.mean(pred == truth)), "probe_within_1m": float(np.mean(err <= 1.0))}


def _unit(x):  # type: ignore[no-untyped-def]
    import numpy as np

    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="a rendered warehouse (manifest.csv with splits)")
    ap.add_argument("--init", action="append", required=True)
    ap.add_argument("--size", type=int, default=64, help="input side for random/imagenet rows")
    ap.add_argument("--name", default="frozen_features", help="results file name in benchmarks/results")
    args = ap.parse_args()
    torch.set_num_threads(2)
    opts = EmbedOptions(workers=0, cache_dir=None)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for init in args.init:
            kw = _spec(init, args.size, Path(tmp))
            t = time.perf_counter()
            idx = Path(tmp) / f"index_{len(rows)}"
            build_index(args.data / "manifest.csv", idx, split="train", options=opts, **kw, overwrite=True)
            rep = evaluate_index(idx, args.data / "manifest.csv", split="test", options=opts, latency_samples=0)
            probe = linear_probe(idx, args.data / "manifest.csv", opts)
            rows.append({"init": init, "model": kw["model"], "input_size": kw["input_size"],
                         "recall@1": rep["recall"]["1"], "recall@5": rep["recall"]["5"],
                         "accuracy": rep["accuracy"], **probe, "queries": rep["queries"],
                         "s": time.perf_counter() - t})
            print(rows[-1], flush=True)
    table = ["| init | model | input | recall@1 | recall@5 | voted cell accuracy | linear probe: cell accuracy | "
             "probe within 1 m |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        table.append(f"| {r['init']} | {r['model']} | {r['input_size']} px | {100 * r['recall@1']:.1f}% | "
                     f"{100 * r['recall@5']:.1f}% | {100 * r['accuracy']:.1f}% | {100 * r['probe_accuracy']:.1f}% | "
                     f"{100 * r['probe_within_1m']:.1f}% |")
    cmd = "python benchmarks/frozen_features.py " + " ".join(sys.argv[1:])
    write(args.name, {"machine": machine(), "command": cmd, "data": str(args.data), "rows": rows},
          f"Frozen backbones (no fine-tuning, GeM), {rows[0]['queries']} held-out queries.\n\n" + "\n".join(table))


if __name__ == "__main__":
    main()
