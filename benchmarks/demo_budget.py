"""At which budget does the demo reach its goal rows? (issue #11, docs/RESULTS.md §1)

Runs ``placerec demo`` (the library's :func:`placerec.apps.demo.run_demo`) once per budget on one rendered
warehouse, each in its own folder with its own empty embedding cache (so no budget reuses another's
work), and reports the wall time of everything after rendering beside the two goals:

- the radial-patch ResNet18 row beats the random-init row on recall@1 and on voted cell accuracy
  (and, reported beside them, on the classifier's own cell accuracy);
- the ImageNet + radial-patch EfficientNet-Lite0 row beats the off-the-shelf ImageNet row on both.

One seed per budget (the demo's): a win here is one draw; docs/RESULTS.md §2e has the 3-seed spread.

    python benchmarks/demo_budget.py --budget 10,3 --budget 5,2
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402

from placerec.apps.demo import DemoConfig, run_demo  # noqa: E402

ROWS = {"ss": "radial-patch pretrained", "random": "random-init", "imagenet_rp": "ImageNet + radial-patch",
        "imagenet": "off the shelf"}


def _pick(results: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    out = {}
    for key, marker in ROWS.items():
        hits = [r for r in results if marker in r["method"]]
        if len(hits) != 1:
            raise SystemExit(f"demo summary: expected one row containing {marker!r}, got {len(hits)}")
        out[key] = hits[0]
    return out


def _beats(a: dict[str, Any], b: dict[str, Any]) -> bool:
    return a["recall@1"] > b["recall@1"] and a["accuracy"] > b["accuracy"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("benchmarks/out/demo_budget"))
    ap.add_argument("--budget", action="append", default=[],
                    help="PRETRAIN_EPOCHS,TRAIN_EPOCHS (default: 10,3 = the demo's, and 5,2)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--name", default="demo_budget")
    args = ap.parse_args()
    budgets = [tuple(int(v) for v in b.split(",")) for b in args.budget or ["10,3", "5,2"]]
    args.out.mkdir(parents=True, exist_ok=True)
    shared: Path | None = None  # the first budget renders the warehouse; the others link to it
    runs = []
    for p_epochs, t_epochs in budgets:
        cfg = replace(DemoConfig(), pretrain_epochs=p_epochs, train_epochs=t_epochs)
        run_dir = args.out / f"pretrain{p_epochs}_train{t_epochs}"
        cache = args.out / f"cache_{p_epochs}_{t_epochs}"
        shutil.rmtree(cache, ignore_errors=True)  # every budget embeds from scratch: honest stage times
        os.environ["PLACEREC_CACHE"] = str(cache)
        run_dir.mkdir(parents=True, exist_ok=True)
        if shared is not None and not (run_dir / "warehouse").exists():
            (run_dir / "warehouse").symlink_to(shared.resolve(), target_is_directory=True)
        t = time.perf_counter()
        summary = run_demo(run_dir, workers=args.workers, cfg=cfg)
        wall = time.perf_counter() - t
        shared = shared or run_dir / "warehouse"
        rows = _pick(summary["results"])
        render = summary["timings_s"].get("render", 0.0)
        runs.append({"pretrain_epochs": p_epochs, "train_epochs": t_epochs, "wall_s": wall, "render_s": render,
                     "timings_s": summary["timings_s"],
                     "rows": {k: {m: r.get(m) for m in ("method", "classifier_accuracy", "recall@1", "accuracy",
                                                        "build_s", "evaluate_s")} for k, r in rows.items()},
                     "ss_beats_random": _beats(rows["ss"], rows["random"]),
                     "imagenet_rp_beats_imagenet": _beats(rows["imagenet_rp"], rows["imagenet"])})
        print(f"budget {p_epochs},{t_epochs}: {wall:.0f} s", flush=True)

    def cell(r: dict[str, Any]) -> str:
        clf = "-" if r.get("classifier_accuracy") is None else f"{100 * r['classifier_accuracy']:.1f}"
        return f"{clf} / {100 * r['recall@1']:.1f} / {100 * r['accuracy']:.1f}"

    lines = ["| pretext epochs | fine-tune epochs | wall (render excluded) | radial-patch R18 | random R18 | "
             "ss beats random | ImageNet + RP Lite0 | off-the-shelf Lite0 | IN+RP beats off-the-shelf |",
             "|" + "---|" * 9]
    for r in runs:
        w = r["rows"]
        lines.append(f"| {r['pretrain_epochs']} | {r['train_epochs']} | {(r['wall_s'] - r['render_s']) / 60:.1f} min "
                     f"| {cell(w['ss'])} | {cell(w['random'])} | {'yes' if r['ss_beats_random'] else 'no'} "
                     f"| {cell(w['imagenet_rp'])} | {cell(w['imagenet'])} "
                     f"| {'yes' if r['imagenet_rp_beats_imagenet'] else 'no'} |")
    table = "\n".join(lines) + (
        "\n\nCells: classifier cell accuracy / recall@1 / voted cell accuracy (%) on the held-out sweeps, one seed "
        "(off the shelf: no classifier). Wall: every stage after "
        "rendering (pretexts, fine-tunings, adapt, six index builds and evaluations, tracking, sensors), each "
        "budget with an empty embedding cache; the rendering is shared.")
    write(args.name, {"machine": machine(), "command": "python " + " ".join(sys.argv), "runs": runs}, table)


if __name__ == "__main__":
    main()
