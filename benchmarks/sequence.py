"""Sequence localisation without odometry (issue #32 part 2): the route case and the built-in drives.

1. **Route case**: the reference is one recorded drive (300 frames at 1 m/s, 10 Hz, one day) and
   the queries are the same route driven on another day at another speed (0.6 m/s for 300 frames,
   1.6 m/s for 180 frames), with frame order as the only signal (no odometry columns; x,y only to
   score). The index holds the reference drive (its ``sequence``/``timestamp`` columns make it a
   route), so ``seqslam`` matches along it with its velocity search.
2. **Built-in drives**: the held-out drives of the rendered warehouse (with wheel odometry and a
   kidnap each) against the index of the 8 training sweeps (a grid of places, no route).

Each tracker runs on the same candidates (every frame embedded once at 8 yaw rotations); the single
image row is the answer of those candidates alone. An untrained control (random ResNet18) runs the
route case too.

    python benchmarks/sequence.py --out /tmp/b/seq --data /tmp/b/wh
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402

from placerec.apps.targets import open_localizer  # noqa: E402
from placerec.data.manifest import read_manifest  # noqa: E402
from placerec.inference.build import build_index  # noqa: E402
from placerec.inference.options import EmbedOptions  # noqa: E402
from placerec.synth.scene import SceneConfig  # noqa: E402
from placerec.synth.warehouse import render_dataset  # noqa: E402
from placerec.tracking.places import Places  # noqa: E402
from placerec.tracking.report import track_report  # noqa: E402
from placerec.tracking.seqmatch import SeqConfig  # noqa: E402
from placerec.tracking.track import observe, track  # noqa: E402

KEEP = ("path", "x", "y", "heading", "cell", "section", "sequence", "timestamp", "kidnap")


def route_drive(out: Path, speed: float, frames: int, sweeps: int, size: int, kidnaps: int = 0,
                jitter: float = 0.0) -> Path:
    """One drive of the warehouse's first held-out route at ``speed`` m/s (``kidnaps`` times carried elsewhere,
    its speed wandering by ``jitter``), without its odometry columns, as a manifest beside its data set (which
    holds only its own files). Its day is the first held-out sweep's of a rendering of ``sweeps`` sweeps."""
    extra = f"_{frames}_{kidnaps}_{jitter:g}" if kidnaps or jitter else ""
    data = out / f"drive_{speed:g}{extra}_{sweeps}"
    render_dataset(data, SceneConfig(size=size, drive_speed=speed, kidnaps=kidnaps, drive_speed_jitter=jitter),
                   sweeps=sweeps, unlabelled=0, workers=2, sequences=1, sequence_frames=frames)
    m = read_manifest(data / "sequences" / "manifest.csv")
    dst = out / f"route_{speed:g}{extra}_{sweeps}.csv"
    with dst.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(KEEP))
        w.writeheader()
        w.writerows({**{k: r.get(k, 0) for k in KEEP}, "path": str(f)} for r, f in zip(m.rows, m.files))
    return dst


def runs(loc: object, man_path: Path, trackers: list[tuple[str, dict]], radius: float, rotations: int = 8
         ) -> list[dict]:
    m = read_manifest(man_path)
    obs = observe(loc, m.files, len(Places.of(loc, need_xy=False).ref_place), rotations=rotations)  # type: ignore[arg-type]
    rows = []
    for name, kw in trackers:
        res = track(loc, m, observed=obs, rotations=rotations, **kw)  # type: ignore[arg-type]
        rep = track_report(res, m, "cell", radius)
        rep.pop("_arrays")
        t, s = rep["tracker"], rep["single_image"]
        rows.append({"tracker": name, "fixed": t["fixed"], "within": t["within_fix_radius"], "lost": t["lost"],
                     "p50_m": t["error_m"]["p50"], "p95_m": t["error_m"]["p95"], "single_within": s["within_fix_radius"],
                     "track_ms_p50": rep["latency_ms"]["track_p50"], "frames": rep["frames"]})
        print(name, rows[-1], flush=True)
    return rows


