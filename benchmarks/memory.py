"""Peak memory of the commands a user waits for (issue #42 part 1): ``index build``, ``query`` of 1 and 120
images in one call, ``evaluate`` of 120 and 360 queries, and ``evaluate --compare`` of 1 and 4 variants,
each a fresh ``placerec`` process measured by GNU time (maximum resident set size). A command's peak should
follow its working set (the model, one batch, the index), not the number of queries or variants.

Data: ``placerec synth warehouse --sweeps 3 --rows 20 --size 128`` (240 references, 120 robot queries; the
360-query manifest lists copies of them three times).

    python benchmarks/memory.py --work /tmp/mem
"""

from __future__ import annotations

import argparse
import csv
import shutil
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402


def peak_mb(cmd: list[str]) -> tuple[float, float]:
    """(peak RSS in MB, wall seconds) of one command run under GNU time."""
    t = time.perf_counter()
    r = subprocess.run(["/usr/bin/time", "-f", "%M", *cmd], capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{r.stderr[-2000:]}")
    return int(r.stderr.strip().splitlines()[-1]) / 1024, time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--name", default="memory")
    args = ap.parse_args()
    if not shutil.which("/usr/bin/time"):
        raise SystemExit("needs GNU time at /usr/bin/time (apt-get install time)")
    wh = args.work / "wh"
    if not (wh / "manifest.csv").is_file():
        subprocess.run(["placerec", "synth", "warehouse", str(wh), "--sweeps", "3", "--rows", "20", "--size", "128",
                        "--unlabelled", "0", "--sequences", "0", "--quiet"], check=True)
    with open(wh / "manifest.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    tests = [r for r in rows if r["split"] == "test"]
    triple = wh / "queries360.csv"  # the 120 queries three times, as copies (a manifest lists a file once)
    copies = []
    for k in range(3):
        for r in tests:
            dest = Path(f"copies{k}") / r["path"]
            (wh / dest).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(wh / r["path"], wh / dest)
            copies.append({**r, "path": dest.as_posix()})
    with open(triple, "w", newline="") as fh:
        w = csv.DictWriter(fh, list(rows[0]))
        w.writeheader()
        w.writerows(copies)
    idx = args.work / "idx"
    q = ["--quiet", "--no-cache"]
    runs = [("index build (240 references)", ["placerec", "index", "build", str(wh / "manifest.csv"), "--split",
                                              "train", "--out", str(idx), "--overwrite", *q])]
    images = [str(wh / r["path"]) for r in tests]
    runs += [("query, 1 image", ["placerec", "query", str(idx), images[0], "--quiet"]),
             ("query, 120 images in one call", ["placerec", "query", str(idx), *images, "--quiet"]),
             ("evaluate, 120 queries", ["placerec", "evaluate", str(idx), str(wh / "manifest.csv"), "--split", "test",
                                        *q]),
             ("evaluate, 360 queries", ["placerec", "evaluate", str(idx), str(triple), *q]),
             ("evaluate --compare, 1 variant beside the index", ["placerec", "evaluate", str(idx), str(wh / "manifest.csv"), "--split",
                                                 "test", "--compare", "descriptor=global", *q]),
             ("evaluate --compare, 4 variants beside the index", ["placerec", "evaluate", str(idx), str(wh / "manifest.csv"), "--split",
                                                 "test", "--compare", "descriptor=global,mb5:3x3;pooling=avg,gem", *q])]
    out = []
    for what, cmd in runs:
        mb, s = peak_mb(cmd)
        print(f"{what:36s} {mb:8.0f} MB {s:7.1f} s", flush=True)
        out.append({"command": what, "argv": cmd, "peak_rss_mb": mb, "seconds": s})
    lines = ["| command | peak RSS | wall |", "|---|---|---|"]
    lines += [f"| {r['command']} | {r['peak_rss_mb']:,.0f} MB | {r['seconds']:.1f} s |" for r in out]
    write(args.name, {"machine": machine(), "command": " ".join(sys.argv), "runs": out},
          "Each a fresh process under GNU time (maximum resident set size); EfficientNet-Lite0 at 224 px, the "
          "default descriptor, 4 yaw rotations per query.\n\n" + "\n".join(lines))


if __name__ == "__main__":
    main()
