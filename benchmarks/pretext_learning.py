"""Does the radial-patch pretext learn at a CPU budget? Learning curves on held-out images.

For each (patches N, input size, backbone, init) the pretext network trains on samples drawn
fresh every step from unlabelled synthetic warehouse images (the default "aisle" drives),
and every ``--eval-every`` steps its informative-slot accuracy and loss are measured on a
fixed set of samples from *held-out* images never used in training. Chance: 1/(N-1) (relative
labels, slots 1..N-1). ResNet18 has no bundled ImageNet weights (it needs a user file), so
resnet18 + imagenet is skipped.

    OMP_NUM_THREADS=1 python benchmarks/pretext_learning.py [--patches 3 4 6] [--sizes 64 96]
        [--models resnet18 efficientnet_lite0] [--inits random imagenet] [--steps 300]

Writes benchmarks/results/pretext_learning.{json,md} (``--name`` to write elsewhere).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import machine, write  # noqa: E402

from placerec.data.omni import crop_circle, normalise  # noqa: E402
from placerec.models.embedder import build_embedder  # noqa: E402
from placerec.models.heads import PretextNet  # noqa: E402
from placerec.synth.scene import SceneConfig
from placerec.synth.warehouse import WarehouseScene, unlabelled_poses
from placerec.training.pretext import RadialPatchTask, largest_rotation, pretext_loss, slot_accuracy  # noqa: E402


def render_images(n: int, size: int, seed: int = 0, drives: str = "aisle") -> list[np.ndarray]:
    """``n`` unlabelled warehouse frames cropped to the image circle, ``[size, size, 3]`` BGR."""
    cfg = SceneConfig(size=max(128, size), seed=seed, drives=drives)
    sc = WarehouseScene(cfg)
    out = []
    for p in unlabelled_poses(cfg, n):
        img = sc.render(float(p["x"]), float(p["y"]), float(p["heading"]), int(p["_sweep"]),  # type: ignore[arg-type]
                        np.random.default_rng(p["_seed"]))  # type: ignore[arg-type]
        out.append(crop_circle(img, sc.geometry, size))
    return out


def batch_of(task: RadialPatchTask, crops: list[np.ndarray], idx: np.ndarray, rng: np.random.Generator,
             mean: tuple[float, ...], std: tuple[float, ...]) -> tuple[torch.Tensor, torch.Tensor]:
    smp = [task.sample_cropped(crops[i], rng) for i in idx]
    x = torch.from_numpy(np.stack([normalise(s.image, mean, std) for s in smp]))
    return x.contiguous(memory_format=torch.channels_last), torch.from_numpy(np.stack([s.labels for s in smp]))


def learning_curve(train: list[np.ndarray], held: list[np.ndarray], n: int, size: int, model: str, init: str,
                   steps: int, batch: int, lr: float, optimizer: str = "adam", eval_every: int = 50,
                   seed: int = 0, max_rotation_deg: float = 180.0, labels: str = "relative") -> dict[str, Any]:
    """Train on fresh samples of ``train``; evaluate on one fixed sample per ``held`` image.
    ``labels="absolute"`` needs ``max_rotation_deg <= 90 / n`` (a quarter slot); a negative
    ``max_rotation_deg`` means exactly that bound."""
    if max_rotation_deg < 0:
        max_rotation_deg = largest_rotation(n, labels)
    task = RadialPatchTask(n, out_size=size, max_rotation_deg=max_rotation_deg, labels=labels)
    torch.manual_seed(seed)
    emb = build_embedder(model, init, pooling="avg", input_size=size, seed=seed)
    net = PretextNet(emb, n).to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    mean, std = emb.config.mean, emb.config.std
    params = list(net.parameters())
    opt = (torch.optim.Adam(params, lr=lr, weight_decay=1e-4) if optimizer == "adam"
           else torch.optim.SGD(params, lr=lr, momentum=0.9, weight_decay=1e-4))
    hx, hy = batch_of(task, held, np.arange(len(held)), np.random.default_rng([seed, 99]), mean, std)
    first = task.first_informative_slot

    def evaluate() -> tuple[float, float]:
        net.eval()
        with torch.inference_mode():
            logits = torch.cat([net(hx[i:i + 64]) for i in range(0, len(hx), 64)]).float()
        net.train()
        return slot_accuracy(logits, hy, first), float(pretext_loss(logits, hy, "ce", first))

    rng = np.random.default_rng([seed, 1])
    curve = []
    acc, loss = evaluate()
    curve.append({"step": 0, "seconds": 0.0, "held_acc": acc, "held_loss": loss, "train_loss": float("nan")})
    train_s, run_loss = 0.0, []
    net.train()
    for it in range(1, steps + 1):
        t0 = time.perf_counter()
        x, y = batch_of(task, train, rng.integers(0, len(train), batch), rng, mean, std)
        lo = pretext_loss(net(x).float(), y, "ce", first)
        opt.zero_grad(set_to_none=True)
        lo.backward()
        opt.step()
        train_s += time.perf_counter() - t0
        run_loss.append(float(lo.detach()))
        if it % eval_every == 0 or it == steps:
            acc, loss = evaluate()
            curve.append({"step": it, "seconds": train_s, "held_acc": acc, "held_loss": loss,
                          "train_loss": float(np.mean(run_loss))})
            run_loss = []
            print(f"  {model} {init} N={n} {size}px step {it}: held acc {acc:.3f} loss {loss:.3f} "
                  f"({train_s:.0f} s)", flush=True)
    n_held = len(held) * (n - first)
    p0 = task.chance
    sd = math.sqrt(p0 * (1 - p0) / n_held)  # binomial std of the held-out accuracy at chance
    # samples of one image share a network answer, so slots are not independent: a conservative
    # margin of 3 std computed on images, not slots
    sd_img = math.sqrt(p0 * (1 - p0) / len(held))
    best = max(c["held_acc"] for c in curve)
    left = next((c for c in curve if c["held_acc"] > p0 + 3 * sd_img), None)
    return {"patches": n, "size": size, "model": model, "init": init, "labels": labels,
            "max_rotation_deg": max_rotation_deg, "steps": steps, "batch": batch, "lr": lr,
            "optimizer": optimizer, "chance": p0, "held_images": len(held), "held_slots": n_held,
            "sd_slots": sd, "sd_images": sd_img, "final_acc": curve[-1]["held_acc"],
            "final_loss": curve[-1]["held_loss"], "best_acc": best,
            "left_chance_step": left["step"] if left else None, "left_chance_s": left["seconds"] if left else None,
            "seconds": train_s, "curve": curve}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--patches", type=int, nargs="+", default=[3, 4, 6])
    ap.add_argument("--sizes", type=int, nargs="+", default=[64, 96])
    ap.add_argument("--models", nargs="+", default=["resnet18", "efficientnet_lite0"])
    ap.add_argument("--inits", nargs="+", default=["random", "imagenet"])
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--optimizer", default="adam", choices=["adam", "sgd"])
    ap.add_argument("--eval-every", type=int, default=25)
    ap.add_argument("--train-images", type=int, default=1000)
    ap.add_argument("--held-images", type=int, default=200)
    ap.add_argument("--labels", default="relative", choices=["relative", "absolute"])
    ap.add_argument("--max-rotation", type=float, default=None,
                    help="degrees (default: 180 for relative labels, a quarter slot 90/N for absolute)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--name", default="pretext_learning")
    args = ap.parse_args()
    if args.max_rotation is None:
        args.max_rotation = 180.0 if args.labels == "relative" else -1.0  # -1: a quarter slot for each N
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(1)
    res: dict[str, Any] = {"machine": machine(), "command": "python benchmarks/pretext_learning.py "
                           + " ".join(sys.argv[1:]), "args": vars(args), "runs": [], "skipped": []}
    t_all = time.perf_counter()
    for size in args.sizes:
        t = time.perf_counter()
        imgs = render_images(args.train_images + args.held_images, size, args.seed)
        print(f"rendered {len(imgs)} images at {size} px in {time.perf_counter() - t:.0f} s", flush=True)
        train, held = imgs[:args.train_images], imgs[args.train_images:]
        for model in args.models:
            for init in args.inits:
                if model == "resnet18" and init == "imagenet":
                    res["skipped"].append({"model": model, "init": init, "size": size,
                                           "why": "no bundled ImageNet weights for resnet18 (needs a user file)"})
                    continue
                for n in args.patches:
                    res["runs"].append(learning_curve(train, held, n, size, model, init, args.steps, args.batch,
                                                      args.lr, args.optimizer, args.eval_every, args.seed,
                                                      args.max_rotation, args.labels))
    res["total_seconds"] = time.perf_counter() - t_all
    rows = ["| N | size | model | init | labels (rotation) | chance | held acc at step 0 | final held acc (loss) | best | "
            "first step > chance + 3 sd (train s) | train s |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["runs"]:
        left = (f"{r['left_chance_step']} ({r['left_chance_s']:.0f} s)" if r["left_chance_step"] is not None
                else "never")
        rows.append(f"| {r['patches']} | {r['size']} | {r['model']} | {r['init']} | "
                    f"{r.get('labels', 'relative')} (±{r.get('max_rotation_deg', 180):.4g}°) | {r['chance']:.3f} | "
                    f"{r['curve'][0]['held_acc']:.3f} | {r['final_acc']:.3f} ({r['final_loss']:.3f}) | "
                    f"{r['best_acc']:.3f} | {left} | {r['seconds']:.0f} |")
    a = args
    note = (f"\n\nFresh samples every step from {a.train_images} unlabelled images (aisle drives), "
            f"{a.optimizer} lr {a.lr}, batch {a.batch}, {a.steps} steps, {a.threads} thread(s). Held-out: "
            f"{a.held_images} other images, one fixed sample each; accuracy over the informative slots (relative "
            "labels: 1..N-1, chance 1/(N-1); absolute: every slot, chance 1/N). 3 sd is the binomial std of an "
            "accuracy over the held-out *images* at chance (conservative: slots of one image are not "
            "independent).")
    if res["skipped"]:
        note += " Skipped: resnet18 + imagenet (no bundled weights; needs a user file)."
    note += f" Total wall time {res['total_seconds'] / 60:.1f} min (rendering included)."
    write(args.name, res, "\n".join(rows) + note)
    _plot(res["runs"], Path(__file__).parent / "results" / f"{args.name}.png")


def _plot(runs: list[dict[str, Any]], path: Path) -> None:
    """One column per (model, init): held-out accuracy (top) and loss (bottom) against training
    seconds, a colour per patch count, solid 64 px / dashed larger; chance dotted."""
    from placerec.core.figures import plt, save_figure

    panels = sorted({(r["model"], r["init"]) for r in runs})
    counts = sorted({r["patches"] for r in runs})
    sizes = sorted({r["size"] for r in runs})
    colours = {n: f"C{i}" for i, n in enumerate(counts)}
    styles = {sz: ("-", "--", ":", "-.")[i % 4] for i, sz in enumerate(sizes)}
    fig, axes = plt.subplots(2, len(panels), figsize=(4.2 * len(panels), 6.5), squeeze=False, sharex="col")
    for col, (model, init) in enumerate(panels):
        acc, loss = axes[0][col], axes[1][col]
        for r in (r for r in runs if (r["model"], r["init"]) == (model, init)):
            c, colour = r["curve"], colours[r["patches"]]
            t = [p["seconds"] for p in c]
            acc.plot(t, [p["held_acc"] for p in c], styles[r["size"]], color=colour, marker=".",
                     label=f"N={r['patches']} {r['size']} px")
            loss.plot(t, [p["held_loss"] for p in c], styles[r["size"]], color=colour, marker=".")
            acc.axhline(r["chance"], color=colour, linestyle=":", linewidth=0.8)
        acc.set_title(f"{model}, {init} init", fontsize=9)
        acc.legend(fontsize=7)
        loss.set_xlabel("training seconds (2-core CPU)")
    axes[0][0].set_ylabel("held-out slot accuracy (dotted: chance)")
    axes[1][0].set_ylabel("held-out loss")
    fig.suptitle(f"radial-patch pretext on held-out images ({runs[0].get('labels', 'relative')} labels)", fontsize=10)
    save_figure(fig, path)


if __name__ == "__main__":
    main()
