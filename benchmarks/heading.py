"""A heading in every answer (issue #32 part 3): the compass's error on the built-in hard split and on
the held-out drives, and what it costs per query.

1. **Hard split** (robot revisits: queries between the reference poses, driving either way along the
   aisle with a wobble of 8 degrees, 15% of them turning in place at any heading; references all face
   +y within 2 degrees): an index of the 8 training sweeps (EfficientNet-Lite0, GeM, 4 query
   rotations, as ``index build`` makes it), every held-out query answered with its heading
   (``query --json``'s ``heading``). Error against the manifest's ``heading``, for all answers and for
   those whose place is right (within 1 m), by how far the query is turned from its reference.
2. **Drives**: the tracker's heading (``track``'s ``answer.heading``) on the held-out drives, the
   particle filter with odometry (its own heading) and sequence matching (the compass).

    python benchmarks/heading.py --data /tmp/b/wh --out /tmp/b/heading
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402

from placerec.apps.targets import open_localizer  # noqa: E402
from placerec.data.manifest import read_manifest  # noqa: E402
from placerec.inference.build import build_index  # noqa: E402
from placerec.inference.heading import angle_error  # noqa: E402
from placerec.inference.options import EmbedOptions  # noqa: E402
from placerec.tracking.places import Places  # noqa: E402
from placerec.tracking.report import track_report  # noqa: E402
from placerec.tracking.track import observe, track  # noqa: E402


def stats(e: np.ndarray) -> dict[str, float]:
    e = e[np.isfinite(e)]
    return {"n": int(e.size), "median": float(np.median(e)) if e.size else float("nan"),
            "p95": float(np.percentile(e, 95)) if e.size else float("nan"),
            "within_5": float((e <= 5).mean()) if e.size else float("nan"),
            "within_15": float((e <= 15).mean()) if e.size else float("nan")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--out", type=Path, default=Path("/tmp/heading"))
    ap.add_argument("--input", type=int, default=128)
    args = ap.parse_args()
    idx = args.out / "index"
    if not (idx / "meta.json").is_file():
        build_index(args.data / "manifest.csv", idx, model="efficientnet_lite0", input_size=args.input,
                    split="train", options=EmbedOptions(workers=2, cache_dir=None))
    loc = open_localizer(idx, k=5, options=EmbedOptions(workers=0, cache_dir=None))
    m = read_manifest(args.data / "manifest.csv").split("test")
    out, ok = loc.outputs_for_files(list(m.files))
    res = loc.results(out, [str(f) for f in m.files])
    t = time.perf_counter()
    loc.with_headings(res)
    ms = 1000 * (time.perf_counter() - t) / len(res)
    truth = np.array([float(r["heading"]) for r in m.rows])
    est = np.array([np.nan if r.answer.heading is None else r.answer.heading for r in res])
    conf = np.array([np.nan if r.answer.heading_confidence is None else r.answer.heading_confidence for r in res])
    err = angle_error(est, truth)
    right = np.hypot(*(np.array([[r.answer.x, r.answer.y] for r in res]) - m.xy()).T) <= 1.0
    ref_h = np.array([float(loc.index.references[int(r.ids[0])]["heading"]) for r in res])
    turn = angle_error(truth, ref_h)
    rows = {"all answers": stats(err), "place right (within 1 m)": stats(err[right]),
            "place wrong": stats(err[~right])}
    for lo, hi in ((0, 30), (30, 150), (150, 181)):
        sel = (turn >= lo) & (turn < hi)
        rows[f"turned {lo}-{min(hi, 180)} deg from its reference"] = stats(err[sel])
    big = err > 15
    hard = {"compass_ms_per_query": ms, "median_confidence_right": float(np.nanmedian(conf[~big])),
            "median_confidence_wrong": float(np.nanmedian(conf[big])) if big.any() else None, "rows": rows,
            "queries": len(res), "place_recall_1m": float(right.mean())}
    print(hard, flush=True)

    drives = {}
    seq = read_manifest(args.data / "sequences" / "manifest.csv")
    obs = observe(loc, seq.files, len(Places.of(loc).ref_place), rotations=8)
    for name, kw in (("filter, wheel odometry", {"method": "filter"}), ("seqslam (compass)", {"method": "seqslam"})):
        rep = track_report(track(loc, seq, observed=obs, rotations=8, **kw), seq, "cell", 1.0)
        drives[name] = {"heading_error_deg": rep["tracker"]["heading_error_deg"],
                        "within_1m": rep["tracker"]["within_fix_radius"]}
        print(name, drives[name], flush=True)

    def f(v: float | None, pc: bool = False) -> str:
        return "-" if v is None or v != v else (f"{100 * v:.1f}%" if pc else f"{v:.1f}")

    md = [f"Hard split, {len(res)} held-out queries, index of the 8 training sweeps (Lite0, {args.input} px, GeM, "
          f"4 query rotations); place recall@1 within 1 m {100 * right.mean():.1f}%. Compass {ms:.2f} ms per query "
          "(decode of query and reference at 256 px, polar images, FFT).", "",
          "| queries | n | median error (deg) | p95 (deg) | within 5 deg | within 15 deg |", "|---|---|---|---|---|---|"]
    md += [f"| {k} | {v['n']} | {f(v['median'])} | {f(v['p95'])} | {f(v['within_5'], True)} | "
           f"{f(v['within_15'], True)} |" for k, v in rows.items()]
    md += ["", "Held-out drives (2 x 300 frames), the tracker's heading:", "",
           "| tracker | median error (deg) | p95 (deg) | within 1 m |", "|---|---|---|---|"]
    md += [f"| {k} | {f(v['heading_error_deg']['p50'])} | {f(v['heading_error_deg']['p95'])} | "
           f"{f(v['within_1m'], True)} |" for k, v in drives.items()]
    write("heading", {"machine": machine(), "command": "python benchmarks/heading.py " + " ".join(sys.argv[1:]),
                      "hard_split": hard, "drives": drives}, "\n".join(md))


if __name__ == "__main__":
    main()
