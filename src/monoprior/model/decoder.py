"""SimpleRecon's cost-volume encoder and U-Net++ style depth decoder (log depth at four scales)."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from .layers import BasicBlock, double_basic_block


class CVEncoder(nn.Module):
    """Level i: BasicBlock(in -> out_i, stride 1 at i = 0 else 2), concat the image feature of the same
    resolution (1/4 ... 1/32), then two BasicBlocks. Returns four maps at 1/4 ... 1/32."""

    def __init__(self, in_channels: int, enc_channels: tuple[int, int, int, int], out_channels=(64, 128, 256, 384)):
        super().__init__()
        self.down = nn.ModuleList()
        self.merge = nn.ModuleList()
        cin = in_channels
        for i, cout in enumerate(out_channels):
            self.down.append(BasicBlock(cin, cout, stride=1 if i == 0 else 2))
            self.merge.append(double_basic_block(cout + enc_channels[i], cout))
            cin = cout

    def forward(self, volume_bdhw, enc_feats):
        outs = []
        x = volume_bdhw
        for i in range(len(self.down)):
            x = self.down[i](x)
            x = self.merge[i](torch.cat([x, enc_feats[i]], 1))
            outs.append(x)
        return outs


class DepthDecoderPP(nn.Module):
    """U-Net++ over five inputs: the image feature at 1/2 and the CV encoder's four maps (1/4 ... 1/32).

    Node X[i][j] (level i, column j >= 1) = BasicBlock(concat(X[i][0..j-1], Up(X[i+1][j-1])) -> dec_i),
    with bilinear x2 upsampling. Heads (conv3x3 -> 1 channel, no activation) on X[i][4-i] give log depth
    at scale i = 0..3 (1/2, 1/4, 1/8, 1/16 of the input).
    """

    def __init__(self, in_channels: tuple[int, int, int, int, int], dec_channels=(64, 64, 128, 256)):
        super().__init__()
        self.in_channels = in_channels
        self.dec = dec_channels
        n = len(in_channels)  # 5 levels
        self.nodes = nn.ModuleDict()
        ch = {(i, 0): in_channels[i] for i in range(n)}
        for j in range(1, n):
            for i in range(0, n - j):
                cin = sum(ch[(i, k)] for k in range(j)) + ch[(i + 1, j - 1)]
                self.nodes[f"{i}_{j}"] = BasicBlock(cin, dec_channels[i])
                ch[(i, j)] = dec_channels[i]
        self.heads = nn.ModuleList(nn.Conv2d(dec_channels[i], 1, 3, padding=1) for i in range(n - 1))

    def forward(self, feats):
        n = len(feats)
        x = {(i, 0): feats[i] for i in range(n)}
        for j in range(1, n):
            for i in range(0, n - j):
                below = x[(i + 1, j - 1)]
                up = F.interpolate(below, size=x[(i, 0)].shape[-2:], mode="bilinear", align_corners=False)
                x[(i, j)] = self.nodes[f"{i}_{j}"](torch.cat([x[(i, k)] for k in range(j)] + [up], 1))
        return [self.heads[i](x[(i, n - 1 - i)]) for i in range(n - 1)]
