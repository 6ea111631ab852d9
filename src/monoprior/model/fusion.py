"""MPF's additions to SimpleRecon: pixel-wise prior fusion (docs/method.md §2) and multi-scale
fusion volumes (§3)."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from monoprior.geometry import unit_vectors

from .layers import BasicBlock, ChannelMLP, double_basic_block


def resize_prior_to_grid(depth_b1hw, normals_b3hw, confidence_b2hw, height: int, width: int):
    """Nearest-resize the prior maps to the cost-volume grid and renormalise the normals.

    Nearest (``nearest-exact``, centred) avoids mixing depths across edges. Zero normals stay zero.
    """

    def near(x):
        if x.shape[-2:] == (height, width):
            return x
        return F.interpolate(x, size=(height, width), mode="nearest-exact")

    d = near(depth_b1hw)
    n = near(normals_b3hw)
    n = unit_vectors(n, dim=1)
    c = near(confidence_b2hw)
    return d, n, c


class Confidencer(nn.Module):
    """Reliability score c in (0, 1) of the prior, per cost-volume pixel (docs/method.md §2.3).

    Input 9 channels: log prior depth (0 where invalid), prior normals (3), prior confidence (2:
    tanh(depth confidence), log kappa), RGB at 1/4 (3); with ``validity`` a 10th channel, 1 where
    the prior has a depth and 0 where it has none (without it a missing prior, log-depth 0, is the
    same input as a valid 1 m one). Conv3x3-LReLU x3, Conv1x1, sigmoid; the last bias starts at 0
    (c = 0.5 where the features vanish)."""

    def __init__(self, channels: int = 32, validity: bool = True):
        super().__init__()
        self.validity = validity
        self.net = nn.Sequential(
            nn.Conv2d(10 if validity else 9, channels, 3, padding=1),
            nn.LeakyReLU(0.2, inplace=True),
            nn.Conv2d(channels, channels, 3, padding=1),
            nn.LeakyReLU(0.2, inplace=True),
            nn.Conv2d(channels, channels, 3, padding=1),
            nn.LeakyReLU(0.2, inplace=True),
            nn.Conv2d(channels, 1, 1),
        )
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, log_depth_b1hw, normals_b3hw, confidence_b2hw, rgb_b3hw, valid_b1hw=None) -> torch.Tensor:
        maps = [log_depth_b1hw, normals_b3hw, confidence_b2hw, rgb_b3hw]
        if self.validity:
            if valid_b1hw is None:
                raise ValueError("this Confidencer takes a prior-validity map (valid_b1hw)")
            maps.append(valid_b1hw.to(log_depth_b1hw.dtype))
        return torch.sigmoid(self.net(torch.cat(maps, 1)))


class PriorFusion(nn.Module):
    """Eqs. (2)-(4): cue x_k = [s_k, Delta_k, |n . ray|, c], r_k = MLP(x_k), s'_k = s_k + r_k (or s_k + c r_k).

    The MLP's last layer is zero-initialised, so at initialisation s' = s exactly (the SimpleRecon model).
    """

    def __init__(self, mlp_channels=(4, 16, 16, 16, 1), confidencer_channels: int = 32, residual: str = "add",
                 discrepancy: str = "abs", confidencer_validity: bool = True, decisiveness: bool = False):
        super().__init__()
        self.confidencer = Confidencer(confidencer_channels, confidencer_validity)
        self.mlp = ChannelMLP(tuple(mlp_channels), zero_init_last=True)
        self.residual = residual
        self.discrepancy = discrepancy
        # ModelConfig.fusion_decisiveness: the scores' spread over the planes as a fifth cue, its first-layer
        # weight zero-initialised (a model loaded from weights without it is the model it extends)
        self.decisiveness_weight = nn.Parameter(torch.zeros(mlp_channels[1])) if decisiveness else None

    def forward(self, scores_bdhw, depths_bd, prior_depth_b1hw, prior_normals_b3hw, prior_conf_b2hw, rgb_b3hw, unit_rays_b3hw):
        """All maps at the cost-volume grid. Returns (fused scores (B, D, H, W), confidence (B, 1, H, W))."""
        b, d, h, w = scores_bdhw.shape
        valid = torch.isfinite(prior_depth_b1hw) & (prior_depth_b1hw > 0)
        safe = torch.where(valid, prior_depth_b1hw, torch.ones_like(prior_depth_b1hw))
        log_d = torch.where(valid, torch.log(safe), torch.zeros_like(safe))
        c = self.confidencer(log_d, prior_normals_b3hw, prior_conf_b2hw, rgb_b3hw, valid)  # (B, 1, H, W)
        planes = depths_bd[:, :, None, None].to(scores_bdhw.dtype)
        if self.discrepancy == "abs":
            delta = (safe - planes).abs()
        else:
            delta = (log_d - torch.log(planes)).abs()
        delta = torch.where(valid.expand_as(delta), delta, torch.full_like(delta, -1.0))  # (B, D, H, W)
        g = (prior_normals_b3hw * unit_rays_b3hw.to(prior_normals_b3hw.dtype)).sum(1, keepdim=True).abs()
        cue = torch.stack([scores_bdhw, delta, g.expand(b, d, h, w), c.expand(b, d, h, w)], 1)  # (B, 4, D, H, W)
        if self.decisiveness_weight is None:
            r = self.mlp(cue)[:, 0]
        else:
            spread = scores_bdhw.std(dim=1, keepdim=True)  # (B, 1, H, W): 0 where every plane matches alike
            first = self.mlp.layers[0]
            pre = torch.einsum("oc,bcdhw->bodhw", first.weight.to(cue.dtype), cue) + first.bias.to(cue.dtype)[:, None, None, None]
            pre = pre + self.decisiveness_weight.to(cue.dtype)[:, None, None, None] * spread[:, :, None]
            r = self.mlp.forward_hidden(pre)[:, 0]
        fused = scores_bdhw + (r if self.residual == "add" else c * r)
        return fused, c


class MultiScaleFusion(nn.Module):
    """Eqs. (5)-(7): fusion volumes at 1/4, 1/8, 1/16 with D channels each, refined coarse to fine.

    F1 = BB(S' + F_match) ; F2 = AvgPool2(F1) ; F3 = AvgPool4(F1)
    F3' = B2(F3 + E3) ; F_i' = B2(B1(Up(F_{i+1}')) + F_i + E_i), i = 2, 1 (+ = channel concat).
    Output F1' (B, D, H/4, W/4) replaces the cost volume at the CV encoder's input. With ``residual``
    the output is S' + P(F1') with P a zero-initialised 1x1 convolution, so that at initialisation
    the module passes the fused score volume through unchanged (a +F,M model starts as its +F model).
    """

    def __init__(self, num_planes: int, match_dim: int, enc_channels: tuple[int, int, int], residual: bool = True):
        super().__init__()
        d = num_planes
        self.out_proj = None
        if residual:
            self.out_proj = nn.Conv2d(d, d, 1)
            nn.init.zeros_(self.out_proj.weight)
            nn.init.zeros_(self.out_proj.bias)
        self.init_block = BasicBlock(d + match_dim, d)
        self.b2 = nn.ModuleList(
            [
                double_basic_block(d + d + enc_channels[0], d),  # scale 1 (1/4)
                double_basic_block(d + d + enc_channels[1], d),  # scale 2 (1/8)
                double_basic_block(d + enc_channels[2], d),  # scale 3 (1/16), Eq. 7
            ]
        )
        self.b1 = nn.ModuleList([BasicBlock(d, d), BasicBlock(d, d)])  # applied to Up(F3'), Up(F2')

    def forward(self, fused_bdhw, match_feats_bchw, enc_feats):
        """``enc_feats``: image-encoder maps at 1/4, 1/8, 1/16 (E1, E2, E3)."""
        f1 = self.init_block(torch.cat([fused_bdhw, match_feats_bchw.to(fused_bdhw.dtype)], 1))
        f2 = F.avg_pool2d(f1, 2)
        f3 = F.avg_pool2d(f1, 4)
        out = self.b2[2](torch.cat([f3, enc_feats[2]], 1))
        for i, fi in ((1, f2), (0, f1)):
            up = F.interpolate(out, size=fi.shape[-2:], mode="bilinear", align_corners=False)
            out = self.b2[i](torch.cat([self.b1[i](up), fi, enc_feats[i]], 1))
        if self.out_proj is not None:
            return fused_bdhw + self.out_proj(out)
        return out
