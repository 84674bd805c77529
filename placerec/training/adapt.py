"""Stage: adapt an embedding to a site from its unlabelled drives (``placerec adapt``).

By default it trains nothing: it learns a whitening of the embedder's descriptor (default: the
ImageNet EfficientNet-Lite0) from pairs of frames of one place, which come only from the drives'
order and odometry and from revisits across drives mined by sequence matching, and writes it as the
embedder's projection. With ``--epochs N`` it first fine-tunes the network with a metric-learning
loss on positives and negatives from the same sources (:mod:`placerec.training.tasks.adapt`), measured below
the whitening alone (docs/RESULTS.md §7). No position label is read, so a manifest of drives needs only
``path`` and, for more than one drive, ``sequence``; ``timestamp`` and odometry
(``x_odom,y_odom[,heading_odom]`` or ``dx,dy[,dheading]``) make the pairs better. The result is an
ordinary ``embed`` checkpoint: ``placerec index build REFS.csv --model adapted.pt``.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from placerec.core.errors import OptionError, PlacerecError
from placerec.core.outputs import check_checkpoint_out, check_run_name, path_inputs
from placerec.data.augment import AugmentConfig
from placerec.data.camera import resolve_geometry
from placerec.data.manifest import Manifest, read_manifest, sample_folders
from placerec.data.omni import MAX_SIZE, CameraGeometry
from placerec.inference.embed import scan_images
from placerec.models.embedder import Embedder, read_checkpoint
from placerec.models.heads import TaskNet
from placerec.models.registry import backbone_spec
from placerec.training.init import TrainSpec, init_embedder
from placerec.training.tasks.adapt import (
    LOSSES,
    AdaptTask,
    Drive,
    PairRules,
    drives_of,
    mine_revisits,
    propagate_revisits,
)
from placerec.training.tasks.labelled import LabelledData, Targets
from placerec.training.trainer import OptimConfig, RunFiles, fit, resumed_state, settings_diff

log = logging.getLogger(__name__)

MIN_WHITEN_FRAMES = 20  # fewer frames than this cannot estimate even a few directions of variation
DEFAULT_YAW = 10.0  # degrees: the heading noise of a robot driving along an aisle, plus a margin


@dataclass(frozen=True)
class AdaptSpec:
    """What to adapt.

    Attributes:
        model: backbone name. init: ``imagenet`` (default), ``random``, a weights file or a placerec
            checkpoint (its backbone: a radial-patch pretext, for instance).
        size: network input side, pixels. proj_dim: projection of the embedding (None: none).
        loss: ``ms`` (multi-similarity; measured best, docs/RESULTS.md §7) or ``triplet`` (batch-hard).
        groups, per_group: a batch is ``groups`` places x ``per_group`` frames.
        rules: which frames are positives and negatives.
        val_drives: drives held out for the validation loss (the last ones in the manifest).
        revisits: mine matches between the training drives in the initial embedding
            (:func:`placerec.training.tasks.adapt.mine_revisits`) as positives across days.
        revisit_window, revisit_ratio: its stretch (frames either side) and ratio test.
        revisit_share: share of a group's positives taken from its anchor's revisits.
        remine: mine the revisits again before every epoch, in the embedding as it is then.
        revisit_reach: extend each revisit along both drives' odometry this far, metres (0: off;
            measured best of 0, 1, 2, 4 m on the built-in drives, docs/RESULTS.md §7).
        whiten: after fine-tuning (or, with 0 epochs, instead of it), fit a whitening of this
            many dimensions on the drives' embeddings and make it the embedder's projection (0: none).
        whitening: ``pairs`` (default: learnt from frames of one place, by the drives' order and
            odometry and by the revisits across drives: :func:`placerec.training.tasks.adapt.fit_pair_whitening`;
            measured 0.7 and 1.4 points of recall@1 above PCA on two built-in sites, docs/RESULTS.md §7)
            or ``pca`` (:func:`placerec.training.tasks.adapt.fit_whitening`). whiten_reg: the pairs'
            covariance regularisation. whiten_shrink: added to each PCA component's standard deviation.
        fine_tune: train with the metric-learning loss first (``--epochs N``). Default: whitening
            alone, measured best on the built-in warehouse (docs/RESULTS.md §7: +11.0 points of
            recall@1 over off the shelf; fine-tuning +6.6, fine-tuning then whitening +9.6), and again on a
            tuning day with the regional descriptor (§13: 89.5% against 70.5% for 3 epochs then whitening).
    """

    model: str = "efficientnet_lite0"
    init: str = "imagenet"
    size: int = 64
    proj_dim: int | None = None
    loss: str = "ms"
    groups: int = 8
    per_group: int = 4
    rules: PairRules = PairRules()
    val_drives: int = 1
    revisits: bool = True
    revisit_window: int = 10
    revisit_ratio: float = 0.7
    revisit_share: float = 0.5
    remine: bool = False
    revisit_reach: float = 2.0
    whiten: int = 512
    whitening: str = "pairs"
    whiten_reg: float = 0.3
    whiten_shrink: float = 0.01
    fine_tune: bool = False


def _embed_frames(emb: Embedder, manifest: Manifest, geo: CameraGeometry, workers: int, desc: str
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Every frame's descriptor (rows: manifest rows) in ``emb`` as it is now, and which were readable."""
    from placerec.inference.embed import embed_manifest
    from placerec.inference.options import EmbedOptions
    from placerec.models.embedder import LoadedModel, state_digest

    emb.eval()
    loaded = LoadedModel(emb, "adapt", state_digest(emb.config, emb.state_dict()), None)
    return embed_manifest(loaded, manifest, geo, EmbedOptions(cache_dir=None, workers=workers, backend="torch"),
                          desc=f"embedding drives {desc}")


