"""Why does the radial-patch init lose to a random one? One factor at a time, 3 seeds (issue #43).

Each seed is its own robot-revisits warehouse (``placerec synth warehouse WH --sweeps 6 --rows 24
--size 128 --unlabelled 800 --seed S``: 576 references, 288 held-out robot queries, 144 cells, 800
unlabelled images). From the default pretext (3 patches, absolute labels, ±30°, 10 epochs, Adam 1e-3,
64 px: ``placerec pretrain``'s defaults) one factor changes per row:

- labels: relative offsets under any rotation (``--labels relative --max-rotation 180``);
- patches: 4 (absolute, ±22.5°);
- budget: 3 and 30 pretext epochs;
- transfer depth: stages 1, 1-2, 1-3 of the pretext (ResNet18's stages: stem, layer1, layer2, layer3,
  layer4), the later ones at the random init (``--init-stages``); the probes read layer3 and layer4;
- BatchNorm statistics: the pretext's convolutions with the random init's statistics (0, 1), or with
  statistics re-estimated on the references' full images;
- fine-tuning: ``placerec train`` from the random init and from the pretext's stages 1-3 (the demo's
  row), 1-2 and 1 at 6 epochs, and the random init, stages 1-2 and stage 1 at 15 (batch 32, ±10° yaw
  augmentation: the demo's). Only transfer depth and the fine-tuning budget are fine-tuned: the
  frozen rows place what the pretext adds to the random init in its first stages, and every other
  factor loses there already.

Frozen rows (no fine-tuning; the descriptor and probes of benchmarks/frozen_features.py): recall@1 of an
index of the references at 4 yaw views, within 1 m and by cell, the linear probe's cell accuracy, and a
**heading probe**: a logistic regression from one view's descriptor to the query's heading in 4 bins of
90°, 5-fold cross-validated on the held-out queries (which face every way). A pretext that teaches the
heading rather than the place shows as a heading probe above the untrained network's with a cell probe
below it. Fine-tuned rows: recall@1 within 1 m of the classifier's embedding, and its cell accuracy.
Every row is paired by seed with the untrained network (frozen) or the random init (fine-tuned) and
reported as the mean and the spread (min to max) of those differences.

    python benchmarks/pretext_ablation.py --work /tmp/abl --seeds 1 2 3

Resumable: every pretext, checkpoint and row is kept under ``--work``; a rerun computes only what is missing.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402
from frozen_features import _spec, linear_probe  # noqa: E402
from transfer_study import _finished, run  # noqa: E402

from placerec.evaluation.evaluate import evaluate_index  # noqa: E402
from placerec.inference.build import build_index  # noqa: E402
from placerec.inference.options import EmbedOptions  # noqa: E402
from placerec.models.embedder import embedder_from_checkpoint, read_checkpoint, save_checkpoint  # noqa: E402
from placerec.training.init import TrainSpec, init_embedder  # noqa: E402
from placerec.training.pretext import RadialPatchTask  # noqa: E402
from placerec.training.pretrain import pretrain  # noqa: E402
from placerec.training.trainer import OptimConfig  # noqa: E402

# name -> (patches, labels, max rotation, epochs)
PRETEXTS = {
    "default": (3, "absolute", 30.0, 10),
    "relative": (3, "relative", 180.0, 10),
    "patches4": (4, "absolute", 22.5, 10),
    "epochs3": (3, "absolute", 30.0, 3),
    "epochs30": (3, "absolute", 30.0, 30),
}
FROZEN = [  # (row, what it changes)
    ("untrained", "the control: the random init, no training"),
    ("default", "the default pretext, whole backbone"),
    ("relative", "labels: relative, any rotation"),
    ("patches4", "patches: 4"),
    ("epochs3", "budget: 3 pretext epochs"),
    ("epochs30", "budget: 30 pretext epochs"),
    ("default:1", "transfer depth: the pretext's stem (stage 1), the rest random"),
    ("default:2", "transfer depth: stem and layer1 (stages 1-2)"),
    ("default:3", "transfer depth: stem, layer1, layer2 (stages 1-3: what the demo fine-tunes from)"),
    ("default#bn-init", "BatchNorm: the pretext's convolutions, the random init's statistics"),
    ("default#bn-refs", "BatchNorm: statistics re-estimated on the references"),
]
FINETUNE = [  # (row, epochs, what it changes): transfer depth and the fine-tuning budget, where the frozen rows
    # say the pretext's place information lives (stages 1-2); the other factors lose already frozen
    ("random", 6, "fine-tuned from the random init, 6 epochs (the pair of every fine-tuned row)"),
    ("default:3", 6, "the default pretext, stages 1-3: stem, layer1, layer2 (the demo's row)"),
    ("default:2", 6, "transfer depth: stages 1-2 (stem, layer1)"),
    ("default:1", 6, "transfer depth: stage 1 (the stem)"),
    ("random", 15, "fine-tuning budget: 15 epochs, random init"),
    ("default:2", 15, "fine-tuning budget: 15 epochs, stages 1-2"),
    ("default:1", 15, "fine-tuning budget: 15 epochs, stage 1"),
]


def warehouse(work: Path, seed: int) -> Path:
    wh = work / f"s{seed}" / "wh"
    if not (wh / "manifest.csv").is_file() or not (wh / "unlabelled").is_dir():
        subprocess.run(["placerec", "synth", "warehouse", str(wh), "--sweeps", "6", "--rows", "24", "--size", "128",
                        "--unlabelled", "800", "--seed", str(seed), "--workers", "2", "-q", "--overwrite"], check=True)
    return wh


def pretext(work: Path, seed: int, name: str) -> Path:
    n, labels, rot, epochs = PRETEXTS[name]
    ck = work / f"s{seed}" / f"pretext_{name}.pt"
    if not _finished(ck, epochs):
        ck.unlink(missing_ok=True)
        pretrain(warehouse(work, seed) / "unlabelled", ck,
                 RadialPatchTask(n, out_size=64, labels=labels, max_rotation_deg=rot), model="resnet18",
                 optim=OptimConfig(epochs=epochs, batch=32, optimizer="adam", lr=1e-3, seed=0), workers=0,
                 overwrite=True)
    return ck


def frozen_checkpoint(work: Path, seed: int, row: str) -> Path:
    """The checkpoint a frozen row embeds with: a pretext, its first stages on the random init, or
    its convolutions with other BatchNorm statistics."""
    base, _, k = row.partition(":")
    base, _, bn = base.partition("#")
    ck = pretext(work, seed, base)
    if not k and not bn:
        return ck
    out = work / f"s{seed}" / f"frozen_{row.replace(':', '_s').replace('#', '_')}.pt"
    if out.is_file():
        return out
    if k:
        emb = init_embedder(TrainSpec(model="resnet18", init=str(ck), size=64, init_stages=int(k)), 0, "gem")
    else:
        emb = embedder_from_checkpoint(read_checkpoint(ck), str(ck))
        for m in emb.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.reset_running_stats()
        if bn == "bn-refs":
            _reestimate_bn(emb, warehouse(work, seed))
    save_checkpoint(out, emb)
    return out


def _reestimate_bn(emb, wh: Path) -> None:  # type: ignore[no-untyped-def]
    """BatchNorm running statistics as the cumulative average over the references' full images."""
    from placerec.data.camera import resolve_geometry
    from placerec.data.manifest import read_manifest
    from placerec.data.omni import load_and_preprocess

    refs = read_manifest(wh / "manifest.csv").split("train")
    geo, cfg = resolve_geometry(refs), emb.config
    x = torch.from_numpy(np.stack([load_and_preprocess(f, geo, cfg.input_size, cfg.mean, cfg.std, cfg.photometric)
                                   for f in refs.files]))
    for m in emb.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.momentum = None  # a cumulative average
    emb.train()
    with torch.no_grad():
        for i in range(0, len(x), 64):
            emb(x[i:i + 64])
    emb.eval()


