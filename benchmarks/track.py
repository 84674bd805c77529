"""Tracking on the synthetic warehouse's held-out drives (issue #14), and the filter's cost.

Renders the 438-cell aisle (11 sweeps; index = the 8 training sweeps) and continuous drives on
the held-out days with noisy wheel odometry and one kidnap each; embeds every frame once at 4
yaw rotations; then runs the particle filter with odometry, without it (speed prior), and
sequence matching, beside the single-image answer of the same candidates. Separately times one
filter step (2000 particles, 438 places) on fixed candidates.

    python benchmarks/track.py --out benchmarks/out/track
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402

from placerec.apps.targets import open_localizer
from placerec.data.manifest import read_manifest  # noqa: E402
from placerec.data.sequences import Motion
from placerec.inference.build import build_index  # noqa: E402
from placerec.inference.options import EmbedOptions
from placerec.synth.scene import SceneConfig
from placerec.synth.warehouse import render_dataset
from placerec.tracking.filter import FilterConfig, ParticleFilter
from placerec.tracking.places import Places
from placerec.tracking.report import track_report
from placerec.tracking.track import observe, track


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("benchmarks/out/track"))
    ap.add_argument("--size", type=int, default=128, help="rendered image side")
    ap.add_argument("--input", type=int, default=128, help="network input side")
    ap.add_argument("--model", default="efficientnet_lite0", help="model name or a placerec checkpoint")
    ap.add_argument("--sequences", type=int, default=2)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--rotations", type=int, default=8)
    args = ap.parse_args()
    data = args.out / "warehouse"
    render_dataset(data, SceneConfig(size=args.size), sweeps=11, unlabelled=0, workers=2,
                   sequences=args.sequences, sequence_frames=args.frames)
    idx = args.out / "index"
    if not (idx / "meta.json").is_file():
        kw = {"input_size": args.input} if not args.model.endswith(".pt") else {}
        build_index(data / "manifest.csv", idx, model=args.model, split="train", options=EmbedOptions(workers=2), **kw, overwrite=True)
    loc = open_localizer(idx, k=args.k, options=EmbedOptions(workers=0))
    m = read_manifest(data / "sequences" / "manifest.csv")
    places = Places.of(loc)
    obs = observe(loc, m.files, len(places.ref_place), rotations=args.rotations)
    rows = []
    runs = (("filter, wheel odometry, 2000 particles", {"method": "filter", "filter_cfg": FilterConfig(particles=2000)}),
            ("filter, wheel odometry (1000 particles, the default)", {"method": "filter"}),
            ("filter, no odometry", {"method": "filter", "use_odometry": False}),
            ("seqslam (plane, L=40)", {"method": "seqslam"}))
    for name, kw in runs:
        res = track(loc, m, observed=obs, rotations=args.rotations, **kw)  # type: ignore[arg-type]
        rep = track_report(res, m, loc.label_kind)
        rep.pop("_arrays")
        rows.append({"name": name, **rep})
        print(name, rep["tracker"], rep["kidnaps"], flush=True)
    # one filter step on fixed candidates, 438 places
    step = {"places": len(places.labels)}
    for n in (2000, 1000):
        step[f"{n}_particles"] = filter_step_ms(places, n, args.k)
    t = ["Held-out drives: " + f"{args.sequences} x {args.frames} frames at 10 Hz, 1 m/s, one kidnap each; "
         f"index: 8 training sweeps of the 438-cell aisle, {args.model} at {args.input} px, k={args.k}, "
         f"{args.rotations} yaw rotations per frame. Cell accuracy: the tracked cell is the true 1 ft (0.3 m) cell.", "",
         "| tracker | cell accuracy | after first fix | within 0.5 m | error p50 / p95 (m) | single image accuracy | "
         "single p50 / p95 (m) | first fix (frames) | kidnap recovery (frames) |",
         "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        tr, si = r["tracker"], r["single_image"]
        t.append(f"| {r['name']} | {pc(tr['accuracy'])} | {pc(tr['accuracy_after_first_fix'])} | "
                 f"{pc(tr['within_fix_radius'])} | "
                 f"{tr['error_m']['p50']:.2f} / {tr['error_m']['p95']:.2f} | {pc(si['accuracy'])} | "
                 f"{si['error_m']['p50']:.2f} / {si['error_m']['p95']:.2f} | "
                 f"{', '.join(str(v) for v in r['first_fix_frame'].values())} | "
                 f"{', '.join(str(k['frames_to_recover']) for k in r['kidnaps'])} |")
    t += ["", f"Filter step ({step['places']} places, k={args.k}, fixed candidates): "
          + "; ".join(f"{n} particles p50 {step[f'{n}_particles']['p50_ms']:.2f} ms, p95 "
                      f"{step[f'{n}_particles']['p95_ms']:.2f} ms" for n in (2000, 1000))
          + f". Embedding {obs[2]:.1f} ms per frame ({args.rotations} rotations, batched)."]
    cmd = "python benchmarks/track.py " + " ".join(sys.argv[1:])
    write("track", {"machine": machine(), "command": cmd, "rows": rows, "filter_step": step}, "\n".join(t))


def pc(v: float | None) -> str:
    return "n/a" if v is None else f"{100 * v:.1f}%"


def filter_step_ms(places: Places, particles: int, k: int) -> dict[str, float]:
    pf = ParticleFilter(places, FilterConfig(particles=particles))
    xy = places.xy[:k]
    w = np.full(k, 1.0 / k)
    mo = Motion("robot", 0.1, 0.0, 1.0, 0.1)
    for _ in range(20):
        pf.step(xy, w, mo)
    ts = []
    for _ in range(300):
        t = time.perf_counter()
        pf.step(xy, w, mo)
        ts.append(1000 * (time.perf_counter() - t))
    return {"p50_ms": float(np.median(ts)), "p95_ms": float(np.percentile(ts, 95))}


if __name__ == "__main__":
    main()
