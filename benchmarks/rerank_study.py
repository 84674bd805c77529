"""How to re-rank the shortlist by local matches (issue #41 §2's option; docs/RESULTS.md §11): the choices
behind :mod:`placerec.inference.rerank`, on the real development suite and the built-in warehouse.

Every image of a set goes once through ImageNet EfficientNet-Lite0 at 224 px (the library's own
preprocessing, ``ImageDataset``; a circle camera's queries at the index's 8 yaw views); its grid descriptor
(``mb5+mb6:3x3``, the default), its global descriptor (last stage, GeM) and its ``mb5`` map are kept in
memory. Then, per set, recall@1 of: the global descriptor, the grid, and the grid's first K re-ranked by
:func:`placerec.inference.rerank.mutual_scores` (the shipped score) with K = 5 / 10 / 20; by the count of
mutual pairs above a cosine of 0.5 instead of their summed cosine; with the map average-pooled 2x2 (7 x 7
positions, a quarter of the bytes); with the map reduced to 64 dimensions by a PCA learnt from the
references' positions (no labels). A circle camera's candidate is matched with the query view that found
it (as :meth:`placerec.inference.query.IndexLocalizer.rerank` does). Beside each row: queries right only
with it and only with the global descriptor / the grid (+a/-b) and the two-sided sign test.

    python benchmarks/real_suite_data.py --sources /work/.mirror --out /work/suite
    python benchmarks/rerank_study.py --suite /work/suite
"""

from __future__ import annotations

import argparse
import json
import sys
import time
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
from placerec.inference.embed import ImageDataset, collate_images  # noqa: E402
from placerec.inference.rerank import mutual_scores  # noqa: E402
from placerec.inference.views import rotated_views  # noqa: E402
from placerec.models.embedder import build_embedder  # noqa: E402
from placerec.models.pooling import pool_regions  # noqa: E402

SETS = ("nordland", "gardens", "rooms", "street", "ietower", "warehouse", "ietower_floors", "warehouse1")
VIEWS = 8  # a circle camera's queries: the index's default yaw search
VARIANTS = {  # name: (K, score, map)
    "K5": (5, "sum", "full"), "K10 (shipped)": (10, "sum", "full"), "K20": (20, "sum", "full"),
    "K10, count of pairs > 0.5": (10, "count", "full"), "K10, map pooled 2x2": (10, "sum", "pooled"),
    "K10, map PCA 64": (10, "sum", "pca64"),
}


def extract(folder: Path, query_splits: set[str]) -> dict[str, Any]:
    """Grid and global descriptors and mb5 maps (float16) of every image: ``[N, V, ...]``, V views for a
    circle camera's queries (view 0 alone elsewhere, the rest left zero)."""
    man = read_manifest(folder / "manifest.csv")
    geo = resolve_geometry(man)
    emb = build_embedder("efficientnet_lite0", stage="mb5+mb6", regions="3x3").eval()
    head_pool = build_embedder("efficientnet_lite0").pool.eval()
    turns = VIEWS if geo.yaw != "none" else 1
    splits = [r.get("split", "") for r in man.rows]
    loader = torch.utils.data.DataLoader(ImageDataset(man.files, geo, emb.config), batch_size=16,
                                         collate_fn=collate_images, num_workers=0)
    n = len(man.files)
    out: dict[str, Any] = {"views": turns, "grid": None, "glob": None, "mb5": None}
    with torch.inference_mode():
        for rows, x, errors in loader:
            assert not errors, errors
            is_query = [splits[i] in query_splits for i in rows]
            views = rotated_views(x, turns, geo) if turns > 1 and any(is_query) else [x]
            for v, xv in enumerate(views):
                m5, m6, head = emb.backbone.forward_stages(xv, ("mb5", "mb6", "head"))
                grid = F.normalize(torch.cat([pool_regions(emb.pool, m, 3, 3) for m in (m5, m6)], 1), dim=1)
                glob = F.normalize(head_pool(head).flatten(1), dim=1)
                maps = F.normalize(m5.flatten(2).transpose(1, 2), dim=2).half()
                if out["grid"] is None:
                    assert torch.allclose(grid, emb(xv), atol=1e-4)  # the library's own descriptor
                    out["grid"] = np.zeros((n, turns, grid.shape[1]), np.float32)
                    out["glob"] = np.zeros((n, turns, glob.shape[1]), np.float32)
                    out["mb5"] = np.zeros((n, turns, *maps.shape[1:]), np.float16)
                    out["side"] = m5.shape[2]
                for j, i in enumerate(rows):
                    if v == 0 or is_query[j]:
                        out["grid"][i, v], out["glob"][i, v], out["mb5"][i, v] = grid[j], glob[j], maps[j]
    out["rows"] = man.rows
    return out


