"""What a model starts from: :class:`TrainSpec` (the task, backbone, init, label and input size of a
run) and :func:`init_embedder` (random, ImageNet, a weights file, or the backbone of a placerec
checkpoint such as a radial-patch pretext, optionally only its first stages)."""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path

from placerec.core.errors import OptionError, PlacerecError
from placerec.models.embedder import Embedder, build_embedder, embedder_from_checkpoint, read_checkpoint
from placerec.models.registry import load_strict, stage_prefixes

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainSpec:
    """What to train.

    Attributes:
        task: ``classify``, ``regress`` or ``embed``.
        model: backbone name.
        init: ``random``, ``imagenet``, a state-dict file or a placerec checkpoint (backbone only).
        label: ``cell``, ``section`` or ``grid:SIZE``.
        size: network input side, pixels.
        embed_loss: ``ce`` or ``triplet`` (task ``embed``).
        proj_dim: embedding projection (task ``embed``), None for the backbone's width.
        val_fraction: share of training rows held out when the manifest has no ``val`` split.
        init_stages: take only the first K backbone stages from ``init`` (a checkpoint or weights
            file) and leave the later ones at their random init; None: all. Self-supervised
            features are most transferable in early layers (docs/RESULTS.md §2d).
    """

    task: str = "classify"
    model: str = "resnet18"
    init: str = "random"
    label: str = "cell"
    size: int = 64  # PRESETS["cpu"].input_size
    embed_loss: str = "ce"
    proj_dim: int | None = None
    val_fraction: float = 0.1
    init_stages: int | None = None


def init_embedder(spec: TrainSpec, seed: int, pooling: str) -> Embedder:
    """The embedder at its initialisation; a placerec checkpoint gives backbone weights only."""
    proj = spec.proj_dim if spec.task == "embed" else None
    init = spec.init
    if spec.init_stages is None and (init in ("random", "imagenet") or not _is_placerec_checkpoint(init)):
        return build_embedder(spec.model, init, pooling=pooling, proj_dim=proj, input_size=spec.size, seed=seed)
    if init == "random":
        raise OptionError("--init-stages needs an --init to take the stages from (imagenet, a file or a checkpoint)")
    if init != "imagenet" and _is_placerec_checkpoint(init):
        ck = read_checkpoint(init)
        src = embedder_from_checkpoint(ck, init)
        if ck.get("task") == "pretext":
            from placerec.training.pretext import checkpoint_at_chance

            why = checkpoint_at_chance(ck.get("meta") or {})
            if why:
                log.warning("--init %s: %s", init, why)
        if src.config.backbone != spec.model:
            raise PlacerecError(f"--init {init}: its backbone is {src.config.backbone}, not {spec.model}; "
                                f"pass --model {src.config.backbone} or another checkpoint")
        state, tag = src.backbone.state_dict(), f"{ck.get('task', 'checkpoint')}:{Path(init).resolve()}"
    else:
        src_emb = build_embedder(spec.model, init, pooling=pooling, input_size=spec.size, seed=seed)
        state, tag = src_emb.backbone.state_dict(), src_emb.config.init
    emb = build_embedder(spec.model, "random", pooling=pooling, proj_dim=proj, input_size=spec.size, seed=seed)
    if spec.init_stages is not None:
        keep = stage_prefixes(spec.model, spec.init_stages)
        state = {k: (v if k.startswith(keep) else emb.backbone.state_dict()[k]) for k, v in state.items()}
        tag = f"{tag}#stages1-{spec.init_stages}"
    load_strict(emb.backbone, state, f"--init {init}")
    emb.config = replace(emb.config, init=tag)
    return emb


PRETEXT_STAGES = {"resnet18": 1}  # what a pretext's backbone gives a run that does not say (issue #43)


def with_pretext_stages(spec: TrainSpec) -> TrainSpec:
    """``spec`` with ``init_stages`` set where ``init`` is a radial-patch pretext checkpoint and none was given:
    ResNet18's stem alone, the only transfer depth that beat a random init on robot revisits (2 seeds of 3;
    +4.4 points of cell accuracy, on all 3) where the stem to layer2 lost on every seed and the whole backbone
    lost already frozen (docs/RESULTS.md §0, the ablation). ``--init-stages 5`` takes it whole."""
    if spec.init_stages is not None or spec.model not in PRETEXT_STAGES or spec.init in ("random", "imagenet"):
        return spec
    ck = _placerec_checkpoint(spec.init)
    if ck is None or ck.get("task") != "pretext":
        return spec
    k = PRETEXT_STAGES[spec.model]
    log.info("--init %s: a pretext; taking its first %d backbone stage(s) (--init-stages %d, the default for a "
             "pretext; --init-stages 5 takes it whole)", spec.init, k, k)
    return replace(spec, init_stages=k)


def _is_placerec_checkpoint(path: str) -> bool:
    return _placerec_checkpoint(path) is not None


def _placerec_checkpoint(path: str) -> dict | None:
    """The file ``path`` loaded, where it is a placerec checkpoint; None for a plain weights file."""
    from placerec.core.io import load_torch

    p = Path(path)
    if p.is_dir():
        raise PlacerecError(f"--init {path}: is a folder; name a weights file or a placerec checkpoint in it")
    if not p.is_file():
        raise PlacerecError(f"--init {path}: not random, imagenet or an existing file; check the path")
    try:
        obj = load_torch(p, None, "weights file or checkpoint", unreadable="name a state-dict file (torch.save("
                         "model.state_dict())) or a placerec checkpoint")
    except PlacerecError as e:
        raise PlacerecError(f"--init {e}") from None
    return obj if isinstance(obj, dict) and obj.get("format") == "placerec.checkpoint" else None
