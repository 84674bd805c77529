"""ResNet18 in plain torch (He et al., "Deep Residual Learning for Image Recognition", CVPR 2016).

Parameter names match the common torchvision checkpoints (``conv1``, ``bn1``,
``layer1.0.conv1``, ``layer2.0.downsample.0``, ``fc``), so a user's ``resnet18-*.pth``
loads with strict key matching.
"""

from __future__ import annotations

import torch
from torch import nn

from placerec.models.base import Backbone


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample: nn.Module | None = None
        if stride != 1 or inplanes != planes:
            self.downsample = nn.Sequential(
                nn.Conv2d(inplanes, planes, 1, stride, bias=False), nn.BatchNorm2d(planes)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet(Backbone):
    """ResNet with BasicBlocks. ``forward_features``: ``[B, 3, H, W] -> [B, 512, H/32, W/32]`` (``layer3``:
    ``[B, 256, H/16, W/16]``)."""

    stage_names = ("stem", "layer1", "layer2", "layer3", "layer4")
    stage_widths = (64, 64, 128, 256, 512)

    def __init__(self, layers: tuple[int, int, int, int] = (2, 2, 2, 2), num_classes: int = 1000) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = self._stage(64, 64, layers[0], 1)
        self.layer2 = self._stage(64, 128, layers[1], 2)
        self.layer3 = self._stage(128, 256, layers[2], 2)
        self.layer4 = self._stage(256, 512, layers[3], 2)
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(512, num_classes)
        self.num_features = 512
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    @staticmethod
    def _stage(inplanes: int, planes: int, n: int, stride: int) -> nn.Sequential:
        return nn.Sequential(BasicBlock(inplanes, planes, stride), *[BasicBlock(planes, planes) for _ in range(n - 1)])

    def forward_stages(self, x: torch.Tensor, stages: tuple[str, ...]) -> list[torch.Tensor]:
        want = [self.stage_index(s) for s in stages]
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        out = {0: x}
        for i, layer in enumerate((self.layer1, self.layer2, self.layer3, self.layer4)[:max(want)], start=1):
            x = out[i] = layer(x)
        return [out[i] for i in want]

    def forward_head(self, x: torch.Tensor) -> torch.Tensor:
        """ImageNet classifier on features: ``[B, 512, h, w] -> [B, 1000]`` logits."""
        return self.fc(torch.flatten(self.avgpool(x), 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.forward_head(self.forward_features(x))


def resnet18() -> ResNet:
    return ResNet((2, 2, 2, 2))
