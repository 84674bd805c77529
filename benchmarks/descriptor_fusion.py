"""Can one descriptor keep the layout where it pays (Nordland, the warehouse, the street) and the global
pooling where framing varies (the IE tower's floors, where mb5+mb6:3x3 lost 5.2 points to it)? Issue #41's
"never below global pooling", measured on the real development suite and the seed-0 warehouse.

One forward pass per image (and per yaw view of a query, as the index's search turns it) gives the stage
maps mb5, mb6 and the last of ImageNet EfficientNet-Lite0; every row is built from them with the library's
own pooling (:func:`placerec.models.pooling.pool_regions`, GeM p 3), searched exactly (squared L2, the best
of a query's views). The two rows the library ships (``--descriptor global`` and the default mb5+mb6:3x3)
reproduce ``descriptors.py``'s through ``index build`` and ``evaluate`` to the query on the sets without a yaw
search (a check on this path; the development run searched 4 views where index build now takes 8).
Rows:
- concatenations: each part L2-normalised, then scaled by the square root of its weight (the weight is its
  share of the squared distance);
- a spatial pyramid of mb5+mb6 (global, 2x2 and 3x3 levels, a third each);
- late fusion: each query's distances under the two descriptors standardised over the references (z-scores)
  and added, the global's times a;
- the untrained control: random-weight Lite0, mb5+mb6:3x3.
Each cell: recall@1, and (+a/-b) the queries right only with the row / only with the old global descriptor.

    python benchmarks/real_suite_data.py --sources /work/.mirror --out /work/suite
    python benchmarks/descriptor_fusion.py --suite /work/suite --work /tmp/fusion
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402
from descriptors import render_warehouse, sign_test  # noqa: E402

from placerec.data.camera import resolve_geometry  # noqa: E402
from placerec.data.manifest import read_manifest  # noqa: E402
from placerec.inference.build import QUERY_ROTATIONS  # noqa: E402
from placerec.inference.embed import timed_input  # noqa: E402
from placerec.inference.localizer import usable_rotations  # noqa: E402
from placerec.inference.views import rotated_views  # noqa: E402
from placerec.models.embedder import load_model  # noqa: E402
from placerec.models.pooling import pool_regions  # noqa: E402

SETS = ("nordland", "gardens", "rooms", "street", "ietower", "ietower_floors", "warehouse")
GRIDS = ((1, 1), (2, 2), (3, 3))
# row -> parts (feature, weight); features: STAGE:GRID of the maps, "mid:GRID" mb5 and mb6 side by side
ROWS: dict[str, list[tuple[str, float]]] = {
    "old default: last:global": [("last:1x1", 1)],
    "new default: mb5+mb6:3x3": [("mid:3x3", 1)],
    "mb5+mb6:3x3 + last:global, weight 0.25": [("mid:3x3", 0.75), ("last:1x1", 0.25)],
    "mb5+mb6:3x3 + last:global, weight 0.5": [("mid:3x3", 0.5), ("last:1x1", 0.5)],
    "mb5+mb6:3x3 + mb5+mb6:global, weight 0.25": [("mid:3x3", 0.75), ("mid:1x1", 0.25)],
    "mb5+mb6:3x3 + last:3x3, weight 0.5": [("mid:3x3", 0.5), ("last:3x3", 0.5)],
    "mb5+mb6 pyramid: global + 2x2 + 3x3": [("mid:1x1", 1 / 3), ("mid:2x2", 1 / 3), ("mid:3x3", 1 / 3)],
}
LATE = (0.1, 0.25, 0.5)  # late fusion: z(new default) + a * z(old default)
CONTROL = "untrained control: random Lite0, mb5+mb6:3x3"


def stage_features(folder: Path, work: Path, weights: str | None) -> tuple[list[dict[str, str]], dict[str, Any], int,
                                                                          dict[str, np.ndarray]]:
    """The set's rows, runs, yaw views per query and ``{"STAGE:GRID@VIEW": [N, D]}`` (cached in ``work``)."""
    manifest = read_manifest(folder / "manifest.csv")
    geo = resolve_geometry(manifest)
    with open(folder / "manifest.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    suite = json.loads((folder / "suite.json").read_text())
    views = usable_rotations(QUERY_ROTATIONS, geo) if geo.yaw != "none" else 1  # as index build
    cache = work / f"{folder.name}-{weights or 'imagenet'}.npz"
    if cache.is_file():
        return rows, suite, views, dict(np.load(cache))
    model = load_model("efficientnet_lite0", weights=weights, descriptor="mb5+mb6:3x3")
    emb = model.embedder
    names = ("mb5", "mb6", emb.backbone.stage_names[-1])
    acc: dict[str, list[np.ndarray]] = {}
    with torch.inference_mode():
        for i in range(0, len(rows), 16):
            x = torch.cat([timed_input(p, geo, emb.config)[0] for p in manifest.files[i:i + 16]])
            for v, xv in enumerate(rotated_views(x, views, geo)):
                for name, fmap in zip(("mb5", "mb6", "last"), emb.backbone.forward_stages(xv, names)):
                    for g in GRIDS:
                        a = pool_regions(emb.pool, fmap, *g)
                        a = F.normalize(a, dim=1) if g == (1, 1) else a
                        acc.setdefault(f"{name}:{g[0]}x{g[1]}@{v}", []).append(a.numpy())
    feats = {k: np.concatenate(v) for k, v in acc.items()}
    work.mkdir(parents=True, exist_ok=True)
    np.savez(cache, **feats)
    return rows, suite, views, feats


def feature(feats: dict[str, np.ndarray], name: str, view: int) -> np.ndarray:
    stage, grid = name.split(":")
    if stage == "mid":  # mb5 and mb6 side by side, as the embedder concatenates its stages
        return np.concatenate([feats[f"mb5:{grid}@{view}"], feats[f"mb6:{grid}@{view}"]], 1)
    return feats[f"{name}@{view}"]


def descriptor(feats: dict[str, np.ndarray], parts: list[tuple[str, float]], view: int) -> np.ndarray:
    out = []
    for name, w in parts:
        a = feature(feats, name, view)
        out.append(a / np.linalg.norm(a, axis=1, keepdims=True).clip(1e-12) * math.sqrt(w))
    return np.concatenate(out, 1)


def distances(feats: dict[str, np.ndarray], parts: list[tuple[str, float]], refs: np.ndarray, qs: np.ndarray,
              views: int) -> np.ndarray:
    """``[Q, R]`` squared L2, the best of each query's yaw views (references as they are: view 0)."""
    r = descriptor(feats, parts, 0)[refs]
    best = None
    for v in range(views):
        q = descriptor(feats, parts, v)[qs]
        d = (q ** 2).sum(1)[:, None] - 2 * q @ r.T + (r ** 2).sum(1)[None]
        best = d if best is None else np.minimum(best, d)
    assert best is not None
    return best


def positives(rows: list[dict[str, str]], refs: np.ndarray, qs: np.ndarray, spec: str) -> np.ndarray:
    if spec == "section":
        label = np.array([r["section"] for r in rows])
        return label[qs][:, None] == label[refs][None]
    radius = float(spec.split(":")[1])
    xy = np.array([[float(r["x"]), float(r["y"])] for r in rows])
    return np.linalg.norm(xy[qs][:, None] - xy[refs][None], axis=2) <= radius


def score_set(folder: Path, work: Path) -> dict[str, list[bool]]:
    """Per query (with a positive), whether each row's first answer is right, pooled over the set's runs."""
    rows, suite, views, feats = stage_features(folder, work, None)
    _, _, _, control = stage_features(folder, work, "random")
    z = lambda d: (d - d.mean(1, keepdims=True)) / d.std(1, keepdims=True).clip(1e-9)  # noqa: E731
    hits: dict[str, list[bool]] = {}
    for run in suite["runs"]:
        wanted = run["queries"] if isinstance(run["queries"], list) else [run["queries"]]
        refs = np.array([i for i, r in enumerate(rows) if r["split"] == run["references"]])
        qs = np.array([i for i, r in enumerate(rows) if r["split"] in wanted])
        pos = positives(rows, refs, qs, run["positives"])
        qs, pos = qs[pos.any(1)], pos[pos.any(1)]
        dists = {label: distances(feats, parts, refs, qs, views) for label, parts in ROWS.items()}
        for a in LATE:
            dists[f"late fusion: z(mb5+mb6:3x3) + {a} z(last:global)"] = (
                z(dists["new default: mb5+mb6:3x3"]) + a * z(dists["old default: last:global"]))
        dists[CONTROL] = distances(control, ROWS["new default: mb5+mb6:3x3"], refs, qs, views)
        for label, d in dists.items():
            hits.setdefault(label, []).extend(pos[np.arange(len(qs)), d.argmin(1)].tolist())
    return hits


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--suite", type=Path, required=True, help="the folder real_suite_data.py built")
    ap.add_argument("--work", type=Path, required=True, help="the stage features (kept: a rerun reuses them)")
    ap.add_argument("--sets", default=",".join(SETS))
    ap.add_argument("--name", default="descriptor_fusion")
    args = ap.parse_args()
    sets = args.sets.split(",")
    results: dict[str, dict[str, list[bool]]] = {}
    for s in sets:
        if s.startswith("warehouse"):
            render_warehouse(args.suite / s)
        for label, h in score_set(args.suite / s, args.work).items():
            results.setdefault(label, {})[s] = h
        print(f"{s}: done", flush=True)
    base = results["old default: last:global"]
    lines = ["| descriptor | " + " | ".join(f"{s} ({len(base[s])})" for s in sets) + " | mean |",
             "|---|" + "---|" * (len(sets) + 1)]
    for label, by in results.items():
        cells = []
        for s in sets:
            plus, minus, _ = sign_test(by[s], base[s])
            cells.append(f"{100 * np.mean(by[s]):.1f}" + ("" if by is base else f" (+{plus}/-{minus})"))
        mean = np.mean([100 * np.mean(by[s]) for s in sets])
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {mean:.1f} |")
    table = "\n".join(lines)
    print(table)
    data = {"machine": machine(), "command": " ".join(sys.argv),
            "recall_at_1": {k: {s: float(np.mean(v)) for s, v in by.items()} for k, by in results.items()},
            "queries": {s: len(base[s]) for s in sets}}
    write(args.name, data, "recall@1 (%) per set (queries); (+a/-b): queries right only with the row / only with "
                           "the old default.\n\n" + table)


if __name__ == "__main__":
    main()
