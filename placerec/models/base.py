"""The interface every backbone implements."""

from __future__ import annotations

import torch
from torch import nn

from placerec.core.errors import OptionError


class Backbone(nn.Module):
    """A CNN trunk: ``forward_features`` ``[B, 3, H, W] -> [B, C, h, w]``, the output of its last stage or of
    the one named (``forward_stages``: of several, in one pass); ``forward_head`` applies its ImageNet
    classifier to the last stage's features.

    Attributes:
        num_features: channels of the last stage's output.
        stage_names: its stages, input first (the ``--init-stages`` numbering: stage K is ``stage_names[K-1]``).
        stage_widths: channels of each stage's output, in the same order.
    """

    num_features: int
    stage_names: tuple[str, ...] = ()
    stage_widths: tuple[int, ...] = ()

    def forward_stages(self, x: torch.Tensor, stages: tuple[str, ...]) -> list[torch.Tensor]:
        """The outputs of ``stages`` (names of :attr:`stage_names`, ``""``: the last), in that order, from one
        pass that stops after the deepest of them."""
        raise NotImplementedError

    def forward_features(self, x: torch.Tensor, stage: str = "") -> torch.Tensor:
        return self.forward_stages(x, (stage,))[0]

    def forward_head(self, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def stage_index(self, stage: str) -> int:
        """Position of ``stage`` in :attr:`stage_names` ("": the last)."""
        if not stage:
            return len(self.stage_names) - 1
        if stage not in self.stage_names:
            raise OptionError(f"unknown stage {stage!r} of {type(self).__name__}; its stages: "
                              f"{', '.join(self.stage_names)}")
        return self.stage_names.index(stage)

    def width(self, stage: str = "") -> int:
        """Channels of the output of ``stage`` ("": the last)."""
        return int(self.stage_widths[self.stage_index(stage)])
