"""Radial-patch pretext: samples generated per second (must not bottleneck training) and
pretext training images/s.

    python benchmarks/pretext_speed.py [--size 224]

Writes benchmarks/results/pretext_speed.{json,md}.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402

from placerec.models.embedder import build_embedder  # noqa: E402
from placerec.models.heads import PretextNet  # noqa: E402
from placerec.synth.scene import SceneConfig
from placerec.synth.warehouse import WarehouseScene
from placerec.training.pretext import RadialPatchTask, pretext_loss  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--batch", type=int, default=16)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    sc = WarehouseScene(SceneConfig(size=256))
    img = sc.render(0.9, 6.0, 0.0, 0)
    res = {"machine": machine(), "command": "python benchmarks/pretext_speed.py " + " ".join(sys.argv[1:]),
           "samples": {}, "training": {}}
    rows = []
    for n in (2, 4, 7, 10):
        task = RadialPatchTask(n, out_size=args.size, labels="relative")
        rng = np.random.default_rng(0)
        task.sample(img, sc.geometry, rng)
        k = 200
        t = time.perf_counter()
        for _ in range(k):
            task.sample(img, sc.geometry, rng)
        sps = k / (time.perf_counter() - t)
        res["samples"][str(n)] = sps
        rows.append(f"| sample generation (crop + task), 1 core | {n} | - | {sps:.0f} |")
    torch.set_num_threads(2)
    for model in ("resnet18", "efficientnet_lite0"):
        for size in sorted({64, 96, args.size}):
            net = PretextNet(build_embedder(model, "random", pooling="avg", input_size=size), 4)
            net.to(memory_format=torch.channels_last)
            opt = torch.optim.SGD(net.parameters(), lr=0.01, momentum=0.9)
            x = torch.randn(args.batch, 3, size, size).contiguous(memory_format=torch.channels_last)
            y = torch.stack([torch.randperm(4) for _ in range(args.batch)])

            def step() -> None:
                loss = pretext_loss(net(x), y)
                opt.zero_grad()
                loss.backward()
                opt.step()

            step()
            t = time.perf_counter()
            steps = 3 if size >= 200 else 6
            for _ in range(steps):
                step()
            ips = steps * args.batch / (time.perf_counter() - t)
            res["training"][f"{model}_{size}"] = ips
            rows.append(f"| pretext training step (SGD, batch {args.batch}, 2 threads) | 4 | {model} {size} px | {ips:.1f} |")
    table = "\n".join(["| what | patches | model | images/s |", "|---|---|---|---|", *rows])
    write("pretext_speed", res, table)


if __name__ == "__main__":
    main()
