"""``placerec serve`` per-frame latency, over a pipe, against decode + embed at batch 1 (issue #17 item 4).

Uses the index and drives of ``benchmarks/track.py`` (run it first): a child ``placerec serve``
process gets one frame at a time and the round trip (write the request, read the answer) is timed,
after 5 warm-up frames; plain retrieval, and ``--track`` (particle filter, 8 rotations, odometry in
each request). Anchor, in this process: decode + preprocess + embed of the same frames at batch 1.

    python benchmarks/serve.py
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402

from placerec.apps.targets import open_localizer
from placerec.data.sequences import relative_motion
from placerec.inference.embed import timed_input
from placerec.inference.options import EmbedOptions

OUT = Path("benchmarks/out/track")
ODOM = ("x_odom", "y_odom", "heading_odom")


def round_trips(args: list[str], reqs: list[str]) -> list[float]:
    p = subprocess.Popen([sys.executable, "-c", "from placerec.cli.main import main; main()", "serve", *args],
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
    assert p.stdin is not None and p.stdout is not None
    ts = []
    for i, r in enumerate(reqs):
        t = time.perf_counter()
        p.stdin.write(r + "\n")
        p.stdin.flush()
        ans = json.loads(p.stdout.readline())
        if "error" in ans:
            raise SystemExit(ans["error"])
        if i >= 5:
            ts.append(1000 * (time.perf_counter() - t))
    p.stdin.close()
    p.wait(timeout=60)
    return ts


def main() -> None:
    rows = list(csv.DictReader((OUT / "warehouse" / "sequences" / "manifest.csv").open()))[:105]
    files = [str(OUT / "warehouse" / "sequences" / r["path"]) for r in rows]
    loc = open_localizer(OUT / "index", k=10, options=EmbedOptions(workers=0, batch_size=1))
    for f in files[:5]:
        loc.outputs(timed_input(f, loc.geometry, loc.model.config)[0])
    anchor = []
    for f in files[5:]:
        t = time.perf_counter()
        loc.outputs(timed_input(f, loc.geometry, loc.model.config)[0])
        anchor.append(1000 * (time.perf_counter() - t))
    plain = round_trips([str(OUT / "index")], files)
    reqs = []
    for i, (f, r) in enumerate(zip(files, rows)):
        q = {"path": f, "dt": 0.1}
        if i:
            pose = [float(rows[i - 1][c]) for c in ODOM] + [float(r[c]) for c in ODOM]
            fwd, left, turn = relative_motion(*pose)
            q.update(dx=fwd, dy=left, dheading=turn)
        reqs.append(json.dumps(q))
    tracked = round_trips([str(OUT / "index"), "--track"], reqs)
    a = float(np.median(anchor))
    res = {"anchor_decode_embed_ms_p50": a,
           "serve_p50_ms": float(np.median(plain)), "serve_p95_ms": float(np.percentile(plain, 95)),
           "serve_track_p50_ms": float(np.median(tracked)), "serve_track_p95_ms": float(np.percentile(tracked, 95))}
    t = ["Index: benchmarks/track.py's (438-cell aisle, EfficientNet-Lite0 128 px); 100 frames of a held-out "
         "drive, one at a time over a pipe, after 5 warm-up frames.", "",
         "| mode | p50 | p95 | p50 / anchor |", "|---|---|---|---|",
         f"| anchor: decode + embed at batch 1 (in process) | {a:.1f} ms | {np.percentile(anchor, 95):.1f} ms | 1.00 |",
         f"| `placerec serve` (retrieval, k=10) | {res['serve_p50_ms']:.1f} ms | {res['serve_p95_ms']:.1f} ms | "
         f"{res['serve_p50_ms'] / a:.2f} |",
         f"| `placerec serve --track` (8 rotations, particle filter) | {res['serve_track_p50_ms']:.1f} ms | "
         f"{res['serve_track_p95_ms']:.1f} ms | {res['serve_track_p50_ms'] / a:.2f} |"]
    write("serve", {"machine": machine(), "command": "python benchmarks/serve.py", **res}, "\n".join(t))
    print("\n".join(t))


if __name__ == "__main__":
    main()
