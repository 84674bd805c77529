"""How a re-ranked index should vote (issue #41; docs/RESULTS.md §11a): voted accuracy of the k = 5 candidates
of each query on the real development suite and the warehouse, weighed by their descriptor distance (inverse
L2, what ``vote`` did before 2026-12-25), by their re-ranking score (the summed cosine of mutual local matches:
what a re-ranked index's answer does since), by their rank (1/rank), and rank 1 alone, on the indexes
``descriptors.py`` built with ``/rerank`` (kept in its ``--work`` folder); "shipped" beside it is the answer the
localizer itself gives.

    python benchmarks/rerank_vote.py --suite /work/suite --work /tmp/desc_rr
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402
from descriptors import run_manifests  # noqa: E402

from placerec.data.manifest import place_labels, read_manifest  # noqa: E402
from placerec.inference.options import EmbedOptions  # noqa: E402
from placerec.inference.query import IndexLocalizer  # noqa: E402
from placerec.inference.vote import vote  # noqa: E402

SETS = ("warehouse", "nordland", "gardens", "rooms", "ietower", "warehouse1", "ietower_floors")
K = 5


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--suite", type=Path, required=True)
    ap.add_argument("--work", type=Path, required=True, help="descriptors.py's --work folder")
    ap.add_argument("--sets", default=",".join(SETS))
    ap.add_argument("--name", default="rerank_vote")
    args = ap.parse_args()
    rows, data = [], {}
    for s in args.sets.split(","):
        right = {"distance": 0, "local matches": 0, "rank": 0, "first": 0, "shipped": 0}
        n = 0
        for i, (manifest, _) in enumerate(run_manifests(args.suite / s)):
            idx = args.work / f"{s}-efficientnet_lite0-default-mb5+mb6_3x3-run{i}-rerank10" / "index"
            loc = IndexLocalizer(idx, k=K, options=EmbedOptions(workers=2))
            queries = read_manifest(manifest).split("query")
            truth = place_labels(queries.rows, queries.columns, loc.label_kind, str(manifest))
            results, ok = loc.locate(queries, K, use_cache=True)
            for res, t in zip(results, truth[ok]):
                ids, dist = res.ids[:K], res.scores[:K].astype(float)
                m = np.array([nb.get("local_matches") or 0.0 for nb in res.neighbors], float)

                def voted(weights: np.ndarray | None) -> str:  # the library's own vote (ties: the earlier rank)
                    return str(vote(ids, dist, loc.labels, loc.xy, weights=weights).label)

                votes = {"distance": voted(None), "local matches": voted(m),
                         "rank": voted(1 / np.arange(1, len(ids) + 1)), "first": str(res.labels[0]),
                         "shipped": str(res.answer.label)}
                for k_, v in votes.items():
                    right[k_] += v == str(t)
                n += 1
        acc = {k_: v / n for k_, v in right.items()}
        data[s] = {"queries": n, "voted_accuracy": acc}
        rows.append(f"| {s} | {n} | " + " | ".join(f"{100 * acc[k_]:.1f}" for k_ in right) + " |")
        print(rows[-1], flush=True)
    table = "\n".join(["| set | queries | weighed by distance | by local matches | by 1/rank | rank 1 alone | "
                       "the localizer's answer |", "|---|---|---|---|---|---|---|", *rows])
    write(args.name, {"machine": machine(), "command": " ".join(sys.argv), "results": data},
          f"Voted accuracy (%) of the first {K} re-ranked candidates of each query.\n\n" + table)


if __name__ == "__main__":
    main()
