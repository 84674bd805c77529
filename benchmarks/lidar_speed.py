"""Speed of the synthetic VLP-16: milliseconds per sweep of ``lidar_sweep`` (the ray cast against the
day's boxes and the room), for the default warehouse and the small aisle the tests render.

    python benchmarks/lidar_speed.py [--n 20]

Writes benchmarks/results/lidar_speed.{json,md}. One process, one core's worth of numpy.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402

from placerec.synth import sensors  # noqa: E402
from placerec.synth.scene import SceneConfig
from placerec.synth.warehouse import WarehouseScene

CONFIGS = {"default warehouse": SceneConfig(sensors="camera,lidar"),
           "test aisle (16 x 3 cells, 128 bins)": SceneConfig(rows=16, cols=3, size=64, seed=4, sensors="camera,lidar",
                                                             lidar_bins=128)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=20, help="sweeps per configuration")
    args = ap.parse_args()
    res = {"machine": machine(), "command": "python benchmarks/lidar_speed.py " + " ".join(sys.argv[1:]), "configs": {}}
    rows = []
    for name, cfg in CONFIGS.items():
        boxes, refl = sensors.solid_boxes(cfg, 0)
        scene = WarehouseScene(cfg)
        room = (*scene.x_range, *scene.y_range, 0.0, cfg.ceiling_height)
        rng = np.random.default_rng(0)
        xs = rng.uniform(scene.x_range[0] + 0.5, scene.x_range[1] - 0.5, args.n)
        ys = rng.uniform(scene.y_range[0] + 0.5, scene.y_range[1] - 0.5, args.n)
        sensors.lidar_sweep(cfg, boxes, refl, room, xs[0], ys[0], 37.0, np.random.default_rng(1))  # warm-up
        t = time.perf_counter()
        for x, y in zip(xs, ys):
            sensors.lidar_sweep(cfg, boxes, refl, room, float(x), float(y), 37.0, np.random.default_rng(1))
        ms = 1000 * (time.perf_counter() - t) / args.n
        rays = len(sensors.LIDAR_ELEVATIONS) * cfg.lidar_bins
        res["configs"][name] = {"ms_per_sweep": ms, "rays": rays, "boxes": int(len(boxes)), "sweeps": args.n}
        rows.append(f"| {name} | {rays} | {len(boxes)} | {ms:.1f} |")
    table = "\n".join(["| scene | rays per sweep | boxes | ms per sweep |", "|---|---|---|---|", *rows])
    write("lidar_speed", res, table)


if __name__ == "__main__":
    main()