def _match_drives(vecs: np.ndarray, drives: list[Drive], spec: AdaptSpec) -> dict[int, list[int]]:
    """Revisits across ``drives`` in the descriptors ``vecs`` (rows: manifest rows), spread along the
    drives' odometry by ``spec.revisit_reach``."""
    found = mine_revisits(vecs, drives, spec.revisit_window, spec.revisit_ratio)
    return propagate_revisits(found, drives, spec.revisit_reach) if spec.revisit_reach > 0 else found


def _revisits(emb: Embedder, manifest: Manifest, geo: CameraGeometry, drives: list[Drive], spec: AdaptSpec,
              workers: int) -> dict[int, list[int]] | None:
    """Matches between the training drives in the initial embedding (None with fewer than 2 drives)."""
    if len(drives) < 2:
        log.info("one training drive: no revisits across drives to mine")
        return None
    vecs, _ = _embed_frames(emb, manifest, geo, workers, "to mine revisits")
    emb.train()
    found = _match_drives(vecs, drives, spec)
    n = sum(len(d.rows) for d in drives)
    log.info("revisits across drives: %d matches, %d of %d frames matched (stretches of %d frames, ratio %.2f)",
             sum(len(v) for v in found.values()) // 2, len(found), n, 2 * spec.revisit_window + 1, spec.revisit_ratio)
    return found


def adapt(frames: str | Path, out: str | Path, spec: AdaptSpec = AdaptSpec(),
          optim: OptimConfig = OptimConfig(epochs=3, lr=1e-4, batch=32, optimizer="adam"),
          augment_cfg: AugmentConfig | None = AugmentConfig(max_yaw_deg=DEFAULT_YAW), workers: int = 2,
          geometry: CameraGeometry | None = None, resume: bool = False, skip_bad: bool = False,
          overwrite: bool = False) -> Path:
    """Adapt an embedder to the drives of ``frames`` (a manifest CSV, or a folder of one drive's
    images in file order); write the best checkpoint by validation loss to ``out``, the last
    (resumable) to ``<out>.last.pt``, a log ``<out>.log.csv`` and a plot ``<out>.png``."""
    _check_spec(spec, workers)
    optim = replace(optim, batch=spec.groups * spec.per_group)
    out = check_run_name(out)
    last = out.with_suffix(".last.pt")
    manifest = read_manifest(frames, skip_bad=skip_bad)
    geo = resolve_geometry(manifest, geometry, skip_bad=skip_bad)
    check_checkpoint_out(out, [frames, *manifest.files, *sample_folders(frames), *path_inputs(spec.init)],
                         resume=resume, overwrite=overwrite, run="adapt")
    manifest = scan_images(manifest, geo, spec.size, workers, skip_bad)
    drives = drives_of(manifest)
    n_val = spec.val_drives if len(drives) > spec.val_drives else 0
    if spec.val_drives and not n_val and spec.fine_tune:
        log.warning("only %d drive(s): no drive held out for validation; the last epoch is kept", len(drives))
    train_drives, val_drives = drives[:len(drives) - n_val], drives[len(drives) - n_val:]
    odo = "odometry" if all(d.xy is not None for d in drives) else "time only (no odometry columns)"
    log.info("adapting on %d drive(s), %d frames (%d drive(s) for validation), pairs from %s", len(train_drives),
             sum(len(d.rows) for d in train_drives), len(val_drives), odo)
    meta_spec = {**asdict(spec), "rules": asdict(spec.rules)}
    resume_state = _resume(last, out, frames, meta_spec, optim, augment_cfg) if resume else None
    net = _adapt_net(spec, optim.seed)
    emb = net.embedder
    n = len(manifest)
    head: dict[str, object] = {"kind": "embed", "loss": spec.loss, "label": None, "classes": [], "adapted": True}
    targets = Targets(np.arange(n, dtype=np.int64), head, 0)
    meta = {"adapt": meta_spec, "optim": asdict(optim), "augment": asdict(augment_cfg) if augment_cfg else None,
            "train_rows": int(sum(len(d.rows) for d in train_drives)), "data": str(Path(frames).resolve()),
            "init": emb.config.init, "pairs": odo}
    data = LabelledData(manifest.files, targets, np.concatenate([d.rows for d in train_drives]),
                        np.concatenate([d.rows for d in val_drives]) if val_drives else np.zeros(0, np.int64),
                        geo, augment_cfg, str(manifest.source))
    revisits = _revisits(emb, manifest, geo, train_drives, spec, workers) if spec.revisits and spec.fine_tune else None
    remine = (lambda e: _revisits(e, manifest, geo, train_drives, spec, workers)) if spec.remine and revisits else None
    if revisits is not None:
        meta["revisits"] = {"frames_matched": len(revisits), "matches": sum(len(v) for v in revisits.values()) // 2}
    task = AdaptTask(net, data, optim, workers, meta)
    if spec.fine_tune:
        task.setup(train_drives, val_drives, spec.rules, spec.groups, spec.per_group, spec.loss, revisits,
                   spec.revisit_share, remine)
        fit(task, optim, RunFiles(best=out, last=last), resume_state)
    if spec.whiten:
        _whiten(out if spec.fine_tune else None, emb, task, manifest, geo, drives, spec, workers, out)
    return out


def _check_spec(spec: AdaptSpec, workers: int) -> None:
    """Refuse settings out of range before anything is read."""
    if spec.loss not in LOSSES:
        raise OptionError(f"unknown --loss {spec.loss!r}; known: {', '.join(LOSSES)}")
    if spec.groups < 2 or spec.per_group < 2:
        raise OptionError(f"--groups and --per-group must be >= 2, got {spec.groups} and {spec.per_group}")
    if not 32 <= spec.size <= MAX_SIZE:
        raise OptionError(f"--size must lie in [32, {MAX_SIZE}] pixels, got {spec.size}")
    if workers < 0:
        raise OptionError(f"--workers must be >= 0, got {workers}")
    if spec.val_drives < 0:
        raise OptionError(f"--val-drives must be >= 0, got {spec.val_drives}")
    if spec.whitening not in ("pairs", "pca"):
        raise OptionError(f"unknown --whitening {spec.whitening!r}; known: pairs, pca")
    if spec.whiten < 0:
        raise OptionError(f"--whiten must be >= 0, got {spec.whiten}")
    if not spec.fine_tune and not spec.whiten:
        raise OptionError("--whiten 0 with --epochs 0 adapts nothing: give --whiten DIM, --epochs N, or both")


def _resume(last: Path, out: Path, frames: str | Path, meta_spec: dict[str, Any], optim: OptimConfig,
            augment_cfg: AugmentConfig | None = None) -> dict[str, Any]:
    """The train state of the adaptation run in ``last``: same settings (the pair rules and the yaw
    augmentation each by its option's name), same drives."""
    def flat(spec: dict[str, Any], augment: dict[str, Any] | None) -> dict[str, Any]:
        rules = spec.get("rules") or {}
        return {**{k: v for k, v in spec.items() if k != "rules"}, **rules,
                "max_yaw_deg": (augment or {}).get("max_yaw_deg")}

    now = flat(meta_spec, asdict(augment_cfg) if augment_cfg else None)
    names = {k: f"--{k.replace('_', '-')}" for k in now}
    names.update(fine_tune="--epochs (0: no fine-tuning)", max_turn_deg="--max-turn", max_yaw_deg="--max-yaw")

    def changes(ck: dict[str, Any]) -> list[str]:
        meta = ck.get("meta") or {}
        return settings_diff(flat(meta.get("adapt") or {}, meta.get("augment")), now, names)

    def data(ck: dict[str, Any]) -> str | None:
        prev, here = (ck.get("meta") or {}).get("data"), str(Path(frames).resolve())
        return None if prev == here else f"{prev}, not {here}"

    return resumed_state(last, read_checkpoint, changes, data, best=out, optim=optim)


def _adapt_net(spec: AdaptSpec, seed: int) -> TaskNet:
    """The embedder to adapt, at its init, with an embedding head; batch norm that follows small batches."""
    emb = init_embedder(TrainSpec(task="embed", model=spec.model, init=spec.init, size=spec.size,
                                  proj_dim=spec.proj_dim), seed, AdaptTask.pooling)
    net = TaskNet(emb, "embed", 0, "triplet")
    net.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    for m in net.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.momentum = 0.1
    return net


def _whitening_method(spec: AdaptSpec, drives: list[Drive], task: AdaptTask) -> str:
    """``spec.whitening``, except one drive without odometry: its only pairs are neighbours in time, and
    shrinking what varies between them erases the route's own changes (sequence matching along it 7-31
    points worse; PCA: single images +5.0 to +8.3, the causal matcher +21 / -2 on the two route drives,
    docs/RESULTS.md §8): PCA there."""
    if spec.whitening == "pairs" and len(drives) == 1 and task.meta.get("pairs") != "odometry":
        log.info("whitening: one drive without odometry has no pairs of one place seen apart, only neighbours "
                 "in time; a PCA whitening instead")
        return "pca"
    return spec.whitening


def _descriptor_to_whiten(tuned: Embedder, spec: AdaptSpec) -> Embedder:
    """The embedder whose pooled, normalised descriptor the whitening is fitted on: the backbone alone (a
    fine-tuned projection, or the whitening of an earlier run written into the same file, is replaced), with
    GeM's learnt p. Whitening alone takes the descriptor an index of the backbone's name takes (issue #41's
    mid-level regions), not the last stage pooled globally, which the off-the-shelf index beat by 21 points on
    the tuning day (docs/RESULTS.md §13); after fine-tuning, the descriptor the metric learning trained."""
    cfg = replace(tuned.config, proj_dim=None, prenorm=False)
    if not spec.fine_tune and not cfg.stage and not cfg.regions:
        stage, regions = backbone_spec(cfg.backbone).descriptor
        cfg = replace(cfg, stage=stage, regions=regions)
    emb = Embedder(cfg, tuned.backbone)
    emb.pool = tuned.pool
    return emb


def _whiten(best: Path | None, init: Embedder, task: AdaptTask, manifest: Manifest, geo: CameraGeometry,
            drives: list[Drive], spec: AdaptSpec, workers: int, out: Path) -> None:
    """Replace ``out`` by the embedder (the best fine-tuned one, or ``init``) with a whitening
    projection fitted on the embeddings of every drive's frames (no labels)."""
    from placerec.models.embedder import embedder_from_checkpoint, save_checkpoint
    from placerec.training.tasks.adapt import fit_pair_whitening, fit_whitening, positive_pairs

    ck = read_checkpoint(best) if best is not None else None
    tuned = embedder_from_checkpoint(ck, str(best)) if ck is not None else init
    emb = _descriptor_to_whiten(tuned, spec)
    vecs, ok = _embed_frames(emb, manifest, geo, workers, "for the whitening")  # the drives are every row
    n = int(ok.sum())
    if n < MIN_WHITEN_FRAMES:
        raise PlacerecError(f"{manifest.source}: {n} readable frame(s) are too few to fit a whitening (at least "
                            f"{MIN_WHITEN_FRAMES}); record longer drives, or pass --whiten 0 --epochs N")
    dim = min(spec.whiten, n // 2)
    if dim < spec.whiten:
        log.warning("whitening: %d frames estimate at most %d dimensions well; using %d, not %d", n, dim, dim,
                    spec.whiten)
    method, pair_counts = _whitening_method(spec, drives, task), {}
    if method == "pairs":
        found = _match_drives(vecs, drives, spec) if len(drives) > 1 and spec.revisits else None
        within = positive_pairs(drives, spec.rules)
        across = positive_pairs([], spec.rules, found)
        pairs = np.concatenate([within, across])
        pairs = pairs[ok[pairs].all(1)]
        pair_counts = {"within_drives": int(len(within)), "across_drives": int(len(across))}
        if len(pairs) < MIN_WHITEN_FRAMES:
            log.warning("whitening: only %d pairs of frames of one place in the drives; a PCA whitening instead",
                        len(pairs))
            method = "pca"
        else:
            by = "odometry" if task.meta.get("pairs") == "odometry" else "time"
            log.info("whitening from %d pairs of frames of one place: %d within drives (by %s), %d across drives "
                     "(revisits)", len(pairs), len(within), by, len(across))
            index_of = np.full(len(manifest), -1)
            index_of[ok] = np.arange(n)
            mu, proj = fit_pair_whitening(vecs[ok], index_of[pairs], dim, spec.whiten_reg)
    if method == "pca":
        mu, proj = fit_whitening(vecs[ok], dim, spec.whiten_shrink)
    cfg = replace(emb.config, proj_dim=proj.shape[1], prenorm=True)
    white = Embedder(cfg, emb.backbone)
    white.pool = emb.pool
    linear = white.proj
    assert isinstance(linear, nn.Linear)
    with torch.no_grad():
        linear.weight.copy_(torch.from_numpy(proj.T.astype(np.float32)))
        linear.bias.copy_(torch.from_numpy((-mu @ proj).astype(np.float32)))
    meta = dict(ck["meta"]) if ck is not None else dict(task.meta)
    meta["whitening"] = {"method": method, "dim": int(proj.shape[1]), "frames": int(ok.sum()),
                         "fine_tuned": ck is not None, **pair_counts,
                         **({"reg": spec.whiten_reg} if method == "pairs" else {"shrink": spec.whiten_shrink})}
    head = dict(task.head)
    save_checkpoint(out, white, task="embed", head=head, head_state={}, geometry=geo.to_dict(), meta=meta)
    log.info("whitening: %d dimensions fitted on %d unlabelled frames, written into %s", proj.shape[1], int(ok.sum()),
             out)
