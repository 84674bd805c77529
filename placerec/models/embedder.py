"""Embedders: backbone + global pooling + optional projection + L2 normalisation.

A placerec checkpoint is a dict that rebuilds its model from the file alone::

    {"format": "placerec.checkpoint", "version": 1, "task": "embed" | "pretext" | ...,
     "embedder": EmbedderConfig fields, "embedder_state": state dict,
     "head": {...} or None, "head_state": state dict or None, "geometry": dict or None,
     "meta": {...}}

Every task (pretext, classify, regress, embed) stores the embedder the same way, so any
checkpoint can fill an index or initialise another training run.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from placerec.core.errors import OptionError, PlacerecError
from placerec.data.photometric import DEFAULT as photometric_default
from placerec.data.photometric import canonical as canonical_photometric
from placerec.models.base import Backbone
from placerec.models.pooling import POOLINGS, canonical_regions, parse_regions, pool_regions
from placerec.models.registry import BACKBONES, backbone_spec, create_backbone, load_strict

CHECKPOINT_FORMAT = "placerec.checkpoint"
CHECKPOINT_VERSION = 1


@dataclass(frozen=True)
class EmbedderConfig:
    """Everything needed to rebuild an embedder and feed it.

    Attributes:
        backbone: registry name (``resnet18``, ``efficientnet_lite0``).
        init: where the weights came from (``random``, ``imagenet``, a file, a checkpoint).
        pooling: ``gem`` or ``avg``: how each region of the feature map is pooled.
        stage: which backbone stage(s) the descriptor reads, ``+`` between several (``""``: the last; e.g.
            ``mb5+mb6`` of EfficientNet-Lite0, ``layer3+layer4`` of ResNet18: mid-level features keep more
            of the scene's layout and survive changes of light and season better, Suenderhauf et al. IROS
            2015; the deeper stage keeps what survives a change of viewpoint).
        regions: ``""`` (global pooling) or ``"RxC"``: pooled over a grid of R x C regions, each
            L2-normalised, side by side (:class:`~placerec.models.pooling.RegionPool`).
        proj_dim: output dimension of a linear projection, or None for the backbone's width.
        input_size: side of the square network input, pixels.
        mean, std: RGB input normalisation on the 0..1 scale.
        (``input_size``, ``mean``, ``std`` default to the backbone's registry ``BackboneSpec``.)
        seed: seed of the random initialisation.
        prenorm: L2-normalise the pooled features before the projection (a whitening projection
            fitted by ``placerec adapt``).
        photometric: the brightness and contrast treatment of its input
            (:mod:`placerec.data.photometric`; ``model``: ``mean``/``std`` alone).
    """

    backbone: str = "resnet18"
    init: str = "random"
    pooling: str = "gem"
    proj_dim: int | None = None
    input_size: int = 0
    mean: tuple[float, ...] = ()
    std: tuple[float, ...] = ()
    seed: int = 0
    prenorm: bool = False
    photometric: str = photometric_default
    stage: str = ""
    regions: str = ""

    def __post_init__(self) -> None:
        """Unset (0 / empty) ``input_size``, ``mean``, ``std``: the backbone's registry spec decides."""
        object.__setattr__(self, "photometric", canonical_photometric(self.photometric))
        object.__setattr__(self, "regions", canonical_regions(self.regions))
        names = backbone_spec(self.backbone).stage_names
        parts = [names[-1] if s in ("", "last") else s for s in self.stage.split("+")] if self.stage else [names[-1]]
        bad = [s for s in parts if s not in names]
        if bad or len(set(parts)) < len(parts):
            what = f"no stage {bad[0]!r}" if bad else "a stage named twice"
            raise OptionError(f"bad stage {self.stage!r} of {self.backbone}: {what}; name each once, '+' between "
                              f"them, from its stages (input first): {', '.join(names)}")
        parts.sort(key=names.index)  # one spelling for each set of stages; the last alone is the default ""
        object.__setattr__(self, "stage", "" if parts == [names[-1]] else "+".join(parts))
        if not (self.input_size and self.mean and self.std):
            spec = backbone_spec(self.backbone)
            object.__setattr__(self, "input_size", self.input_size or spec.input_size)
            object.__setattr__(self, "mean", tuple(self.mean or spec.mean))
            object.__setattr__(self, "std", tuple(self.std or spec.std))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EmbedderConfig:
        d = dict(d)
        for k in ("mean", "std"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**{k: v for k, v in d.items() if k in cls.__dataclass_fields__})


class Embedder(nn.Module):
    """``[B, 3, S, S]`` normalised images -> ``[B, D]`` L2-normalised descriptors."""

    def __init__(self, config: EmbedderConfig, backbone: Backbone | None = None) -> None:
        super().__init__()
        if config.pooling not in POOLINGS:
            raise OptionError(f"unknown pooling {config.pooling!r}; known: {', '.join(POOLINGS)}")
        self.config = config
        self.backbone: Backbone = backbone if backbone is not None else create_backbone(config.backbone, "random",
                                                                               config.seed)
        self.pool = POOLINGS[config.pooling]()
        self.grid = parse_regions(config.regions)
        self.stages = tuple(config.stage.split("+"))
        width = sum(int(self.backbone.width(s)) for s in self.stages) * self.grid[0] * self.grid[1]
        if config.proj_dim:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(config.seed + 1)
                self.proj: nn.Module = nn.Linear(width, config.proj_dim)
        else:
            self.proj = nn.Identity()
        self.dim = int(config.proj_dim or width)
        self.feature_dim = width

    def pooled(self, x: torch.Tensor) -> torch.Tensor:
        """Pooled backbone features before projection: ``[B, 3, S, S] -> [B, C]`` (C: the stages' channels
        times the regions; several stages side by side, every region of each normalised, so each counts alike)."""
        return self.pool_maps(self.backbone.forward_stages(x, self.stages))

    def forward_with(self, x: torch.Tensor, stage: str) -> tuple[torch.Tensor, torch.Tensor]:
        """The descriptors of ``x`` and the feature map of one more ``stage``, from one pass of the backbone."""
        want = tuple(sorted(set(self.stages) | {stage}, key=self.backbone.stage_index))
        maps = dict(zip(want, self.backbone.forward_stages(x, want)))
        return self.finish(self.pool_maps([maps[s] for s in self.stages])), maps[stage]

    def pool_maps(self, maps: list[torch.Tensor]) -> torch.Tensor:
        """:meth:`pooled` of the descriptor stages' feature maps."""
        if len(maps) == 1:
            return pool_regions(self.pool, maps[0], *self.grid)
        return torch.cat([F.normalize(pool_regions(self.pool, m, *self.grid), dim=1) if self.grid == (1, 1)
                          else pool_regions(self.pool, m, *self.grid) for m in maps], dim=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.finish(self.pooled(x))

    def finish(self, p: torch.Tensor) -> torch.Tensor:
        """Pooled features -> the L2-normalised descriptor (the optional projection between)."""
        if self.config.prenorm:
            p = F.normalize(p.float(), dim=1)
        return F.normalize(self.proj(p).float(), dim=1)


def state_digest(config: EmbedderConfig, state: dict[str, torch.Tensor]) -> str:
    """sha256 of the config and every tensor of the state dict (names, shapes and values)."""
    h = hashlib.sha256()
    cfg = asdict(config)
    cfg.pop("init", None)  # provenance, not behaviour
    if not cfg.get("prenorm"):
        cfg.pop("prenorm", None)  # added later: digests of earlier embedders stay as they were
    if cfg.get("photometric") == photometric_default:
        cfg.pop("photometric", None)  # likewise
    for later in ("stage", "regions"):  # added with issue #41: the last stage, pooled globally, as before
        if not cfg.get(later):
            cfg.pop(later, None)
    h.update(json.dumps(cfg, sort_keys=True).encode())
    for k in sorted(state):
        t = state[k].detach().cpu().contiguous()
        h.update(k.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


@dataclass
class LoadedModel:
    """An embedder with its identity.

    Attributes:
        embedder: the module, in eval mode.
        source: what rebuilds it: a registry name or an absolute checkpoint path (stored as
            ``spec`` in an index's meta.json, format version 1).
        digest: :func:`state_digest` of its weights.
        checkpoint: the full checkpoint dict when loaded from a file, else None.
    """

    embedder: Embedder
    source: str
    digest: str
    checkpoint: dict[str, Any] | None = field(default=None, repr=False)

    @property
    def config(self) -> EmbedderConfig:
        return self.embedder.config


def build_embedder(
    name: str,
    weights: str | None = None,
    pooling: str = "gem",
    proj_dim: int | None = None,
    input_size: int | None = None,
    seed: int = 0,
    photometric: str = photometric_default,
    stage: str = "",
    regions: str = "",
) -> Embedder:
    """A fresh embedder from the registry.

    Args:
        weights: ``random``, ``imagenet`` or a state-dict file; default ``imagenet`` where
            the weights are bundled (EfficientNet-Lite0), else ``random``.
        photometric: its input's brightness and contrast treatment (:mod:`placerec.data.photometric`).
        stage, regions: the descriptor (:class:`EmbedderConfig`; default the last stage, pooled globally: what
            training fine-tunes). :func:`load_model` gives a name the backbone's retrieval default.
    """
    spec = backbone_spec(name)
    if weights is None:
        weights = "imagenet" if spec.imagenet() is not None else "random"
    backbone = create_backbone(name, weights, seed)
    init = weights if weights in ("random", "imagenet") else f"file:{Path(weights).resolve()}"
    cfg = EmbedderConfig(backbone=name, init=init, pooling=pooling, proj_dim=proj_dim,
                         input_size=input_size or 0, seed=seed, photometric=photometric,
                         stage=stage, regions=regions)
    return Embedder(cfg, backbone)


def save_checkpoint(path: str | Path, embedder: Embedder, task: str = "embed", head: dict[str, Any] | None = None,
                    head_state: dict[str, torch.Tensor] | None = None, geometry: dict[str, Any] | None = None,
                    meta: dict[str, Any] | None = None, extra: dict[str, Any] | None = None) -> Path:
    """Write a self-describing checkpoint atomically."""
    from placerec.core.io import save_torch

    state = {k: v.detach().cpu() for k, v in embedder.state_dict().items()}
    ckpt: dict[str, Any] = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "task": task,
        "embedder": asdict(embedder.config),
        "embedder_state": state,
        "digest": state_digest(embedder.config, state),
        "head": head,
        "head_state": head_state,
        "geometry": geometry,
        "meta": meta or {},
    }
    if extra:
        ckpt.update(extra)
    return save_torch(path, ckpt)


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load and check a placerec checkpoint dict (no model built)."""
    from placerec.core.io import load_torch

    ckpt = load_torch(path, CHECKPOINT_FORMAT, "checkpoint",
                      f"; check the path or pass a model name ({', '.join(sorted(BACKBONES))})",
                      "rewrite it with placerec train/pretrain",
                      " (one written by placerec train or pretrain); a plain weights file goes to --weights of "
                      "index build or --init of train")
    if int(ckpt.get("version", 0)) > CHECKPOINT_VERSION:
        raise PlacerecError(f"{path}: checkpoint version {ckpt['version']} is newer than this placerec "
                            f"({CHECKPOINT_VERSION}); upgrade placerec")
    return ckpt


def embedder_from_checkpoint(ckpt: dict[str, Any], source: str) -> Embedder:
    cfg = replace(EmbedderConfig.from_dict(ckpt["embedder"]))
    emb = Embedder(cfg)
    load_strict(emb, ckpt["embedder_state"], source)
    return emb


def parse_descriptor(backbone: str, spec: str | None) -> tuple[str, str]:
    """``--descriptor`` -> ``(stage, regions)`` of :class:`EmbedderConfig`: ``STAGE[+STAGE...]:REGIONS``, stage
    names (``last``: the backbone's last; in any order) and ``global`` or ``RxC``; or ``global`` alone, which is
    ``last:global``, the descriptor of placerec before issue #41. None: the backbone's retrieval default
    (``BackboneSpec.descriptor``)."""
    spec_ = backbone_spec(backbone)
    if spec is None:
        return spec_.descriptor
    text = spec.strip().lower()
    stage, sep, regions = text.partition(":")
    if text == "global":
        stage, sep, regions = "last", ":", "global"
    how = (f"use STAGE[+STAGE]:REGIONS, STAGE last or one of {', '.join(spec_.stage_names)} of {backbone}, "
           f"REGIONS global or RxC (e.g. {':'.join(spec_.descriptor)}), or global alone")
    if not sep or not stage or not regions or "" in stage.split("+"):
        raise OptionError(f"bad --descriptor {spec!r}: {how}")
    try:
        canonical_regions(regions)
    except OptionError:
        raise OptionError(f"bad --descriptor {spec!r} (regions {regions!r}: R and C 1..8): {how}") from None
    try:
        cfg = EmbedderConfig(backbone=backbone, stage=stage, regions=regions)
    except OptionError as e:
        why = str(e).split(": ", 1)[-1].split(";")[0]
        raise OptionError(f"bad --descriptor {spec!r} ({why}): {how}") from None
    return cfg.stage, cfg.regions


def describe_descriptor(config: EmbedderConfig) -> str:
    """``STAGE:REGIONS`` of an embedder, as ``--descriptor`` takes it (``last:global``: the pre-#41 one)."""
    return descriptor_text(asdict(config))


def descriptor_text(config: dict[str, Any]) -> str:
    """:func:`describe_descriptor` of a recorded embedder config (meta.json, a features header)."""
    return f"{config.get('stage') or 'last'}:{config.get('regions') or 'global'}"


def load_model(model: str, weights: str | None = None, pooling: str = "gem", proj_dim: int | None = None,
               input_size: int | None = None, seed: int = 0, photometric: str | None = None,
               descriptor: str | None = None) -> LoadedModel:
    """An embedder from a registry name or a checkpoint file, in eval mode, with its digest.
    ``photometric``: for a name, its input treatment (default ``model``); a checkpoint keeps its own
    (another is refused: its weights learnt from inputs treated that way). ``descriptor``: for a name,
    ``STAGE[:REGIONS]`` (:func:`parse_descriptor`; None: the backbone's retrieval default); a checkpoint
    keeps the descriptor it was trained with (another is refused)."""
    if model in BACKBONES:
        stage, regions = parse_descriptor(model, descriptor)
        emb = build_embedder(model, weights, pooling=pooling, proj_dim=proj_dim, input_size=input_size, seed=seed,
                             photometric=photometric or photometric_default, stage=stage, regions=regions)
        ckpt = None
        rebuild = model
    else:
        path = Path(model)
        if not path.exists() and not path.suffix and "/" not in model:
            raise OptionError(f"unknown model {model!r}; known models: {', '.join(sorted(BACKBONES))}, "
                                "or the path of a placerec checkpoint")
        ckpt = read_checkpoint(path)
        emb = embedder_from_checkpoint(ckpt, str(path))
        if input_size is not None and input_size != emb.config.input_size:
            raise OptionError(f"--size {input_size}: {path} is a checkpoint trained at {emb.config.input_size} px, "
                              "the size it embeds at; drop --size (or train at that size)")
        if photometric is not None and canonical_photometric(photometric) != emb.config.photometric:
            raise OptionError(f"--photometric {photometric}: {path} is a checkpoint trained on "
                              f"{emb.config.photometric!r} inputs, which it keeps; drop --photometric")
        if descriptor is not None:
            stage, regions = parse_descriptor(emb.config.backbone, descriptor)
            if (stage, regions) != (emb.config.stage, emb.config.regions):
                raise OptionError(f"--descriptor {descriptor}: {path} is a checkpoint trained with the descriptor "
                                  f"{describe_descriptor(emb.config)}, which it keeps; drop --descriptor")
        rebuild = str(path.resolve())
    emb.eval()
    digest = state_digest(emb.config, emb.state_dict())
    return LoadedModel(emb, rebuild, digest, ckpt)


def model_record(model: LoadedModel) -> dict[str, Any]:
    """What an index stores to rebuild and verify its embedder."""
    return {"spec": model.source, "digest": model.digest, "config": asdict(model.config)}


def load_recorded_model(record: dict[str, Any], source: str) -> LoadedModel:
    """Rebuild the embedder an index recorded and check it is bit-identical (digest)."""
    cfg = EmbedderConfig.from_dict(record["config"])
    rebuild = record["spec"]
    if rebuild in BACKBONES:
        init = cfg.init
        weights = init[len("file:"):] if init.startswith("file:") else init
        model = load_model(rebuild, weights=weights, pooling=cfg.pooling, proj_dim=cfg.proj_dim,
                           input_size=cfg.input_size, seed=cfg.seed, photometric=cfg.photometric,
                           descriptor=describe_descriptor(cfg))
    else:
        model = load_model(rebuild)
    if model.digest != record["digest"]:
        what = rebuild
        if rebuild in BACKBONES and cfg.init.startswith("file:"):
            what = f"{rebuild} with weights {cfg.init[len('file:'):]}"
        raise PlacerecError(
            f"{source}: the embedder at {what} (digest {model.digest[:12]}) is not the one that built "
            f"this index (digest {record['digest'][:12]}): the file changed; rebuild the index or restore it"
        )
    return model
