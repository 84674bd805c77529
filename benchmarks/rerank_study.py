"""How to re-rank the shortlist by local matches (issue #41 §2's option; docs/RESULTS.md §11): the choices
behind :mod:`placerec.inference.rerank`, on the real development suite and the built-in warehouse.

Every image of a set goes once through ImageNet EfficientNet-Lite0 at 224 px (the library's own
preprocessing, ``ImageDataset``; a circle camera's queries at the index's 8 yaw views); its grid descriptor
(``mb5+mb6:3x3``, the default), its global descriptor (last stage, GeM) and its ``mb5`` map are kept in
memory. Then, per set, recall@1 of: the global descriptor, the grid, and the grid's first K re-ranked by
:func:`placerec.inference.rerank.mutual_scores` (the shipped score) with K = 5 / 10 / 20; by the count of
mutual pairs above a cosine of 0.5 instead of their summed cosine; with the map average-pooled 2x2 (7 x 7
positions, a quarter of the bytes); with the map reduced to 64 dimensions by a PCA learnt from the
references' positions (no labels). Added 2026-12-25 (second pass): the mutual pairs scored by their spatial
consistency (Patch-NetVLAD's rapid spatial scoring: each pair's displacement against the mean displacement),
the pairs kept by Lowe's ratio test (0.95) before summing, the shortlist widened by the global descriptor's
first 5, and the summed cosine (per position) plus the grid's similarity. A circle camera's candidate is
matched with the query view that found it (as :meth:`placerec.inference.query.IndexLocalizer.rerank`
does). Beside each row: queries right only with it and only with the global descriptor / the grid (+a/-b)
and the two-sided sign test.

``--input aspect`` resizes a panorama or perspective frame to its own aspect at about the same pixel count
(a 2:1 panorama to 320 x 160, a 16:9 frame to 288 x 160) instead of the library's square; ``--input 320``
uses a 320 px square. Both only to measure what the square costs; the library's input stays square.

    python benchmarks/real_suite_data.py --sources /work/.mirror --out /work/suite
    python benchmarks/rerank_study.py --suite /work/suite
    python benchmarks/rerank_study.py --suite /work/suite --input aspect --sets nordland,gardens,rooms,street,ietower,ietower_floors --name rerank_study_aspect
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402
from descriptors import render_warehouse, sign_test  # noqa: E402

import placerec.data.omni as omni  # noqa: E402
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
    "K10, spatial score (Patch-NetVLAD RSS)": (10, "spatial", "full"),
    "K10, pairs passing a 0.95 ratio test": (10, "ratio", "full"),
    "K10 + the global descriptor's first 5": (10, "union", "full"),
    "K10, summed cosine per position + grid similarity": (10, "fused", "full"),
}
SQUARE = omni.to_input  # the library's network input: a square whatever the frame


def aspect_input(shape: tuple[int, int]):
    """A ``to_input`` that resizes a panorama or perspective frame to ``shape`` (width, height)."""

    def to_input(image: np.ndarray, geometry: Any, out_size: int) -> np.ndarray:
        if geometry.model not in ("equirect", "perspective"):
            return SQUARE(image, geometry, out_size)
        interp = cv2.INTER_AREA if min(image.shape[:2]) > shape[1] else cv2.INTER_LINEAR
        return cv2.resize(image, shape, interpolation=interp)

    return to_input


def input_shape(width: int, height: int, size: int = 224) -> tuple[int, int]:
    """``width`` x ``height``'s aspect at about ``size``**2 pixels, sides in multiples of 32."""
    h = max(32, round(size / math.sqrt(width / height) / 32) * 32)
    return max(32, round(h * width / height / 32) * 32), h


