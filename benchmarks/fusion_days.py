"""A late fusion's subsets, day by day: is the shortfall the weights' fitting or the days? (issue #44)

    python benchmarks/fusion_days.py /tmp/bsens3/camera_match_uwb_mmwave_lidar_scan_late_fusion.pt \
        /tmp/bsens3/wh/manifest.csv

For a late-fusion model file (``benchmarks/sensors.py`` writes them) and the data set it was fitted on, every
subset of its members is weighed on the ``split=tune`` rows as ``train`` does (one weight per sensor, the fused
posterior's negative log-likelihood, :func:`placerec.sensors.training.fit_weights`'s objective) and scored on
each tuning day and each test day (``split=test``; a day is a row's first folder). One more row per subset
with the camera tries a weight that depends on each member's own certainty on the row (``w = exp(a + b *
max log p)``, fitted the same way): an experiment, not what the library does. Members' outputs are computed
once (the camera's views come from the embedding cache where ``sensors.py`` left them).
Writes benchmarks/results/fusion_days.{json,md}.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402

from placerec.data.manifest import place_labels  # noqa: E402
from placerec.sensors.training import SensorModel, member_log_probs, read_rows, weights_minimising_nll  # noqa: E402


def member_outputs(model: SensorModel, man_path: Path, split: str) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
    """``[N, S, C]`` members' log-posteriors (0 where a row lacks the sensor), ``[N]`` place ids and days."""
    rows = read_rows(man_path, tuple(model.members)).split(split)
    data = model.read(rows)
    index = {c: i for i, c in enumerate(model.head["classes"])}
    y = np.array([index.get(c, -1) for c in place_labels(rows.rows, rows.columns, model.spec.label,
                                                         str(rows.source))])
    lp = member_log_probs(model, data)
    days = np.array([str(r.get("path", "")).split("/")[0] for r in rows.rows])
    keep = y >= 0
    return torch.from_numpy(lp[keep]), torch.from_numpy(y[keep]), days[keep]


def fit(parts: torch.Tensor, y: torch.Tensor, gated: bool) -> tuple[Any, torch.Tensor]:
    """The fused logits of a subset as a function of its members' log-posteriors, and its weights, fitted on
    ``parts``: as ``train`` does (:func:`weights_minimising_nll`), or gated by each member's certainty."""
    if not gated:
        w = weights_minimising_nll(parts, y)
        return lambda p: (p * w[None, :, None]).sum(1), w
    a = torch.zeros(parts.shape[1], dtype=torch.float64, requires_grad=True)
    b = torch.zeros(parts.shape[1], dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([a, b], lr=0.5, max_iter=300, line_search_fn="strong_wolfe")

    def fused(p: torch.Tensor) -> torch.Tensor:
        return (p * (a[None] + b[None] * p.max(2).values).exp()[:, :, None]).sum(1)

    def nll() -> torch.Tensor:
        opt.zero_grad()
        loss = F.cross_entropy(fused(parts), y)
        loss.backward()
        return loss

    opt.step(nll)
    return fused, a.detach().exp()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model", type=Path, help="a late-fusion sensor model file")
    ap.add_argument("manifest", type=Path, help="its data set's manifest.csv (with split=tune and split=test rows)")
    args = ap.parse_args()
    t0 = time.time()
    model = SensorModel(args.model)
    names = list(model.members)
    tune, test = member_outputs(model, args.manifest, "tune"), member_outputs(model, args.manifest, "test")
    tune_days, test_days = sorted(set(tune[2])), sorted(set(test[2]))
    rows: list[dict[str, Any]] = []
    for n in range(1, len(names) + 1):
        for idx in itertools.combinations(range(len(names)), n):
            for gated in (False, True) if 0 in idx and n > 1 else (False,):
                fused, w = fit(tune[0][:, list(idx)], tune[1], gated)

                def acc(part: tuple[Any, Any, Any], day: str | None = None) -> float:
                    m = np.ones(len(part[2]), bool) if day is None else part[2] == day
                    return float((fused(part[0][m][:, list(idx)]).argmax(1) == part[1][m]).double().mean())

                rows.append({"members": "+".join(names[i] for i in idx), "gated": gated,
                             "weights": None if gated else [round(float(v), 3) for v in w],
                             "tune": acc(tune), "tune_days": {d: acc(tune, d) for d in tune_days},
                             "test": acc(test), "test_days": {d: acc(test, d) for d in test_days}})
                print(rows[-1], flush=True)

    def pc(v: float) -> str:
        return f"{100 * v:.1f}%"

    lines = ["| members | weights | tuning days: all (" + ", ".join(tune_days) + ") | test days: all ("
             + ", ".join(test_days) + ") |", "|---|---|---|---|"]
    for r in rows:
        wt = "own certainty (experiment)" if r["gated"] else ", ".join(f"{v:g}" for v in r["weights"])
        lines.append(f"| {r['members']} | {wt} | {pc(r['tune'])} (" + ", ".join(pc(v) for v in r["tune_days"].values())
                     + f") | {pc(r['test'])} (" + ", ".join(pc(v) for v in r["test_days"].values()) + ") |")
    res: dict[str, Any] = {"machine": machine(), "command": "python benchmarks/fusion_days.py " + " ".join(sys.argv[1:]),
           "members": names, "rows": rows, "tune_rows": len(tune[1]), "test_rows": len(test[1]),
           "elapsed_s": time.time() - t0}
    write("fusion_days", res, "\n".join(lines) + f"\n\nEach subset's weights fitted on the {len(tune[1])} tuning rows "
          f"(one weight per sensor, the fused NLL; 'own certainty': w = exp(a + b max log p) per member and row), "
          f"accuracy of the held-out cell on {len(test[1])} test rows. Total {res['elapsed_s'] / 60:.1f} min.")


if __name__ == "__main__":
    main()
