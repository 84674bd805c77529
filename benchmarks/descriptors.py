"""Descriptors on the real development suite and the built-in warehouse (issue #41): every variant through
the library's own path (``index build`` then ``evaluate``, exact search, the index's yaw search), on every
set that ``real_suite_data.py`` builds and on a rendered warehouse (robot revisits).

Rows: the untrained control (a random ResNet18 with the row's descriptor), today's default before #41
(ImageNet EfficientNet-Lite0, last stage, GeM pooled globally: ``--descriptor global``), and each
``--descriptor`` variant. Columns per set: recall@1/5/10 pooled over the set's runs, the binomial standard
error of recall@1, query p50 at batch 1 (2 cores, the set's first run), bytes per reference. A paired
comparison with today's default (queries right in one and wrong in the other: +/-) says whether a
difference is beyond noise (two-sided sign test on those queries).

    python benchmarks/real_suite_data.py --sources /work/.mirror --out /work/suite
    python benchmarks/descriptors.py --suite /work/suite --work /tmp/desc
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402

from placerec.core.errors import PlacerecError  # noqa: E402
from placerec.evaluation.evaluate import evaluate_index  # noqa: E402
from placerec.inference.build import build_index  # noqa: E402
from placerec.inference.options import EmbedOptions  # noqa: E402
from placerec.inference.rerank import SHORTLIST  # noqa: E402

SETS = ("nordland", "gardens", "rooms", "street", "ietower", "warehouse")
BASELINE = ("efficientnet_lite0", "global", "today's default: Lite0, last stage, GeM global")
CONTROL = "resnet18"


def render_warehouse(folder: Path) -> None:
    """The built-in warehouse: 3 reference days and 1 held-out day of robot queries at 128 px (``warehouse``:
    seed 0, the one defaults were chosen on; ``warehouseN``: seed N, for reporting)."""
    if (folder / "suite.json").is_file():
        return
    seed = folder.name[len("warehouse"):] or "0"
    subprocess.run(["placerec", "synth", "warehouse", str(folder), "--sweeps", "4", "--size", "128",
                    "--unlabelled", "0", "--sequences", "0", "--seed", seed, "--quiet"], check=True)
    (folder / "suite.json").write_text(json.dumps({
        "about": f"the built-in warehouse at 128 px, seed {seed}: 3 reference days, 1 held-out day of robot queries",
        "runs": [{"references": "train", "queries": "test", "positives": "radius:1"}]}) + "\n")


def run_manifests(folder: Path) -> list[tuple[Path, str]]:
    """One manifest per run of ``suite.json`` (``split`` ref / query), written beside the set's, with its
    positives."""
    suite = json.loads((folder / "suite.json").read_text())
    with open(folder / "manifest.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    out = []
    for i, run in enumerate(suite["runs"]):
        queries = run["queries"] if isinstance(run["queries"], list) else [run["queries"]]
        picked = [{**r, "split": "ref" if r["split"] == run["references"] else "query"} for r in rows
                  if r["split"] == run["references"] or r["split"] in queries]
        path = folder / f"run{i}.csv"
        with open(path, "w", newline="") as fh:
            w = csv.DictWriter(fh, list(picked[0]))
            w.writeheader()
            w.writerows(picked)
        out.append((path, run["positives"]))
    return out


def per_query(report_dir: Path) -> list[bool]:
    """Whether each query with a positive has one first (recall@1), in the report's order."""
    with open(report_dir / "per_query.csv", newline="") as fh:
        return [r["first_positive_rank"] == "1" for r in csv.DictReader(fh) if r["has_positive"] == "1"]


def evaluate_variant(folder: Path, work: Path, model: str, weights: str | None, descriptor: str,
                     factory: str = "Flat", rerank: int = 0) -> dict[str, Any]:
    """Recall pooled over the set's runs, per-query hits at 1, latency and bytes per reference."""
    hits: dict[str, float] = {"1": 0.0, "5": 0.0, "10": 0.0}
    right: list[bool] = []
    n = 0
    p50 = None
    bytes_per_ref = None
    opts = EmbedOptions(workers=2)
    for i, (manifest, positives) in enumerate(run_manifests(folder)):
        tag = f"{folder.name}-{model}-{weights or 'default'}-{descriptor.replace(':', '_')}-run{i}"
        tag += "" if factory == "Flat" else "-" + factory.replace(",", "_")
        tag += f"-rerank{rerank}" if rerank else ""
        idx, rep_dir = work / tag / "index", work / tag / "report"
        if not (idx / "meta.json").is_file():
            build_index(manifest, idx, model=model, weights=weights, descriptor=descriptor, split="ref", factory=factory,
                        label="section" if positives == "section" else "cell", options=opts, rerank=rerank,
                        overwrite=True)
        if not (rep_dir / "report.json").is_file():
            evaluate_index(idx, manifest, positives=positives, split="query", options=opts, k=10, out_dir=rep_dir,
                           latency_samples=20 if i == 0 else 0, overwrite=True)
        rep = json.loads((rep_dir / "report.json").read_text())
        q = int(rep["queries"]) - int(rep["queries_without_positive"])
        for k in hits:
            hits[k] += rep["recall"][k] * q
        n += q
        right += per_query(rep_dir)
        if i == 0:
            p50 = (rep.get("latency") or {}).get("total", {}).get("p50_ms")
            meta = json.loads((idx / "meta.json").read_text())
            files = ["index.faiss", "local.npy"] if rerank else ["index.faiss"]
            bytes_per_ref = sum((idx / f).stat().st_size for f in files) // int(meta["count"])
    return {"recall": {k: v / n for k, v in hits.items()}, "queries": n, "right": right, "p50_ms": p50,
            "bytes_per_ref": bytes_per_ref}


