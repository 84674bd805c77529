"""The peak memory of the process that runs ``index build`` (issue #45, deliverable 2 at the command level):
one process (``--engine local``) against the streamed Ray build (``--engine ray`` with an IVF), at two map
sizes. Each build runs in a fresh Python process that calls the library as the command does and reports its
own peak RSS (VmHWM); the Ray workers are other processes and are not counted (their share is in
scale_stream.md). Rendered warehouse images at 64 px, EfficientNet-Lite0 at 64 px (its default descriptor,
mid-level regions: 2,736 floats, 10.9 KB a reference), ``IVF64,Flat``, nothing cached.

    python benchmarks/build_memory.py --images 4000 16000
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402

FACTORY = "IVF64,Flat"

CHILD = textwrap.dedent("""
    import json, sys, time
    from pathlib import Path
    from placerec.core.engine import Engine
    from placerec.inference.build import build_index
    from placerec.inference.options import EmbedOptions
    man, out, engine = sys.argv[1], sys.argv[2], sys.argv[3]
    opts = EmbedOptions(cache_dir=None, workers=2, engine=Engine(engine, workers=2 if engine == "ray" else None))
    t = time.perf_counter()
    ix = build_index(man, out, model="efficientnet_lite0", input_size=64, factory=FACTORY,
                     options=opts)
    wall = time.perf_counter() - t
    status = {ln.split(":")[0]: int(ln.split()[1]) for ln in Path("/proc/self/status").read_text().splitlines()
              if ln.startswith(("VmHWM:", "RssAnon:", "RssFile:"))}
    print(json.dumps({"references": len(ix), "dim": ix.dim, "wall_s": wall, "peak_rss_mb": status["VmHWM"] / 1024,
                      "end_anon_mb": status["RssAnon"] / 1024, "end_file_mb": status["RssFile"] / 1024,
                      "streamed": bool(ix.meta.get("inverted_lists"))}))
""").replace("FACTORY", repr(FACTORY))


def render(n: int, root: Path) -> Path:
    from placerec.synth.scene import SceneConfig
    from placerec.synth.warehouse import render_dataset

    if not (root / "manifest.csv").is_file():
        render_dataset(root, SceneConfig(rows=max(2, n // 6), cols=3, size=64, seed=1), sweeps=2, unlabelled=0,
                       workers=2)
    return root / "manifest.csv"


def run(man: Path, out: Path, engine: str) -> dict[str, Any]:
    r = subprocess.run([sys.executable, "-c", CHILD, str(man), str(out), engine], capture_output=True, text=True,
                       timeout=3600)
    if r.returncode:
        raise SystemExit(f"{engine} build failed: {r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def table(r: dict[str, Any]) -> str:
    lines = [f"Peak RSS (VmHWM) of the building process, `{FACTORY}`, Lite0 64 px (the Ray workers not counted), "
             "and at its end the anonymous memory and the file pages mapped (Faiss maps `index.ivfdata`):", "",
             "| references | vectors MB | one process (local): peak MB / s | streamed Ray driver: peak MB / s "
             "| driver at the end: anon / file MB |", "|---|---|---|---|---|"]
    for row in r["rows"]:
        loc, ray = row["local"], row["ray"]
        lines.append(f"| {loc['references']:,} | {loc['references'] * loc['dim'] * 4 / 2**20:.0f} | "
                     f"{loc['peak_rss_mb']:.0f} / {loc['wall_s']:.0f} | {ray['peak_rss_mb']:.0f} / {ray['wall_s']:.0f} "
                     f"| {ray['end_anon_mb']:.0f} / {ray['end_file_mb']:.0f} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--images", type=int, nargs="+", default=[4000, 16000])
    ap.add_argument("--work", type=Path, default=Path("/tmp/build_memory"))
    args = ap.parse_args()
    rows = []
    for n in args.images:
        man = render(n, args.work / f"wh{n}")
        t = time.perf_counter()
        row = {"images": n, "local": run(man, args.work / f"local{n}", "local"),
               "ray": run(man, args.work / f"ray{n}", "ray")}
        assert row["ray"]["streamed"] and not row["local"]["streamed"]
        row["s"] = time.perf_counter() - t
        rows.append(row)
        print(row, flush=True)
    r = {"machine": machine(), "command": "python benchmarks/build_memory.py " + " ".join(sys.argv[1:]),
         "factory": FACTORY, "rows": rows}
    print(write("build_memory", r, table(r)).read_text())


if __name__ == "__main__":
    main()
