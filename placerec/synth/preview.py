"""Contact sheet of a synthetic data set, for judging realism at a glance."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from placerec.core.errors import PlacerecError
from placerec.core.io import write_image
from placerec.core.outputs import check_image_out
from placerec.data.omni import read_image
from placerec.synth.scene import SceneConfig
from placerec.synth.warehouse import WarehouseScene


def _tile(img: np.ndarray, text: str, size: int = 200) -> np.ndarray:
    t = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
    t = cv2.copyMakeBorder(t, 22, 4, 4, 4, cv2.BORDER_CONSTANT, value=(255, 255, 255))
    cv2.putText(t, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (20, 20, 20), 1, cv2.LINE_AA)
    return t


def _row(tiles: list[np.ndarray], title: str, width: int) -> np.ndarray:
    row = np.hstack(tiles) if tiles else np.zeros((226, 0, 3), np.uint8)
    row = cv2.copyMakeBorder(row, 28, 0, 0, max(0, width - row.shape[1]), cv2.BORDER_CONSTANT, value=(255, 255, 255))
    cv2.putText(row, title, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    return row


def _query_rows(ds: Path, n: int, width: int) -> list[np.ndarray]:
    """Two rows: ``n`` held-out queries (evenly spread over the test split) above the reference nearest
    to each (by x,y), so a person sees what the benchmark asks."""
    from placerec.data.manifest import read_manifest

    try:
        m = read_manifest(ds / "manifest.csv")
    except PlacerecError:
        return []
    split = np.array([r.get("split", "") for r in m.rows])
    test, train = np.flatnonzero(split == "test"), np.flatnonzero(split == "train")
    if not len(test) or not len(train):
        return []
    xy = m.xy()
    q_tiles, r_tiles = [], []
    for qi in test[np.linspace(0, len(test) - 1, n).round().astype(int)]:
        d = np.linalg.norm(xy[train] - xy[qi], axis=1)
        ri = train[int(np.argmin(d))]
        q_tiles.append(_tile(read_image(m.files[qi]), f"query {float(m.rows[qi].get('heading') or 0):.0f} deg"))
        r_tiles.append(_tile(read_image(m.files[ri]), f"nearest ref {d.min():.2f} m"))
    return [_row(q_tiles, "held-out queries (split=test)", width),
            _row(r_tiles, "the reference nearest to each (what a perfect match would return)", width)]


def preview(dataset: str | Path, out: str | Path | None = None, n: int = 5, overwrite: bool = False) -> Path:
    """Write ``preview.png``: one cell over several sweeps, its neighbours along the aisle, held-out
    queries above their nearest references, and the same pose through the fisheye and the
    catadioptric camera. An explicit ``out`` must be a new
    file (or ``overwrite``); the default ``DATASET/preview.png`` is this command's own and is replaced."""
    ds = Path(dataset)
    own = ds / "preview.png"  # this command's own name: replaced each time, if placerec wrote it
    if out is not None and Path(out).resolve() != own.resolve():
        check_image_out(out, (ds,), overwrite)
    else:
        check_image_out(own, (), continues=True, option="synth preview")
    scene_file = ds / "scene.json"
    if not scene_file.is_file():
        raise PlacerecError(f"{ds}: no scene.json; make the data set with placerec synth warehouse first")
    meta = json.loads(scene_file.read_text())
    sweeps = int(meta.pop("sweeps"))
    from dataclasses import fields

    known = {f.name for f in fields(SceneConfig)}  # the rest are counts (unlabelled, sequences, ...)
    meta = {k: v for k, v in meta.items() if k in known}
    meta["beam_levels"] = tuple(meta["beam_levels"])
    cfg = SceneConfig(**meta)
    iy, ix = cfg.rows // 2, cfg.cols // 2
    rows = []
    width = (n) * 208
    tiles = []
    for s in range(min(n, sweeps)):
        p = ds / f"sweep_{s:02d}/a0_r{iy:02d}_c{ix}.jpg"
        if p.is_file():
            tiles.append(_tile(read_image(p), f"sweep {s}"))
    rows.append(_row(tiles, f"the same cell (row {iy}, column {ix}) on {len(tiles)} days", width))
    tiles = []
    for dy in range(-(n // 2), n - n // 2):
        r = min(max(iy + dy, 0), cfg.rows - 1)
        p = ds / f"sweep_00/a0_r{r:02d}_c{ix}.jpg"
        if p.is_file():
            tiles.append(_tile(read_image(p), f"row {r} ({(r + 0.5) * 0.3048:.2f} m)"))
    rows.append(_row(tiles, "neighbouring cells along the aisle, one day", width))
    rows += _query_rows(ds, n, width)
    tiles = []
    x, y = (ix + 0.5) * 0.3048, (iy + 0.5) * 0.3048
    for cam in ("fisheye", "catadioptric"):
        sc = WarehouseScene(replace(cfg, camera=cam, size=max(cfg.size, 256)))
        for heading in (0.0, 90.0):
            tiles.append(_tile(sc.render(x, y, heading, 0, np.random.default_rng(0)), f"{cam} {heading:.0f} deg"))
    rows.append(_row(tiles, "both camera models, same pose, turning in place", width))
    sheet = np.vstack([cv2.copyMakeBorder(r, 0, 0, 0, width - r.shape[1], cv2.BORDER_CONSTANT, value=(255, 255, 255))
                       if r.shape[1] < width else r[:, :width] for r in rows])
    out_path = Path(out) if out else ds / "preview.png"
    return write_image(out_path, sheet)