def heading_probe(index_dir: Path, manifest: Path, opts: EmbedOptions) -> float:
    """5-fold cross-validated accuracy of a logistic regression from the first view's descriptor to the
    query's heading in 4 bins of 90° centred on 0, 90, 180 and 270°."""
    from sklearn.linear_model import LogisticRegression
    from sklearn.model_selection import StratifiedKFold, cross_val_score
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    from placerec.data.manifest import read_manifest
    from placerec.inference.query import IndexLocalizer

    queries = read_manifest(manifest).split("test")
    loc = IndexLocalizer(index_dir, options=opts)
    out, _ = loc.outputs_for_files(queries.files, desc="probe: headings")
    x = out.reshape(len(queries.files), loc.rotations, -1)[:, 0]
    y = np.round(np.array([float(r["heading"]) for r in queries.rows]) % 360 / 90).astype(int) % 4
    folds = StratifiedKFold(5, shuffle=True, random_state=0)
    clf = make_pipeline(StandardScaler(), LogisticRegression(max_iter=3000, C=1.0))
    return float(cross_val_score(clf, x, y, cv=folds).mean())


def frozen_row(work: Path, seed: int, row: str) -> dict:
    done = work / f"s{seed}" / "rows" / f"frozen_{row}.json"
    if done.is_file():
        return json.loads(done.read_text())
    wh = warehouse(work, seed)
    opts = EmbedOptions(workers=0, cache_dir=None)
    tmp = work / f"s{seed}" / "tmp"
    tmp.mkdir(parents=True, exist_ok=True)
    kw = _spec("random:resnet18" if row == "untrained" else str(frozen_checkpoint(work, seed, row)), 64, tmp)
    t = time.perf_counter()
    idx = tmp / "index"
    build_index(wh / "manifest.csv", idx, split="train", options=opts, **kw, overwrite=True)
    rep = evaluate_index(idx, wh / "manifest.csv", split="test", options=opts, latency_samples=0)
    res = {"row": row, "seed": seed, "recall@1_1m": rep["recall_radius"]["1"]["1"], "recall@1": rep["recall"]["1"],
           **linear_probe(idx, wh / "manifest.csv", opts), "heading_probe": heading_probe(idx, wh / "manifest.csv", opts),
           "s": time.perf_counter() - t}
    done.parent.mkdir(parents=True, exist_ok=True)
    done.write_text(json.dumps(res))
    return res


