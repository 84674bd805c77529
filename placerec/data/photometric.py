"""The photometric side of preprocessing: how a network input's brightness and contrast are set
before the network sees it (``index build --photometric``, recorded in the embedder's config and
so in every index and checkpoint, and applied to every image embedded with it, references and
queries alike).

A spec is zero or more tone steps, then at most one normalisation, joined by ``+``:

- tone steps, on the uint8 image:
  ``clahe`` (contrast-limited adaptive histogram equalisation of the luminance, 8x8 tiles, clip 2),
  ``gamma`` (exposure normalisation: the gamma that takes the mean luminance to mid-grey);
- normalisation, to the float input:
  ``model`` (the backbone's own mean and std: the default, what its weights were trained with),
  ``imagenet`` (ImageNet's mean and std: for EfficientNet-Lite0, whose own are 0.5/0.5, about twice
  the contrast), ``standardise`` (each image's own channels to zero mean and unit std: exposure,
  contrast and white balance removed).

For example ``model`` (the default), ``imagenet``, ``clahe``, ``gamma+standardise``.
Statistics are taken over the scene only: pixels that are pure black in every channel (the mask
outside an image circle) are left out and stay at the normalised value of black (``model``,
``imagenet``) or at zero (``standardise``).
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

from placerec.core.errors import OptionError

TONES = ("clahe", "gamma")
NORMS = ("model", "imagenet", "standardise")
# The default, and what an embedder's config means without the field (checkpoints and indexes of before).
# Chosen by measurement (docs/RESULTS.md §8): ``standardise`` won single-image recall on the hard split (+6.7
# points, +18 with dimmed queries) but lost tracking on the same days' drives (the filter with odometry 80.8
# against 93.2% within 1 m) and on the route case (91.0 against 96.7% causal, 45.7 against 52.3% single
# image on one of its two drives); degraded real images were level. No treatment won everywhere, so every
# stage keeps the weights' own normalisation and ``evaluate --compare photometric=...`` measures a site.
DEFAULT = "model"
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
GAMMA_RANGE = (1 / 3, 3.0)  # exposure normalisation never bends the curve further than this


@functools.lru_cache(maxsize=64)
def parse(spec: str) -> tuple[tuple[str, ...], str]:
    """``"clahe+imagenet"`` -> ``(("clahe",), "imagenet")``; the normalisation defaults to ``model``.

    Raises:
        OptionError: an unknown step, a step twice, a tone after the normalisation, or two normalisations.
    """
    parts = [p.strip().lower() for p in str(spec).split("+")] if str(spec).strip() else [DEFAULT]
    tones: list[str] = []
    norm = ""
    for p in parts:
        if p in TONES and not norm and p not in tones:
            tones.append(p)
        elif p in NORMS and not norm:
            norm = p
        else:
            raise OptionError(
                f"--photometric {spec!r}: expected tone steps ({', '.join(TONES)}) then one normalisation "
                f"({', '.join(NORMS)}), joined by '+', e.g. clahe+imagenet or standardise")
    return tuple(tones), norm or DEFAULT


def canonical(spec: str) -> str:
    """The spec as recorded: ``"CLAHE+model"`` -> ``"clahe"``; ``"imagenet"`` stays."""
    tones, norm = parse(spec)
    return "+".join(tones + ((norm,) if norm != DEFAULT or not tones else ()))


@functools.lru_cache(maxsize=1)
def _clahe() -> cv2.CLAHE:
    return cv2.createCLAHE(clipLimit=2.0, tileGridSize=(8, 8))


def _scene(image: np.ndarray) -> np.ndarray:
    """Boolean ``[H, W]``: the pixels that are not pure black (black is the mask outside a circle)."""
    m = image.max(axis=2) > 0
    return m if m.sum() >= 16 else np.ones(image.shape[:2], dtype=bool)


def tone(image: np.ndarray, steps: tuple[str, ...], scene: np.ndarray) -> np.ndarray:
    """Apply the tone ``steps`` to a BGR uint8 image; pixels outside ``scene`` stay black."""
    out = image
    for step in steps:
        if step == "clahe":
            lab = cv2.cvtColor(out, cv2.COLOR_BGR2LAB)
            lab[:, :, 0] = _clahe().apply(np.ascontiguousarray(lab[:, :, 0]))
            out = cv2.cvtColor(lab, cv2.COLOR_LAB2BGR)
        else:  # gamma: the mean luminance of the scene to mid-grey
            grey = cv2.cvtColor(out, cv2.COLOR_BGR2GRAY)[scene]
            mean = float(np.clip(grey.mean() / 255.0, 1e-3, 1 - 1e-3)) if grey.size else 0.5
            g = float(np.clip(np.log(0.5) / np.log(mean), *GAMMA_RANGE))
            lut = np.clip(255.0 * (np.arange(256) / 255.0) ** g + 0.5, 0, 255).astype(np.uint8)
            out = cv2.LUT(out, lut)
        out = np.where(scene[:, :, None], out, 0).astype(np.uint8)
    return out


def apply(image: np.ndarray, spec: str, mean: tuple[float, ...], std: tuple[float, ...]) -> np.ndarray:
    """BGR uint8 ``[H, W, 3]`` -> RGB float32 ``[3, H, W]``: the tone steps of ``spec``, then its
    normalisation (``mean``/``std``: the model's own, 0..1 scale, used by ``model``)."""
    tones, norm = parse(spec)
    scene = _scene(image) if tones or norm == "standardise" else None
    if tones:
        assert scene is not None
        image = tone(image, tones, scene)
    rgb = image[:, :, ::-1].astype(np.float32) * (1.0 / 255.0)
    if norm == "standardise":
        assert scene is not None
        px = rgb[scene]
        m = px.mean(0)
        s = np.maximum(px.std(0), 1.0 / 255.0)
        rgb = (rgb - m) / s
        rgb[~scene] = 0.0
    else:
        mu, sd = (mean, std) if norm == "model" else (IMAGENET_MEAN, IMAGENET_STD)
        rgb -= np.asarray(mu, dtype=np.float32)
        rgb /= np.asarray(sd, dtype=np.float32)
    return np.ascontiguousarray(rgb.transpose(2, 0, 1), dtype=np.float32)