def map_variant(maps: np.ndarray, kind: str, side: int, refs: np.ndarray) -> np.ndarray:
    """The maps ``[N, V, positions, C]`` as a variant matches them (renormalised per position)."""
    if kind == "full":
        return maps
    x = maps.astype(np.float32)
    n, v, p, c = x.shape
    if kind == "pooled":
        g = x.reshape(n, v, side // 2, 2, side // 2, 2, c).mean((3, 5)).reshape(n, v, -1, c)
    else:  # pca64 from the references' positions (view 0)
        sample = x[refs, 0].reshape(-1, c)
        sample = sample[np.random.default_rng(0).choice(len(sample), min(len(sample), 100_000), replace=False)]
        mu = sample.mean(0)
        basis = np.linalg.svd(sample - mu, full_matrices=False)[2][:64]
        g = (x - mu) @ basis.T
    return (g / (np.linalg.norm(g, axis=-1, keepdims=True) + 1e-6)).astype(np.float16)


def count_score(query: np.ndarray, refs: np.ndarray, thr: float = 0.5) -> np.ndarray:
    """Mutual pairs with a cosine above ``thr`` (the alternative to their summed cosine)."""
    sim = np.asarray(refs, np.float32) @ np.asarray(query, np.float32).T
    to_ref, to_query = sim.argmax(1), sim.argmax(2)
    mutual = np.take_along_axis(to_query, to_ref, 1) == np.arange(sim.shape[2])[None]
    best = np.take_along_axis(sim, to_ref[:, None, :], 1)[:, 0, :]
    return ((best > thr) & mutual).sum(1)


def runs(folder: Path, rows: list[dict[str, str]]) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(reference rows, query rows with a positive, their positives ``[Q, R]``) of each run of suite.json."""
    out = []
    for run in json.loads((folder / "suite.json").read_text())["runs"]:
        qs = run["queries"] if isinstance(run["queries"], list) else [run["queries"]]
        ref = np.array([i for i, r in enumerate(rows) if r["split"] == run["references"]])
        q = np.array([i for i, r in enumerate(rows) if r["split"] in qs])
        if run["positives"] == "section":
            lab = np.array([r["section"] for r in rows])
            pos = lab[q][:, None] == lab[ref][None]
        else:
            xy = np.array([[float(r["x"]), float(r["y"])] for r in rows])
            pos = np.linalg.norm(xy[q][:, None] - xy[ref][None], axis=2) <= float(run["positives"].split(":")[1])
        has = pos.any(1)
        out.append((ref, q[has], pos[has]))
    return out


def study(folder: Path) -> dict[str, list[bool]]:
    """Per query, right at 1 or not, for every row."""
    suite = json.loads((folder / "suite.json").read_text())
    query_splits = {q for r in suite["runs"] for q in (r["queries"] if isinstance(r["queries"], list)
                                                       else [r["queries"]])}
    f = extract(folder, query_splits)
    right: dict[str, list[bool]] = {}
    for ref, q, pos in runs(folder, f["rows"]):
        at = np.arange(len(q))
        for name in ("glob", "grid"):
            sim = np.einsum("qvd,rd->qvr", f[name][q], f[name][ref, 0])  # each reference at its best view
            best, view = sim.max(1), sim.argmax(1)
            order = np.argsort(-best, 1, kind="stable")
            right.setdefault(name, []).extend(pos[at, order[:, 0]].tolist())
            if name == "grid":
                g_order, g_view = order, view
        maps = {kind: map_variant(f["mb5"], kind, f["side"], ref) for kind in ("full", "pooled", "pca64")}
        for label, (k, score, kind) in VARIANTS.items():
            m = maps[kind]
            fn = mutual_scores if score == "sum" else count_score
            top = []
            for i in range(len(q)):
                cand = g_order[i, :k]
                s = np.array([fn(m[q[i], g_view[i, c]], m[ref[c], 0][None])[0] for c in cand])
                top.append(cand[int(np.argmax(s))])
            right.setdefault(label, []).extend(pos[at, np.array(top)].tolist())
    return right


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--suite", type=Path, required=True, help="the folder real_suite_data.py built")
    ap.add_argument("--sets", default=",".join(SETS))
    ap.add_argument("--name", default="rerank_study")
    args = ap.parse_args()
    torch.set_num_threads(2)
    sets = args.sets.split(",")
    results: dict[str, dict[str, list[bool]]] = {}
    for s in sets:
        if s.startswith("warehouse"):
            render_warehouse(args.suite / s)
        t = time.time()
        results[s] = study(args.suite / s)
        print(f"{s}: {len(results[s]['grid'])} queries, {time.time() - t:.0f} s: "
              + ", ".join(f"{k} {100 * np.mean(v):.1f}" for k, v in results[s].items()), flush=True)
    labels = list(next(iter(results.values())))
    lines = ["| row | " + " | ".join(sets) + " |", "|---|" + "---|" * len(sets)]
    for label in labels:
        cells = []
        for s in sets:
            r = results[s]
            cell = f"{100 * np.mean(r[label]):.1f}"
            if label != "glob":
                a = sign_test(r[label], r["glob"])
                cell += f" (+{a[0]}/-{a[1]}, p {a[2]:.2g}"
                if label != "grid":
                    b = sign_test(r[label], r["grid"])
                    cell += f"; +{b[0]}/-{b[1]}, p {b[2]:.2g}"
                cell += ")"
            cells.append(cell)
        name = {"glob": "global (last stage, GeM)", "grid": "grid mb5+mb6:3x3, no re-ranking"}.get(label,
                                                                                                 "re-ranked: " + label)
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    data = {"machine": machine(), "command": " ".join(sys.argv),
            "recall_at_1": {s: {k: float(np.mean(v)) for k, v in r.items()} for s, r in results.items()},
            "queries": {s: len(r["grid"]) for s, r in results.items()}}
    write(args.name, data, "recall@1 (%); (+a/-b, p): queries right only with the row / only with the global "
                           "descriptor, sign test; after ';' the same against the grid without re-ranking.\n\n"
          + "\n".join(lines))


if __name__ == "__main__":
    main()