def extract(folder: Path, query_splits: set[str], kind: str = "square") -> dict[str, Any]:
    """Grid and global descriptors and mb5 maps (float16) of every image: ``[N, V, ...]``, V views for a
    circle camera's queries (view 0 alone elsewhere, the rest left zero). ``kind``: the input (module doc)."""
    man = read_manifest(folder / "manifest.csv")
    geo = resolve_geometry(man)
    size = 320 if kind == "320" else 224
    omni.to_input = aspect_input(input_shape(geo.width, geo.height)) if kind == "aspect" and geo.width else SQUARE
    emb = build_embedder("efficientnet_lite0", stage="mb5+mb6", regions="3x3", input_size=size).eval()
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
                    out["side"] = m5.shape[2]  # the map's height (its width: positions / height)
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
        g = x.reshape(n, v, side // 2, 2, p // side // 2, 2, c).mean((3, 5)).reshape(n, v, -1, c)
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


def spatial_score(query: np.ndarray, refs: np.ndarray, height: int, wrap: bool) -> np.ndarray:
    """Patch-NetVLAD's rapid spatial scoring of the mutual pairs: each pair's displacement (query position
    minus reference position, in map cells; around the seam for a panorama) against their mean, as
    ``((W - |dx - mean|) / W)**2 + ((H - |dy - mean|) / H)**2``, summed over the pairs and halved."""
    sim = np.asarray(refs, np.float32) @ np.asarray(query, np.float32).T
    width = sim.shape[2] // height
    out = np.zeros(len(sim))
    for k, s in enumerate(sim):
        to_ref, to_query = s.argmax(0), s.argmax(1)
        qi = np.nonzero(to_query[to_ref] == np.arange(s.shape[1]))[0]
        if not len(qi):
            continue
        (qy, qx), (ry, rx) = np.divmod(qi, width), np.divmod(to_ref[qi], width)
        dx, dy = (qx - rx).astype(float), (qy - ry).astype(float)
        if wrap:
            dx = (dx + width / 2) % width - width / 2
        out[k] = (((width - abs(dx - dx.mean())) / width) ** 2 + ((height - abs(dy - dy.mean())) / height) ** 2).sum() / 2
    return out


def ratio_score(query: np.ndarray, refs: np.ndarray, ratio: float = 0.95) -> np.ndarray:
    """The summed cosine of the mutual pairs whose distance is under ``ratio`` times the query position's
    distance to its second-nearest reference position (Lowe's test)."""
    sim = np.asarray(refs, np.float32) @ np.asarray(query, np.float32).T
    to_ref, to_query = sim.argmax(1), sim.argmax(2)
    mutual = np.take_along_axis(to_query, to_ref, 1) == np.arange(sim.shape[2])[None]
    two = -np.partition(-sim, 1, axis=1)[:, :2]  # [K, 2, query positions]: best and second cosine
    d1, d2 = np.sqrt(np.maximum(2 - 2 * two[:, 0], 0)), np.sqrt(np.maximum(2 - 2 * two[:, 1], 1e-12))
    return (two[:, 0] * (mutual & (d1 < ratio * d2))).sum(1)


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


def study(folder: Path, kind: str = "square") -> dict[str, list[bool]]:
    """Per query, right at 1 or not, for every row."""
    suite = json.loads((folder / "suite.json").read_text())
    query_splits = {q for r in suite["runs"] for q in (r["queries"] if isinstance(r["queries"], list)
                                                       else [r["queries"]])}
    f = extract(folder, query_splits, kind)
    height, wrap = f["side"], resolve_geometry(read_manifest(folder / "manifest.csv")).yaw == "shift"
    right: dict[str, list[bool]] = {}
    for ref, q, pos in runs(folder, f["rows"]):
        at = np.arange(len(q))
        for name in ("glob", "grid"):
            sim = np.einsum("qvd,rd->qvr", f[name][q], f[name][ref, 0])  # each reference at its best view
            best, view = sim.max(1), sim.argmax(1)
            order = np.argsort(-best, 1, kind="stable")
            right.setdefault(name, []).extend(pos[at, order[:, 0]].tolist())
            if name == "grid":
                g_order, g_view, g_best = order, view, best
            else:
                gl_order = order
        maps = {kind: map_variant(f["mb5"], kind, f["side"], ref) for kind in ("full", "pooled", "pca64")}
        positions = f["mb5"].shape[2]
        for label, (k, score, kind) in VARIANTS.items():
            m = maps[kind]
            fn = {"count": count_score, "ratio": ratio_score,
                  "spatial": lambda a, b: spatial_score(a, b, height, wrap)}.get(score, mutual_scores)
            top = []
            for i in range(len(q)):
                cand = list(g_order[i, :k])
                if score == "union":
                    cand += [c for c in gl_order[i, :5] if c not in cand]
                s = np.array([fn(m[q[i], g_view[i, c]], m[ref[c], 0][None])[0] for c in cand])
                if score == "fused":
                    s = s / positions + g_best[i, cand]
                top.append(cand[int(np.argmax(s))])  # ties: the earlier candidate
            right.setdefault(label, []).extend(pos[at, np.array(top)].tolist())
    return right


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--suite", type=Path, required=True, help="the folder real_suite_data.py built")
    ap.add_argument("--sets", default=",".join(SETS))
    ap.add_argument("--name", default="rerank_study")
    ap.add_argument("--input", choices=("square", "aspect", "320"), default="square",
                    help="the network input (module doc); the library's is square")
    args = ap.parse_args()
    torch.set_num_threads(2)
    sets = args.sets.split(",")
    results: dict[str, dict[str, list[bool]]] = {}
    for s in sets:
        if s.startswith("warehouse"):
            render_warehouse(args.suite / s)
        t = time.time()
        results[s] = study(args.suite / s, args.input)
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
