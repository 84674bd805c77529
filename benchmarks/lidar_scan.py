"""LiDAR place recognition over circular azimuth shifts on robot revisits (issue #44: sensors that survive a turn).

    python benchmarks/lidar_scan.py --data /tmp/bsens/wh      # the data set of benchmarks/sensors.py --sweeps 6

Renders (or reuses) the warehouse of benchmarks/sensors.py (73 rows x 6 cells = 438 cells, camera, UWB, 60 GHz and
a 16 x 360 LiDAR range image per pose) and matches each query sweep to the reference sweeps, nothing learnt:

- control: nearest reference range image as it is (no shift): what a turn does to a plain comparison;
- exact: nearest reference at its best circular shift (placerec.sensors.scan.shift_distances), brute force;
- scan descriptor: the yaw-invariant Fourier magnitudes (scan_descriptor) in a Faiss L2 index, top-1, and its
  shortlist re-ranked by the exact shift distance.

The variant (coefficients kept, shortlist length) is chosen on a **tuning split**: the last training sweep as
queries against the other training sweeps. Every row is then reported on the **test split** (the held-out
sweeps, half facing back) against all training sweeps. Writes benchmarks/results/lidar_scan.{json,md}.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402

from placerec.core.cpus import cpu_count  # noqa: E402
from placerec.data.manifest import read_manifest  # noqa: E402
from placerec.sensors.data import read_lidar  # noqa: E402
from placerec.sensors.scan import scan_descriptor, shift_distances  # noqa: E402
from placerec.synth.scene import SceneConfig  # noqa: E402
from placerec.synth.warehouse import render_dataset  # noqa: E402

FREQS = (181, 32, 16)  # all coefficients of 360 bins, or the lowest ones
SHORTLISTS = (0, 20, 50)  # 0: the descriptor's top-1 as it is


def match(ranges: np.ndarray, q: np.ndarray, r: np.ndarray, method: str, freqs: int = 0, shortlist: int = 0
          ) -> np.ndarray:
    """The index (into ``r``) of each query's best reference."""
    import faiss

    if method == "control":
        x = np.log1p(ranges).reshape(len(ranges), -1).astype(np.float32)
        ix = faiss.IndexFlatL2(x.shape[1])
        ix.add(x[r])
        return ix.search(x[q], 1)[1][:, 0]
    if method == "exact":
        return np.array([int(shift_distances(ranges[i], ranges[r])[0].argmin()) for i in q])
    d = scan_descriptor(ranges, freqs)
    ix = faiss.IndexFlatL2(d.shape[1])
    ix.add(d[r])
    top = ix.search(d[q], max(shortlist, 1))[1]
    if not shortlist:
        return top[:, 0]
    return np.array([int(c[shift_distances(ranges[i], ranges[r][c])[0].argmin()]) for i, c in zip(q, top)])


def scores(best: np.ndarray, q: np.ndarray, r: np.ndarray, cell: np.ndarray, xy: np.ndarray) -> dict[str, float]:
    err = np.hypot(*(xy[r][best] - xy[q]).T)
    return {"accuracy": float((cell[r][best] == cell[q]).mean()), "error_median_m": float(np.median(err)),
            "within_0.5m": float((err < 0.5).mean()), "queries": int(len(q))}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sweeps", type=int, default=6)
    ap.add_argument("--rows", type=int, default=73)
    ap.add_argument("--lidar-bins", type=int, default=360)
    ap.add_argument("--data", type=Path, default=None, help="reuse a rendered data set")
    args = ap.parse_args()
    t0 = time.time()
    data = args.data or Path(tempfile.mkdtemp(prefix="placerec-scan-")) / "wh"
    cfg = SceneConfig(rows=args.rows, sensors="camera,uwb,mmwave,lidar", lidar_bins=args.lidar_bins)
    render_dataset(data, cfg, sweeps=args.sweeps, unlabelled=0, workers=cpu_count())
    man = read_manifest(data / "manifest.csv", images=False)
    ranges = np.stack([read_lidar(data / r["lidar"], f"row {i}")["range"] for i, r in enumerate(man.rows)])
    cell = np.array([r["cell"] for r in man.rows])
    xy = np.array([[float(r["x"]), float(r["y"])] for r in man.rows])
    sweep = np.array([int(r["sweep"]) for r in man.rows])
    split = np.array([r["split"] for r in man.rows])
    train = np.flatnonzero(split == "train")
    tune_q = train[sweep[train] == sweep[train].max()]
    tune_r = train[sweep[train] != sweep[train].max()]
    test_q, test_r = np.flatnonzero(split == "test"), train

    tuning = []
    for f in FREQS:
        for s in SHORTLISTS:
            sc = scores(match(ranges, tune_q, tune_r, "scan", f, s), tune_q, tune_r, cell, xy)
            tuning.append({"freqs": f, "shortlist": s, **sc})
            print(f"tuning: {f} coefficients, shortlist {s}: {100 * sc['accuracy']:.1f}%", flush=True)
    chosen = max(tuning, key=lambda t: (t["accuracy"], -t["shortlist"], -t["freqs"]))  # ties: the cheaper one
    rows = []
    variants = [("control: range image as it is, no shift", "control", 0, 0),
                ("exact: best circular shift, every reference", "exact", 0, 0),
                (f"scan descriptor, {chosen['freqs']} coefficients, top-1", "scan", chosen["freqs"], 0)]
    if chosen["shortlist"]:
        variants.append((f"scan descriptor, {chosen['freqs']} coefficients, shortlist {chosen['shortlist']} "
                         "re-ranked by the exact shift", "scan", chosen["freqs"], chosen["shortlist"]))
    for name, method, f, s in variants:
        t = time.time()
        best = match(ranges, test_q, test_r, method, f, s)
        sec = time.time() - t
        sc = scores(best, test_q, test_r, cell, xy)
        rows.append({"model": name, "freqs": f, "shortlist": s, "ms_per_query": 1000 * sec / len(test_q), **sc})
        print(f"test: {name}: {100 * sc['accuracy']:.1f}%", flush=True)
    res = {"machine": machine(), "command": "python benchmarks/lidar_scan.py " + " ".join(sys.argv[1:]),
           "tuning": tuning, "chosen": {"freqs": chosen["freqs"], "shortlist": chosen["shortlist"]}, "rows": rows,
           "elapsed_s": time.time() - t0}
    lines = ["| LiDAR model (test: held-out sweeps vs training sweeps) | cell accuracy | median error m | "
             "within 0.5 m | ms per query |", "|---|---|---|---|---|"]
    lines += [f"| {r['model']} | {100 * r['accuracy']:.1f}% | {r['error_median_m']:.3f} | {100 * r['within_0.5m']:.1f}% "
              f"| {r['ms_per_query']:.1f} |" for r in rows]
    tl = ["| coefficients | shortlist | tuning accuracy |", "|---|---|---|"]
    tl += [f"| {t['freqs']} | {t['shortlist'] or 'top-1'} | {100 * t['accuracy']:.1f}% |" for t in tuning]
    write("lidar_scan", res, "\n".join(lines) + "\n\nChosen on the tuning split (the last training sweep, "
          f"{len(tune_q)} queries, against the other training sweeps):\n\n" + "\n".join(tl)
          + f"\n\n{args.rows * 6} cells, {args.sweeps} sweeps ({len(test_q)} held-out queries, {len(test_r)} "
          f"references), {args.lidar_bins} azimuth bins; nothing learnt. Published LiDAR (PointNet, 438 cells): "
          f"46.4%. Total {res['elapsed_s']:.0f} s.")


if __name__ == "__main__":
    main()
