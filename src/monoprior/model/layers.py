"""Building blocks shared by the backbone, the fusion modules and the decoder."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


def conv3x3(cin: int, cout: int, stride: int = 1, bias: bool = True) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=bias)


class BasicBlock(nn.Module):
    """SimpleRecon's ``BasicBlock``: conv3x3 - LReLU(0.2) - conv3x3, + skip, LReLU(0.2); no normalisation
    (so the convolutions carry a bias). The skip is identity, or a 1x1 (strided) projection when the
    shape changes. Used by the CV encoder, the decoder and the multi-scale fusion volumes."""

    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.conv1 = conv3x3(cin, cout, stride)
        self.conv2 = conv3x3(cout, cout)
        self.act = nn.LeakyReLU(0.2, inplace=True)
        self.skip = nn.Identity() if (cin == cout and stride == 1) else nn.Conv2d(cin, cout, 1, stride=stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.conv2(self.act(self.conv1(x)))
        return self.act(out + self.skip(x))


def double_basic_block(cin: int, cout: int) -> nn.Sequential:
    """Two consecutive BasicBlocks (cin -> cout -> cout)."""
    return nn.Sequential(BasicBlock(cin, cout), BasicBlock(cout, cout))


class ResNetBasicBlock(nn.Module):
    """The ResNet-18 BasicBlock with batch norm (for the matching encoder's layer1)."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv1 = conv3x3(channels, channels, bias=False)
        self.bn1 = nn.BatchNorm2d(channels)
        self.conv2 = conv3x3(channels, channels, bias=False)
        self.bn2 = nn.BatchNorm2d(channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.bn1(self.conv1(x)), inplace=True)
        out = self.bn2(self.conv2(out))
        return F.relu(out + x, inplace=True)


class BlurPool2d(nn.Module):
    """Anti-aliased stride-2 subsampling (Zhang 2019): a fixed [1, 3, 3, 1] binomial blur, then stride."""

    def __init__(self, channels: int, stride: int = 2):
        super().__init__()
        a = torch.tensor([1.0, 3.0, 3.0, 1.0])
        k = a[:, None] * a[None, :]
        k = k / k.sum()
        self.register_buffer("kernel", k[None, None].repeat(channels, 1, 1, 1), persistent=False)
        self.stride = stride
        self.channels = channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # even kernel: pad (1, 2) so that output pixel i is centred on input pixels 2i..2i+1
        x = F.pad(x, (1, 2, 1, 2), mode="reflect")
        return F.conv2d(x, self.kernel.to(x.dtype), stride=self.stride, groups=self.channels)


def channel_matmul(W_oc: torch.Tensor, x_bcn: torch.Tensor) -> torch.Tensor:
    """``W @ x`` for each batch element: (O, C) x (B, C, N) -> (B, O, N) without copying ``x``
    (``torch.matmul`` on 2-D @ 3-D folds by transposing the big operand, a full copy on the CPU)."""
    W = W_oc.to(x_bcn.dtype)
    if x_bcn.shape[0] == 1:
        return torch.mm(W, x_bcn[0])[None]
    return torch.bmm(W[None].expand(x_bcn.shape[0], -1, -1), x_bcn)


def channel_matmul_add_(out_bon: torch.Tensor, W_oc: torch.Tensor, x_bcn: torch.Tensor) -> torch.Tensor:
    """``out += W @ x`` in place (one pass over ``out``, inside the GEMM), in ``out``'s dtype."""
    W = W_oc.to(out_bon.dtype)
    x_bcn = x_bcn.to(out_bon.dtype)
    if x_bcn.shape[0] == 1:
        out_bon[0].addmm_(W, x_bcn[0])
    else:
        out_bon.baddbmm_(W[None].expand(x_bcn.shape[0], -1, -1), x_bcn)
    return out_bon


def _bias_start(bias_o: torch.Tensor, b: int, n: int, dtype) -> torch.Tensor:
    return bias_o.to(dtype)[None, :, None].expand(b, -1, n).contiguous()


class ChannelMLP(nn.Module):
    """A per-element MLP over dim 1 of a (B, C, ...) tensor: Linear layers with LeakyReLU(0.01) between
    them and no final activation. Implemented as batched matrix products, so no permute is needed."""

    def __init__(self, channels: tuple[int, ...], zero_init_last: bool = False):
        super().__init__()
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(channels[:-1], channels[1:]))
        if zero_init_last:
            nn.init.zeros_(self.layers[-1].weight)
            nn.init.zeros_(self.layers[-1].bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lin = self.layers[0]
        b, c = x.shape[:2]
        xf = x.reshape(b, c, -1)
        h = channel_matmul_add_(_bias_start(lin.bias, b, xf.shape[-1], x.dtype), lin.weight, xf)
        return self.forward_hidden(h.reshape(b, -1, *x.shape[2:]))

    def forward_hidden(self, h: torch.Tensor) -> torch.Tensor:
        """The layers after the first, given the first layer's pre-activation output (B, C1, ...)."""
        b, c = h.shape[:2]
        rest = h.shape[2:]
        h = h.reshape(b, c, -1)
        for lin in self.layers[1:]:
            h = F.leaky_relu(h, 0.01, inplace=True)
            h = channel_matmul_add_(_bias_start(lin.bias, b, h.shape[-1], h.dtype), lin.weight, h)
        return h.reshape(b, -1, *rest)