def finetune_row(work: Path, seed: int, row: str, epochs: int) -> dict:
    base, _, k = row.partition(":")
    init = "random" if base == "random" else str(pretext(work, seed, base)) + (f":{k}" if k else "")
    out = work / f"s{seed}" / f"finetune_e{epochs}"  # run()'s cache names carry no epoch count
    out.mkdir(parents=True, exist_ok=True)
    res = run(warehouse(work, seed), out, init, seed, epochs, "resnet18", batch=32, yaw=10.0)
    return {"row": row, "epochs": epochs, "seed": seed, **res}


def _paired(rows: list[dict], pair: list[dict], key: str) -> str:
    d = 100 * np.array([r[key] - p[key] for r, p in zip(rows, pair)])
    return f"{d.mean():+.1f} [{d.min():+.1f}, {d.max():+.1f}]"


def _mean(rows: list[dict], key: str) -> str:
    return f"{100 * np.mean([r[key] for r in rows]):.1f}%"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, required=True, help="folder for warehouses, pretexts, runs and rows")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--name", default="pretext_ablation")
    ap.add_argument("--frozen-only", action="store_true", help="skip the fine-tuning rows")
    args = ap.parse_args()
    torch.set_num_threads(2)
    frozen = {r: [frozen_row(args.work, s, r) for s in args.seeds] for r, _ in FROZEN}
    tables = [f"Seeds (one warehouse each) {', '.join(map(str, args.seeds))}; mean over seeds, then the "
              "paired difference to the untrained network: mean [min, max] over seeds, points.", "",
              "Frozen (no fine-tuning):", "",
              "| row | recall@1 within 1 m | vs untrained | linear probe: cell | vs untrained | heading probe (4 bins) "
              "| vs untrained |", "|---|---|---|---|---|---|---|"]
    ctrl = frozen["untrained"]
    for r, what in FROZEN:
        rs = frozen[r]
        tables.append(f"| {what} | {_mean(rs, 'recall@1_1m')} | {_paired(rs, ctrl, 'recall@1_1m')} | "
                      f"{_mean(rs, 'probe_accuracy')} | {_paired(rs, ctrl, 'probe_accuracy')} | "
                      f"{_mean(rs, 'heading_probe')} | {_paired(rs, ctrl, 'heading_probe')} |")
    tuned: dict[tuple[str, int], list[dict]] = {}
    if not args.frozen_only:
        tuned = {(r, e): [finetune_row(args.work, s, r, e) for s in args.seeds] for r, e, _ in FINETUNE}
        tables += ["", "Fine-tuned (`placerec train --task classify`, batch 32, ±10° yaw), paired with the random "
                   "init at the same epochs:", "",
                   "| row | epochs | recall@1 within 1 m | vs random | classifier cell accuracy | vs random |",
                   "|---|---|---|---|---|---|"]
        for r, e, what in FINETUNE:
            rs, pair = tuned[(r, e)], tuned[("random", e)]
            tables.append(f"| {what} | {e} | {_mean(rs, 'recall@1_1m')} | {_paired(rs, pair, 'recall@1_1m')} | "
                          f"{_mean(rs, 'accuracy')} | {_paired(rs, pair, 'accuracy')} |")
    cmd = "python benchmarks/pretext_ablation.py " + " ".join(sys.argv[1:])
    write(args.name, {"machine": machine(), "command": cmd, "frozen": frozen,
                      "finetuned": {f"{r}@{e}": v for (r, e), v in tuned.items()}}, "\n".join(tables))


if __name__ == "__main__":
    main()
