"""KISS-ICP's settings on the odometry benchmark's held-out drives: placerec's (max_range = the run's
longest return, voxel = a hundredth of it, KISS-ICP's own rule) against KISS-ICP's defaults (100 m, a 1 m
voxel) and two fixed voxels, beside our 2-D ICP (issue #34 part 3).

    python benchmarks/odometry.py ... --data /tmp/bench_odo10     # renders the drives (test.csv)
    python benchmarks/kiss_settings.py --data /tmp/bench_odo10

Writes benchmarks/results/kiss_settings.{json,md}.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402

import placerec.odometry.kiss as kiss  # noqa: E402
from placerec.odometry.lidar import consecutive_pairs, points_3d, read_sweeps, relative_motion, run_odometry  # noqa: E402


def pipeline_with(max_range: float | None = None, voxel: float | None = None):  # type: ignore[no-untyped-def]
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    def make(data_range: float):  # type: ignore[no-untyped-def]
        cfg = KISSConfig()
        cfg.data.max_range = max_range or data_range
        cfg.data.deskew = False
        cfg.mapping.voxel_size = voxel or cfg.data.max_range / 100.0
        return KissICP(cfg)

    return make


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", type=Path, required=True, help="the odometry benchmark's --data folder (test.csv)")
    args = ap.parse_args()
    test = args.data / "test.csv"
    sw = read_sweeps(test)
    pairs = consecutive_pairs(sw)
    pts = [points_3d(r) for r in sw.ranges]
    true = np.array([relative_motion(*sw.pose[a], *sw.pose[b]) for a, b in pairs])
    keep = ~sw.kidnap[pairs[:, 1]]
    rows, res = [], {"machine": machine(), "command": "python benchmarks/kiss_settings.py " + " ".join(sys.argv[1:]),
                     "settings": {}}
    default_make = kiss.pipeline
    for name, make in (("placerec (max_range = longest return, voxel / 100)", default_make),
                       ("KISS-ICP defaults (max_range 100 m, voxel 1 m)", pipeline_with(100.0)),
                       ("voxel 0.2 m", pipeline_with(voxel=0.2)), ("voxel 0.1 m", pipeline_with(voxel=0.1))):
        kiss.pipeline = make
        mot, ms = kiss.kiss_icp_motions(pts, sw.sequence, sw.kidnap, pairs)
        e = np.hypot(*(mot[keep, :2] - true[keep, :2]).T)
        he = np.abs((mot[keep, 2] - true[keep, 2] + 180) % 360 - 180)
        r = {"trans_err_mean_m": float(e.mean()), "trans_err_max_m": float(e.max()),
             "heading_err_mean_deg": float(he.mean()), "heading_err_max_deg": float(he.max()), "ms_per_sweep": ms}
        res["settings"][name] = r
        rows.append(f"| {name} | {100 * r['trans_err_mean_m']:.2f} cm | {100 * r['trans_err_max_m']:.1f} cm | "
                    f"{r['heading_err_mean_deg']:.2f} / {r['heading_err_max_deg']:.1f} deg | {ms:.2f} |")
    kiss.pipeline = default_make
    icp = run_odometry(None, test, methods=["icp"])["methods"]["icp"]
    rows.append(f"| our ICP (2-D point-to-line), for scale | {100 * icp['trans_err_mean_m']:.2f} cm | "
                f"{100 * icp['trans_err_max_m']:.1f} cm | {icp['heading_err_mean_deg']:.2f} / "
                f"{icp['heading_err_max_deg']:.1f} deg | {icp['ms_per_estimate']:.2f} |")
    res["icp"] = icp
    table = ["| KISS-ICP setting | mean translation error | max | heading error mean / max | ms per sweep |",
             "|---|---|---|---|---|", *rows]
    write("kiss_settings", res, "\n".join(table) + f"\n\n{int(keep.sum())} scored pairs of {test}.")


if __name__ == "__main__":
    main()