def route_adaptation(ref: Path, queries: dict[str, Path], args: argparse.Namespace) -> list[dict]:
    """``placerec adapt`` on the reference drive alone (frame order the only signal: no odometry, no
    positions), then the route case with the adapted index beside the off-the-shelf one at its size."""
    from placerec.training.adapt import AdaptSpec, adapt

    size = AdaptSpec().size
    ckpt = adapt(ref, args.out / "adapted.pt", AdaptSpec(size=size), workers=2, overwrite=True)
    opts = EmbedOptions(workers=2, cache_dir=None)
    rows = []
    for name, model in (("off the shelf", "efficientnet_lite0"), ("adapted to the reference drive", str(ckpt))):
        idx = args.out / f"adapt_index_{name.split()[0]}"
        build_index(ref, idx, model=model, input_size=size if model == "efficientnet_lite0" else None, options=opts,
                    overwrite=True)
        loc = open_localizer(idx, k=10, options=EmbedOptions(workers=0, cache_dir=None))
        for qname, q in queries.items():
            for r in runs(loc, q, [("seqslam, causal", {"method": "seqslam"}),
                                   ("seqslam, offline", {"method": "seqslam", "seq_cfg": SeqConfig(offline=True)})],
                          args.radius):
                rows.append({"model": f"Lite0 {size} px, {name}", "query": qname, **r})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/seq"))
    ap.add_argument("--data", type=Path, help="a rendered warehouse with sequences (for the built-in drives)")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--input", type=int, default=128)
    ap.add_argument("--radius", type=float, default=1.0, help="metres: a fix within it is right")
    ap.add_argument("--adapt", action="store_true", help="also adapt to the reference drive (placerec adapt) "
                                                          "and track with the adapted index (part 4)")
    args = ap.parse_args()
    opts = EmbedOptions(workers=2, cache_dir=None)
    ref = route_drive(args.out, 1.0, 300, 11, args.size)
    queries = {"0.6x (300 frames)": route_drive(args.out, 0.6, 300, 12, args.size),
               "1.6x (180 frames)": route_drive(args.out, 1.6, 180, 12, args.size)}
    seq = [("seqslam, causal (track, serve)", {"method": "seqslam"}),
           ("seqslam, offline (evaluate --track)", {"method": "seqslam", "seq_cfg": SeqConfig(offline=True)}),
           ("filter, no odometry", {"method": "filter", "use_odometry": False})]
    route_rows = []
    for model, weights in (("efficientnet_lite0", None), ("resnet18", "random")):
        idx = args.out / f"route_index_{model}"
        build_index(ref, idx, model=model, weights=weights, input_size=args.input, options=opts, overwrite=True)
        loc = open_localizer(idx, k=10, options=EmbedOptions(workers=0, cache_dir=None))
        for qname, q in queries.items():
            for r in runs(loc, q, seq, args.radius):
                route_rows.append({"model": model + (" (random: untrained control)" if weights else ""),
                                   "query": qname, **r})
    adapt_rows = route_adaptation(ref, queries, args) if args.adapt else []
    drive_rows = []
    if args.data is not None:
        idx = args.out / "grid_index"
        build_index(args.data / "manifest.csv", idx, model="efficientnet_lite0", input_size=args.input,
                    split="train", options=opts, overwrite=True)
        loc = open_localizer(idx, k=10, options=EmbedOptions(workers=0, cache_dir=None))
        drive_rows = runs(loc, args.data / "sequences" / "manifest.csv",
                          [("filter, wheel odometry", {"method": "filter"}),
                           ("filter, no odometry", {"method": "filter", "use_odometry": False}),
                           ("seqslam, causal", {"method": "seqslam"}),
                           ("seqslam, offline", {"method": "seqslam", "seq_cfg": SeqConfig(offline=True)})],
                          args.radius)

    def pc(v: float | None) -> str:
        return "-" if v is None else f"{100 * v:.1f}%"

    md = [f"Route case: within {args.radius:g} m of the truth and not lost (fixed); the reference drive's 300 frames "
          f"are the index (Lite0 / ResNet18 at {args.input} px, GeM); the route matcher searches velocities 0.5-2 "
          "reference frames per frame; every frame matched at 8 yaw rotations.", "",
          "| model | query drive | tracker | fixed | within radius | lost | error p50 / p95 (m) | single image within "
          "radius |", "|---|---|---|---|---|---|---|---|"]
    md += [f"| {r['model']} | {r['query']} | {r['tracker']} | {pc(r['fixed'])} | {pc(r['within'])} | {pc(r['lost'])} "
           f"| {r['p50_m']:.2f} / {r['p95_m']:.2f} | {pc(r['single_within'])} |" for r in route_rows]
    if adapt_rows:
        md += ["", "Adaptation to the site without labels (part 4): placerec adapt on the reference drive alone "
               "(frame order only), the adapted index against the off-the-shelf one at the same size:", "",
               "| embedder | query drive | tracker | fixed | within radius | single image within radius |",
               "|---|---|---|---|---|---|"]
        md += [f"| {r['model']} | {r['query']} | {r['tracker']} | {pc(r['fixed'])} | {pc(r['within'])} | "
               f"{pc(r['single_within'])} |" for r in adapt_rows]
    if drive_rows:
        md += ["", "Built-in held-out drives (2 x 300 frames, one kidnap each) against the 8 training sweeps "
               "(a grid, no route):", "", "| tracker | fixed | within radius | lost | error p50 / p95 (m) | single "
               "image within radius |", "|---|---|---|---|---|---|"]
        md += [f"| {r['tracker']} | {pc(r['fixed'])} | {pc(r['within'])} | {pc(r['lost'])} | "
               f"{r['p50_m']:.2f} / {r['p95_m']:.2f} | {pc(r['single_within'])} |" for r in drive_rows]
    write("sequence", {"machine": machine(), "command": "python benchmarks/sequence.py " + " ".join(sys.argv[1:]),
                       "route": route_rows, "adapt": adapt_rows, "drives": drive_rows}, "\n".join(md))


if __name__ == "__main__":
    main()
