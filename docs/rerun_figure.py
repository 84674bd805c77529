"""Draw docs/rerun.png from a recording's contents, read back with Rerun's own reader.

    placerec synth warehouse wh --sweeps 3 --size 96 --rows 12 --unlabelled 0 --sequences 1 --sequence-frames 40
    placerec index build wh/manifest.csv --split train --size 96 --out idx
    placerec track idx wh/sequences/manifest.csv --rerun drive.rrd
    python docs/rerun_figure.py drive.rrd docs/rerun.png --frame 30

It is not a screenshot of the viewer: the machine this was made on has no display and no GPU, and
the viewer under Xvfb with Mesa's software Vulkan (llvmpipe) drew only black frames. Every mark in
the figure is a value of the recording (the entities the README lists), so it shows what the viewer
is given.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from rerun.chunk import RrdReader  # noqa: E402


def entities(path: Path) -> dict[str, list[tuple[int | None, dict]]]:
    """Per entity: (frame or None for static, the row's columns) for every logged row."""
    out: dict[str, list[tuple[int | None, dict]]] = {}
    for ch in RrdReader(str(path)).stream():
        rb = ch.to_record_batch()
        cols = rb.to_pydict()
        frames = cols.get("frame", [None] * rb.num_rows)
        for i in range(rb.num_rows):
            out.setdefault(ch.entity_path, []).append((frames[i], {k: v[i] for k, v in cols.items()}))
    return out


def at(rows: list[tuple[int | None, dict]], frame: int, column: str):
    """The value of ``column`` at ``frame`` (the latest row at or before it)."""
    best = None
    for f, r in rows:
        if r.get(column) is not None and (f is None or f <= frame) and (best is None or (f or -1) >= best[0]):
            best = (f if f is not None else -1, r[column])
    return None if best is None else best[1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("rrd", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--frame", type=int, default=30)
    a = ap.parse_args()
    e = entities(a.rrd)
    fig = plt.figure(figsize=(12, 6.4))
    grid = fig.add_gridspec(2, 4, height_ratios=[1, 1])
    ax = fig.add_subplot(grid[:, :2])
    refs = np.array(at(e["/map/references"], a.frame, "Points2D:positions"))
    cls = np.array(at(e["/map/references"], a.frame, "Points2D:class_ids"))
    ax.scatter(refs[:, 0], refs[:, 1], c=cls % 20, cmap="tab20", s=14, label="map/references (by cell)")
    for name, color in (("truth", "tab:green"), ("estimate", "tab:blue")):
        key = next(k for k in e if k.startswith(f"/map/trajectory/{name}"))
        strip = np.array(at(e[key], a.frame, "LineStrips2D:strips")[0])
        ax.plot(strip[:, 0], strip[:, 1], color=color, lw=1.5, label=key.lstrip("/"))
    parts = np.array(at(e["/map/particles"], a.frame, "Points2D:positions"))
    ax.scatter(parts[:, 0], parts[:, 1], s=2, color="tab:purple", alpha=0.4, label=f"map/particles (frame {a.frame})")
    cand = np.array(at(e["/map/candidates"], a.frame, "Points2D:positions"))
    ax.scatter(cand[:, 0], cand[:, 1], s=60, facecolor="none", edgecolor="orange", lw=1.5, label="map/candidates")
    for key, color in (("/map/truth", "tab:green"), ("/map/estimate", "tab:blue")):
        p = at(e[key], a.frame, "Points2D:positions")
        if p:
            ax.scatter(*np.array(p).T, s=120, color=color, edgecolor="k", zorder=5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(fontsize=7, loc="upper right")
    ax.set_title("map/*", fontsize=10)
    thumbs = grid[0, 3].subgridspec(1, 3)
    slots = [fig.add_subplot(grid[0, 2])] + [fig.add_subplot(thumbs[0, j]) for j in range(3)]
    for j, axi in enumerate(slots):
        key = "/query/image" if j == 0 else f"/query/top/{j - 1}"
        blob = at(e[key], a.frame, "EncodedImage:blob")
        img = cv2.imdecode(np.frombuffer(bytes(blob[0]), np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
        axi.imshow(img)
        axi.set_title(key.lstrip("/"), fontsize=8)
        axi.axis("off")
    axs = fig.add_subplot(grid[1, 2:])
    for key, color in (("/tracker/confidence", "tab:blue"), ("/tracker/lost", "tab:red"),
                       ("/tracker/error_m", "tab:gray")):
        pts = sorted((f, r["Scalars:scalars"][0]) for f, r in e.get(key, []) if f is not None)
        if pts:
            axs.plot(*np.array(pts).T, color=color, label=key.lstrip("/"), drawstyle="steps-post")
    axs.axvline(a.frame, color="k", lw=0.8, ls=":")
    axs.set_xlabel("frame (timeline)")
    axs.legend(fontsize=7)
    fig.suptitle(f"{a.rrd.name} read back with rerun.chunk.RrdReader, at frame {a.frame} (drawn with matplotlib, "
                 "not a viewer screenshot)", fontsize=10)
    fig.tight_layout()
    fig.savefig(a.out, dpi=90)


if __name__ == "__main__":
    main()
