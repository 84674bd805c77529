"""Yaw in descriptor space (issue #41 §2): pool a circular image over rings x sectors, or a panorama over
columns, and search the robot's heading by rolling the sectors or columns of one forward pass, instead of
turning the image 8 times and running the network on each. Is one pass as good as eight?

ImageNet EfficientNet-Lite0, stages mb5 and mb6 (the default's), GeM p 3, every region L2-normalised as
:func:`placerec.models.pooling.pool_regions` does; exact squared-L2 search. On the seed-0 warehouse (an
upward fisheye: rotations) and the suite's two 360-degree sets (rooms, street: column shifts), rows:
- the shipped default: a 3x3 grid, the query turned 8 times (8 forward passes);
- the polar grid (warehouse: 2 rings x 8 sectors, the maps upsampled 4x so every sector holds cells) or the
  columns (panoramas: 1 x 8), with the query turned 8 times (8 passes);
- the same, its yaw searched by rolling the sectors / columns of the query's one pass (8 shifts, 1 pass);
- the untrained control (random-weight Lite0), the polar grid / columns rolled.
recall@1 (warehouse: a reference within 1 m; the sets: their positives).

    python benchmarks/polar_yaw.py --suite /work/suite
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402
from descriptor_fusion import positives  # noqa: E402
from descriptors import render_warehouse  # noqa: E402

from placerec.data.camera import resolve_geometry  # noqa: E402
from placerec.data.manifest import read_manifest  # noqa: E402
from placerec.inference.build import QUERY_ROTATIONS  # noqa: E402
from placerec.inference.embed import timed_input  # noqa: E402
from placerec.inference.views import rotated_views  # noqa: E402
from placerec.models.embedder import load_model  # noqa: E402
from placerec.models.pooling import pool_regions  # noqa: E402

SECTORS = QUERY_ROTATIONS  # one sector per turn of the image search it replaces
RINGS = 2
UPSAMPLE = 4


def polar_weights(h: int, w: int, rings: int, sectors: int) -> torch.Tensor:
    """``[rings * sectors, h * w]`` averaging weights over the disc inscribed in the map, ring-major, sectors
    counter-clockwise from the image's +x axis."""
    yy, xx = np.mgrid[0:h, 0:w]
    dx, dy = (xx + 0.5) - w / 2, h / 2 - (yy + 0.5)
    r = np.hypot(dx, dy) / (min(h, w) / 2)
    a = np.mod(np.arctan2(dy, dx), 2 * np.pi)
    ring = np.minimum((r * rings).astype(int), rings)  # rings: outside the disc
    sector = np.minimum((a / (2 * np.pi) * sectors).astype(int), sectors - 1)
    out = np.zeros((rings * sectors, h * w), np.float32)
    for i in range(rings):
        for j in range(sectors):
            m = ((ring == i) & (sector == j)).ravel()
            out[i * sectors + j, m] = 1.0 / max(m.sum(), 1)
    return torch.from_numpy(out)


def pooled(pool: torch.nn.Module, fmap: torch.Tensor, layout: str) -> torch.Tensor:
    """``[B, C, h, w]`` -> ``[B, regions, C]``, every region L2-normalised: ``grid`` 3x3, ``polar`` rings x
    sectors, ``columns`` 1 x sectors."""
    if layout == "grid":
        return pool_regions(pool, fmap, 3, 3).reshape(len(fmap), 9, -1)
    if layout == "columns":
        return pool_regions(pool, fmap, 1, SECTORS).reshape(len(fmap), SECTORS, -1)
    up = F.interpolate(fmap, scale_factor=UPSAMPLE, mode="bilinear", align_corners=False)
    wts = polar_weights(up.shape[2], up.shape[3], RINGS, SECTORS)
    return F.normalize(pool.regions(up, wts).transpose(1, 2), dim=2)


