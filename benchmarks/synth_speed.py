"""Rendering speed of the synthetic warehouse: images/s on one core and with workers.

    python benchmarks/synth_speed.py [--size 256] [--n 300]

Writes benchmarks/results/synth_speed.{json,md}. The target is at least 50 images/s at 256 px
on one core (rendering must not bottleneck experiments).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from placerec.core.cpus import cpu_count  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402

from placerec.synth.scene import SceneConfig
from placerec.synth.warehouse import WarehouseScene, render_dataset


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=300, help="images per measurement")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    res = {"machine": machine(), "command": "python benchmarks/synth_speed.py " + " ".join(sys.argv[1:]),
           "render": {}, "dataset": {}}
    rows = []
    for cam in ("fisheye", "catadioptric"):
        for size in (256, 1440):
            sc = WarehouseScene(SceneConfig(size=size, camera=cam))
            t = time.perf_counter()
            sc.planes(0)
            t_tex = time.perf_counter() - t
            n = args.n if size <= 256 else max(10, args.n // 30)
            rng = np.random.default_rng(0)
            t = time.perf_counter()
            for i in range(n):
                sc.render(0.9, 0.3 * (i % 70), 0.0, 0, rng)
            ips = n / (time.perf_counter() - t)
            res["render"][f"{cam}_{size}"] = {"images_per_s": ips, "textures_s": t_tex}
            rows.append(f"| {cam} | {size} | render only, 1 core | {ips:.1f} | {t_tex:.2f} |")
    tmp = Path(tempfile.mkdtemp())
    for workers in (1, cpu_count()):
        out = tmp / f"w{workers}"
        cfg = SceneConfig(size=256, rows=25)
        t = time.perf_counter()
        render_dataset(out, cfg, sweeps=2, unlabelled=0, workers=workers)
        n = 2 * 25 * 6
        ips = n / (time.perf_counter() - t)
        res["dataset"][f"workers_{workers}"] = {"images_per_s": ips, "images": n}
        rows.append(f"| fisheye | 256 | `render_dataset` incl. JPEG write, {workers} worker(s) | {ips:.1f} | - |")
        shutil.rmtree(out)
    table = "\n".join(["| camera | size | what | images/s | textures of one day (s) |", "|---|---|---|---|---|", *rows])
    write("synth_speed", res, table)


if __name__ == "__main__":
    main()
