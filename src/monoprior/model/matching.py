"""SimpleRecon's matching encoder: anti-aliased ResNet-18 stem + layer1 + conv heads, 16-D features at 1/4."""

from __future__ import annotations

import torch
from torch import nn

from .layers import BlurPool2d, ResNetBasicBlock


class MatchingEncoder(nn.Module):
    """conv7x7/2 - BN - ReLU - maxpool(2, stride 1) + BlurPool/2 - layer1 (2 ResNet BasicBlocks)
    - 1x1 conv 128 - InstanceNorm - LReLU(0.2) - 3x3 conv (replicate pad) to ``feat_dim`` - InstanceNorm.

    Input: ImageNet-normalised images (N, 3, H, W). Output: (N, feat_dim, H/4, W/4).
    ``stem_channels`` is 64 for the ResNet-18 layout (paper) and may be narrower for the CPU preset.
    """

    def __init__(self, feat_dim: int = 16, stem_channels: int = 64):
        super().__init__()
        c = stem_channels
        self.conv1 = nn.Conv2d(3, c, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(c)
        self.maxpool = nn.MaxPool2d(2, stride=1)
        self.blur = BlurPool2d(c, stride=2)
        self.layer1 = nn.Sequential(ResNetBasicBlock(c), ResNetBasicBlock(c))
        self.head = nn.Sequential(
            nn.Conv2d(c, 128, 1),
            nn.InstanceNorm2d(128),
            nn.LeakyReLU(0.2, inplace=True),
            nn.Conv2d(128, feat_dim, 3, padding=1, padding_mode="replicate"),
            nn.InstanceNorm2d(feat_dim),
        )
        self.feat_dim = feat_dim

    def forward(self, x_n3hw: torch.Tensor) -> torch.Tensor:
        x = torch.relu(self.bn1(self.conv1(x_n3hw)))
        # pad right/bottom by one so the stride-1 2x2 max pool keeps the size, then blur-subsample
        x = self.blur(self.maxpool(nn.functional.pad(x, (0, 1, 0, 1), mode="replicate")))
        return self.head(self.layer1(x))