def sign_test(a: list[bool], b: list[bool]) -> tuple[int, int, float]:
    """Queries right in ``a`` only, in ``b`` only, and the two-sided sign-test p of that split."""
    plus = sum(x and not y for x, y in zip(a, b))
    minus = sum(y and not x for x, y in zip(a, b))
    m = plus + minus
    if m == 0:
        return 0, 0, 1.0
    tail = sum(math.comb(m, j) for j in range(0, min(plus, minus) + 1)) / 2 ** m
    return plus, minus, min(1.0, 2 * tail)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--suite", type=Path, required=True, help="the folder real_suite_data.py built")
    ap.add_argument("--work", type=Path, required=True, help="indexes and reports (kept: a rerun resumes)")
    ap.add_argument("--sets", default=",".join(SETS))
    ap.add_argument("--descriptors", default="mb5+mb6:3x3,mb5+mb7:3x3,mb5:3x3,mb6:3x3,mb6:2x4,last:3x3",
                    help="the Lite0 variants beside today's default, comma-separated; DESCRIPTOR@FACTORY builds "
                         "that row with a Faiss factory, ';' for its commas (mb5+mb6:3x3@PCAW256;Flat); "
                         "DESCRIPTOR/rerank re-ranks each query's first 10 by local matches (every other row: none)")
    ap.add_argument("--controls", default="layer3+layer4:3x3,global",
                    help="the untrained control rows (random ResNet18), comma-separated, /rerank as above")
    ap.add_argument("--name", default="descriptors")
    args = ap.parse_args()
    sets = args.sets.split(",")
    for s in sets:
        if s.startswith("warehouse"):
            render_warehouse(args.suite / s)
    rows: list[tuple[str, str, str | None, str, str, int]] = [(BASELINE[2], BASELINE[0], None, BASELINE[1], "Flat", 0)]
    for spec in args.descriptors.split(","):  # DESCRIPTOR[@FACTORY][/rerank] (e.g. mb5+mb6:3x3@PCAW256;Flat)
        body, _, rr = spec.partition("/")
        desc, _, factory = body.partition("@")
        rows.append((f"Lite0 {spec}", "efficientnet_lite0", None, desc, factory.replace(";", ",") or "Flat",
                     SHORTLIST if rr == "rerank" else 0))
    for spec in filter(None, args.controls.split(",")):
        desc, _, rr = spec.partition("/")
        rows.append((f"untrained control: random ResNet18, {spec}", CONTROL, "random", desc, "Flat",
                     SHORTLIST if rr == "rerank" else 0))
    results: dict[str, dict[str, Any]] = {}
    for s in sets:
        for label, model, weights, desc, factory, rerank in rows:
            try:
                r = evaluate_variant(args.suite / s, args.work, model, weights, desc, factory, rerank)
            except PlacerecError as e:  # a factory a small set cannot train (PCA256 on 10 references)
                print(f"{s:10s} {label:55s} refused: {e}", flush=True)
                continue
            results.setdefault(label, {})[s] = r
            print(f"{s:10s} {label:55s} R@1 {100 * r['recall']['1']:5.1f}  R@5 {100 * r['recall']['5']:5.1f}  "
                  f"R@10 {100 * r['recall']['10']:5.1f}  p50 {r['p50_ms'] or float('nan'):6.1f} ms", flush=True)
    base = results[BASELINE[2]]
    lines = ["| descriptor | " + " | ".join(f"{s} R@1 / R@5 / R@10" for s in sets) + " | p50 ms (warehouse) | bytes/ref |",
             "|---|" + "---|" * (len(sets) + 2)]
    for label, by_set in results.items():
        cells = []
        for s in sets:
            if s not in by_set:
                cells.append("-")
                continue
            r = by_set[s]
            rc = r["recall"]
            se = 100 * math.sqrt(max(rc["1"] * (1 - rc["1"]), 1e-9) / max(r["queries"], 1))
            cell = f"{100 * rc['1']:.1f} ± {se:.1f} / {100 * rc['5']:.1f} / {100 * rc['10']:.1f}"
            if label != BASELINE[2] and len(r["right"]) == len(base[s]["right"]):
                plus, minus, p = sign_test(r["right"], base[s]["right"])
                cell += f" (+{plus}/-{minus}, p {p:.2g})"
            cells.append(cell)
        any_set = by_set.get("warehouse") or next(iter(by_set.values()))
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {any_set['p50_ms'] or float('nan'):.1f} | "
                     f"{any_set['bytes_per_ref']} |")
    table = "\n".join(lines)
    queries = {s: base[s]["queries"] for s in sets}
    data = {"machine": machine(), "command": " ".join(sys.argv), "queries": queries,
            "results": {k: {s: {kk: vv for kk, vv in v.items() if kk != "right"} for s, v in by.items()}
                        for k, by in results.items()}}
    write(args.name, data, f"Queries per set: {queries}. recall@1 ± its binomial standard error / @5 / @10 (%); "
                           "(+a/-b, p): queries right only with this row / only with today's default, sign test.\n\n"
          + table)


if __name__ == "__main__":
    main()