def features(folder: Path, weights: str | None, layouts: tuple[str, ...]) -> tuple[list[dict[str, str]],
                                                                                   dict[str, np.ndarray]]:
    """Rows and ``{LAYOUT@VIEW: [N, regions, C]}`` of every image in every turned view (mb5 and mb6 side by
    side per region)."""
    import csv

    manifest = read_manifest(folder / "manifest.csv")
    geo = resolve_geometry(manifest)
    with open(folder / "manifest.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    model = load_model("efficientnet_lite0", weights=weights, descriptor="mb5+mb6:3x3")
    emb = model.embedder
    acc: dict[str, list[np.ndarray]] = {}
    with torch.inference_mode():
        for i in range(0, len(rows), 16):
            x = torch.cat([timed_input(p, geo, emb.config)[0] for p in manifest.files[i:i + 16]])
            for v, xv in enumerate(rotated_views(x, SECTORS, geo)):
                maps = emb.backbone.forward_stages(xv, ("mb5", "mb6"))
                for lay in layouts:
                    acc.setdefault(f"{lay}@{v}", []).append(
                        torch.cat([pooled(emb.pool, m, lay) for m in maps], dim=2).numpy())
    return rows, {k: np.concatenate(v) for k, v in acc.items()}


def search(refs: np.ndarray, qs: np.ndarray, roll: bool, views: list[np.ndarray] | None = None) -> np.ndarray:
    """The index of each query's nearest reference: over its turned views (``views``), or over the circular
    shifts of its sectors (``roll``: the last ``SECTORS`` regions of each ring shift together)."""
    def flat(a: np.ndarray) -> np.ndarray:
        f = a.reshape(len(a), -1)
        return f / np.linalg.norm(f, axis=1, keepdims=True).clip(1e-12)

    r = flat(refs)
    cands = views if views is not None else []
    if roll:
        b, n, c = qs.shape
        rings = qs.reshape(b, n // SECTORS, SECTORS, c)
        cands = [np.roll(rings, s, axis=2).reshape(b, n, c) for s in range(SECTORS)]
    best = None
    for q in cands:
        q = flat(q)
        d = (q ** 2).sum(1)[:, None] - 2 * q @ r.T + (r ** 2).sum(1)[None]
        best = d if best is None else np.minimum(best, d)
    assert best is not None
    return best.argmin(1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--suite", type=Path, required=True)
    ap.add_argument("--sets", default="warehouse,rooms,street")
    ap.add_argument("--name", default="polar_yaw")
    args = ap.parse_args()
    import json

    results: dict[str, dict[str, float]] = {}
    for s in args.sets.split(","):
        folder = args.suite / s
        if s.startswith("warehouse"):
            render_warehouse(folder)
        lay = "polar" if s.startswith("warehouse") else "columns"
        rows, f = features(folder, None, ("grid", lay))
        _, fc = features(folder, "random", (lay,))
        label = "polar 2 rings x 8 sectors" if lay == "polar" else "8 columns"
        names = ("3x3 grid, the query turned 8 times (8 passes; the default)",
                 f"{label}, the query turned 8 times (8 passes)",
                 f"{label}, its {'sectors' if lay == 'polar' else 'columns'} rolled (1 pass)",
                 f"untrained control: random Lite0, {label}, rolled (1 pass)")
        hits: dict[str, list[bool]] = {n: [] for n in names}
        for run in json.loads((folder / "suite.json").read_text())["runs"]:  # pooled over the set's runs
            wanted = run["queries"] if isinstance(run["queries"], list) else [run["queries"]]
            refs = np.array([i for i, row in enumerate(rows) if row["split"] == run["references"]])
            qs = np.array([i for i, row in enumerate(rows) if row["split"] in wanted])
            pos = positives(rows, refs, qs, run["positives"])
            qs, pos = qs[pos.any(1)], pos[pos.any(1)]
            turned = [search(f["grid@0"][refs], None, False, [f[f"grid@{v}"][qs] for v in range(SECTORS)]),  # type: ignore[arg-type]
                      search(f[f"{lay}@0"][refs], None, False, [f[f"{lay}@{v}"][qs] for v in range(SECTORS)]),  # type: ignore[arg-type]
                      search(f[f"{lay}@0"][refs], f[f"{lay}@0"][qs], True),
                      search(fc[f"{lay}@0"][refs], fc[f"{lay}@0"][qs], True)]
            for n, top in zip(names, turned):
                hits[n] += pos[np.arange(len(qs)), top].tolist()
        r = {n: float(np.mean(h)) for n, h in hits.items()}
        for k, v in r.items():
            results.setdefault(k.replace(label, "polar / columns"), {})[s] = v
        print(s, {k: round(100 * v, 1) for k, v in r.items()}, flush=True)
    sets = args.sets.split(",")
    lines = ["| row | " + " | ".join(sets) + " |", "|---|" + "---|" * len(sets)]
    lines += [f"| {k} | " + " | ".join(f"{100 * v[s]:.1f}" if s in v else "-" for s in sets) + " |"
              for k, v in results.items()]
    write(args.name, {"machine": machine(), "command": " ".join(sys.argv), "recall_at_1": results},
          "recall@1 (%). polar / columns: 2 rings x 8 sectors on the warehouse's upward fisheye, 8 columns on the "
          "panoramas.\n\n" + "\n".join(lines))


if __name__ == "__main__":
    main()
