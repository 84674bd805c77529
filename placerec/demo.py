"""``placerec demo``: the whole toolkit on the built-in warehouse, end to end.

Stages, each skipped when its output is already on disk (an interrupted demo resumes):

1. render the synthetic warehouse (11 sweeps of the 438-cell aisle, unlabelled drives);
2. pretrain a ResNet18 with the radial-patch task on the unlabelled images;
3. fine-tune it as a retrieval embedding (classifier over cells, embedding before it);
4. build indexes of the training sweeps: the fine-tuned embedder, off-the-shelf ImageNet
   EfficientNet-Lite0, and the untrained random ResNet18 as the control every trained row
   must beat (on this synthetic aisle it does not lose: docs/RESULTS.md §1);
5. evaluate each on the held-out sweeps and write ``summary.md`` with the plots.

The default run is sized for 2 CPU cores (reduced input size and epochs); ``full`` uses the
published settings (224 px, 100 epochs) and takes hours on a CPU.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from placerec.build import build_index
from placerec.embed import EmbedOptions, default_cache_dir
from placerec.evaluate import evaluate_index
from placerec.io import write_json, write_text
from placerec.models.embedder import read_checkpoint
from placerec.presets import preset
from placerec.pretext import RadialPatchTask
from placerec.pretrain import pretrain
from placerec.synth.warehouse import SceneConfig, render_dataset
from placerec.train import TrainSpec, train
from placerec.trainer import OptimConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DemoConfig:
    """Sizes of the demo run (from :data:`placerec.presets.PRESETS`: ``demo``, or ``full``)."""

    image_size: int = 128
    sweeps: int = 11
    unlabelled: int = 1000
    input_size: int = 64
    pretrain_epochs: int = 10  # 1000 images / batch 32 = 31 steps an epoch: ~310 Adam steps
    pretrain_optimizer: str = "adam"  # SGD at lr 0.01 stays at chance at this budget
    pretrain_lr: float = 1e-3
    train_epochs: int = 3
    patches: int = 4
    batch: int = 32
    step: int | None = None
    samples_per_image: int = 1

    @classmethod
    def from_preset(cls, name: str) -> DemoConfig:
        p = preset(name)
        return cls(image_size=p.image_size, unlabelled=p.unlabelled, input_size=p.input_size,
                   pretrain_epochs=p.pretrain_epochs, train_epochs=p.train_epochs, batch=p.batch, step=p.step,
                   samples_per_image=p.samples_per_image)

    @classmethod
    def full(cls) -> DemoConfig:
        return cls.from_preset("full")


def _complete(ckpt: Path, epochs: int) -> bool:
    if not ckpt.is_file():
        return False
    try:
        hist = read_checkpoint(ckpt)["meta"].get("history", [])
    except Exception:
        return False
    return len(hist) >= epochs


def run_demo(out: str | Path = "placerec-demo", full: bool = False, workers: int = 2) -> dict[str, Any]:
    """Run every stage (skipping finished ones) and return the summary rows."""
    cfg = DemoConfig.from_preset("full" if full else "demo")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    data = out / "warehouse"

    t = time.perf_counter()
    if not (data / "manifest.csv").is_file():
        log.info("[1/5] rendering the synthetic warehouse (%d sweeps x 438 cells, %d px)", cfg.sweeps, cfg.image_size)
        render_dataset(data, SceneConfig(size=cfg.image_size), sweeps=cfg.sweeps, unlabelled=cfg.unlabelled,
                       workers=workers)
    timings["render"] = time.perf_counter() - t

    t = time.perf_counter()
    pt = out / "pretext.pt"
    if not _complete(pt, cfg.pretrain_epochs):
        log.info("[2/5] radial-patch pretraining (ResNet18, %d patches, %d px, %d epochs)", cfg.patches,
                 cfg.input_size, cfg.pretrain_epochs)
        pretrain(data / "unlabelled", pt, RadialPatchTask(cfg.patches, out_size=cfg.input_size),
                 model="resnet18", optim=OptimConfig(epochs=cfg.pretrain_epochs, batch=cfg.batch,
                                                     lr=cfg.pretrain_lr, optimizer=cfg.pretrain_optimizer),
                 samples_per_image=cfg.samples_per_image, workers=workers, resume=pt.is_file())
    timings["pretrain"] = time.perf_counter() - t

    t = time.perf_counter()
    emb = out / "embedder.pt"
    if not _complete(emb.with_suffix(".last.pt"), cfg.train_epochs):
        log.info("[3/5] fine-tuning the retrieval embedding from the pretext weights (%d epochs)", cfg.train_epochs)
        train(data / "manifest.csv", emb, TrainSpec(task="embed", model="resnet18", init=str(pt), label="cell",
                                                    size=cfg.input_size, val_fraction=0.05),
              OptimConfig(epochs=cfg.train_epochs, batch=cfg.batch, step=cfg.step), workers=workers,
              resume=emb.with_suffix(".last.pt").is_file())
    timings["train"] = time.perf_counter() - t

    opts = EmbedOptions(workers=workers, cache_dir=default_cache_dir())
    methods = {
        "radial-patch pretrained ResNet18, fine-tuned": dict(model=str(emb)),
        "ImageNet EfficientNet-Lite0, off the shelf": dict(model="efficientnet_lite0", input_size=cfg.input_size),
        # the control every trained row must beat: the same ResNet18 with its random init, untrained
        "untrained ResNet18 (random weights, control)": dict(model="resnet18", weights="random",
                                                              input_size=cfg.input_size),
    }
    rows = []
    for i, (name, kw) in enumerate(methods.items()):
        idx = out / f"index_{i}"
        t = time.perf_counter()
        log.info("[4/5] index of the training sweeps: %s", name)
        build_index(data / "manifest.csv", idx, split="train", options=opts, **kw)  # type: ignore[arg-type]
        t_build = time.perf_counter() - t
        log.info("[5/5] evaluating on the held-out sweeps: %s", name)
        t = time.perf_counter()
        rep = evaluate_index(idx, data / "manifest.csv", split="test", out_dir=out / f"report_{i}", options=opts)
        rows.append({"method": name, "report": f"report_{i}", "build_s": t_build,
                     "evaluate_s": time.perf_counter() - t, **_row(rep)})
    summary = {"config": cfg.__dict__, "timings_s": timings, "results": rows}
    write_json(out / "summary.json", summary)
    write_text(out / "summary.md", summary_markdown(summary))
    return summary


def _row(rep: dict[str, Any]) -> dict[str, float]:
    r, e, lat = rep["recall"], rep["error"], rep["latency"]
    return {"recall@1": r["1"], "recall@5": r["5"], "recall@10": r["10"], "accuracy": rep["accuracy"],
            "median_m": e["median_m"], "p95_m": e["p95_m"], "within_1m": e["within_1m"],
            "latency_p50_ms": lat["total"]["p50_ms"], "queries": rep["queries"]}


def summary_table(rows: list[dict[str, Any]]) -> str:
    head = ("| method | recall@1 | recall@5 | recall@10 | voted cell accuracy | median error | p95 error | <= 1 m "
            "| query p50 |")
    lines = [head, "|" + "---|" * 9]
    for r in rows:
        lines.append(
            f"| {r['method']} | {100 * r['recall@1']:.1f}% | {100 * r['recall@5']:.1f}% | {100 * r['recall@10']:.1f}% "
            f"| {100 * r['accuracy']:.1f}% | {r['median_m']:.2f} m | {r['p95_m']:.2f} m | {100 * r['within_1m']:.1f}% "
            f"| {r['latency_p50_ms']:.1f} ms |")
    return "\n".join(lines)


def summary_markdown(summary: dict[str, Any]) -> str:
    cfg = summary["config"]
    t = summary["timings_s"]
    rows = summary["results"]
    parts = [
        "# placerec demo",
        "",
        f"Synthetic warehouse aisle, 438 cells (1 ft grid), {cfg['sweeps']} sweeps at {cfg['image_size']} px; "
        f"index = the training sweeps, queries = the {rows[0]['queries'] if rows else 0} images of the held-out "
        f"sweeps (changed boxes, lights off, other exposure). Network input {cfg['input_size']} px; "
        f"radial-patch pretraining {cfg['pretrain_epochs']} epoch(s) on {cfg['unlabelled']} unlabelled images, "
        f"fine-tuning {cfg['train_epochs']} epoch(s). Positives: same cell; 5 neighbours vote.",
        "",
        summary_table(rows),
        "",
        f"Stage times: render {t.get('render', 0):.0f} s, pretrain {t.get('pretrain', 0):.0f} s, "
        f"train {t.get('train', 0):.0f} s, index+evaluate "
        + ", ".join(f"{r['build_s'] + r['evaluate_s']:.0f} s" for r in rows) + " (0 s: already on disk).",
        "",
        "The untrained row is the control: a trained row below it learned nothing at this budget that the "
        "place task needs (and lost some of what random convolutions keep).",
        "",
        "Reduced settings for 2 CPU cores; `placerec demo --full` runs the published ones (224 px, 100 epochs).",
        "",
    ]
    for r in rows:
        parts += [f"## {r['method']}", "", f"![recall]({r['report']}/recall_at_k.png) "
                  f"![error]({r['report']}/error_histogram.png)", "",
                  f"Worst queries: ![worst]({r['report']}/worst_queries.png)", ""]
    return "\n".join(parts)
