"""Named budgets, in one table: what ``placerec demo`` runs, and the published settings.

``cpu`` is the default of ``train``/``pretrain`` and sized for 2 CPU cores; ``demo`` is the
demo's (shorter fine-tuning, so the whole pipeline takes minutes); ``full`` is the warehouse
thesis's (224 px, 100 epochs, x0.1 every 20, 2 pretext samples per image; hours to days on a
CPU). ``placerec train --preset full`` / ``placerec demo --full`` read the same row.
"""

from __future__ import annotations

from dataclasses import dataclass

from placerec.core.errors import OptionError


@dataclass(frozen=True)
class Preset:
    """One budget.

    Attributes:
        input_size: network input side, pixels (pretext and target task alike).
        train_epochs, pretrain_epochs: epochs of fine-tuning and of the pretext.
        step: epochs between x0.1 learning-rate decays (None: constant).
        batch: images per step of fine-tuning.
        samples_per_image: pretext samples drawn per unlabelled image per epoch.
        image_size: side of the rendered synthetic images (demo).
        unlabelled: unlabelled images rendered for the pretext (demo).
        patches: radial patches of the pretext (absolute labels, turned within a quarter slot): 3 where
            the budget is a CPU's (the pretext leaves chance on every seed within ~310 steps, 4 did not
            on one seed in three: RESULTS §2e), the thesis's best 4 in ``full``.
    """

    input_size: int
    train_epochs: int
    pretrain_epochs: int
    step: int | None
    batch: int
    samples_per_image: int
    image_size: int
    unlabelled: int
    patches: int = 3


PRESETS: dict[str, Preset] = {
    "cpu": Preset(input_size=64, train_epochs=10, pretrain_epochs=10, step=None, batch=16, samples_per_image=1,
                  image_size=128, unlabelled=1000),
    "demo": Preset(input_size=64, train_epochs=3, pretrain_epochs=10, step=None, batch=32, samples_per_image=1,
                   image_size=128, unlabelled=800),  # 800: the demo within 10 minutes on 2 cores (RESULTS §0)
    "full": Preset(input_size=224, train_epochs=100, pretrain_epochs=100, step=20, batch=16, samples_per_image=2,
                   image_size=256, unlabelled=2000, patches=4),
}


def preset(name: str) -> Preset:
    if name not in PRESETS:
        raise OptionError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
    return PRESETS[name]
