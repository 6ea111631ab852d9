"""Plane-sweep hints for the network, in the style of DoubleTake (Sayed et al. 2024): the
training-free plane sweep's kept matches (:mod:`.geometric`: depth where the views decide, with its
peak-ratio confidence) enter the network's cost volume as an extra cue, so the network's metric scale
and structure can follow the poses' geometry wherever the frame matched.

Batch keys (optional; docs/interfaces.md): ``hint_depth_b1hw`` (metres, 0 where there is no hint) and
``hint_confidence_b1hw`` (in [0, 1], 0 where there is no hint), at any resolution (the sweep's is half
the input). :func:`sweep_hints` makes them from the plane sweep's outputs.

:class:`HintEncoder` turns them into a residual on the score volume: at the cost-volume grid the
hint becomes a per-plane bump ``c * exp(-((log d_k - log h) / sigma)^2 / 2)`` (``sigma`` the
log-plane spacing, ``c`` the confidence times the share of the cell that has a hint), which with
``c`` and the hint's validity goes through two 3x3 convolutions and a zero-initialised 1x1
projection. The residual is gated by the hint's validity dilated by the convolutions' reach, so a
frame with no hint (``"missing everywhere"``, or a batch without the keys) gives exactly the volume
of the same network without the encoder; and at initialisation the model is the one it extends.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from .layers import conv3x3

HINT_KEYS = ("hint_depth_b1hw", "hint_confidence_b1hw")


def sweep_hints(sweep_outputs: dict) -> dict:
    """The hint keys from :class:`~monoprior.model.geometric.GeometricDepthModel` outputs: its
    refined matches where they were kept (``match_mask_b1hw``), with their confidence; 0 elsewhere."""
    keep = (sweep_outputs["match_mask_b1hw"] > 0) & (sweep_outputs["matched_depth_b1hw"] > 0)
    zero = torch.zeros_like(sweep_outputs["matched_depth_b1hw"])
    return {
        "hint_depth_b1hw": torch.where(keep, sweep_outputs["matched_depth_b1hw"], zero),
        "hint_confidence_b1hw": torch.where(keep, sweep_outputs["confidence_b1hw"].clamp(0.0, 1.0), zero),
    }


def hint_to_grid(hint_depth_b1hw: torch.Tensor, hint_confidence_b1hw: torch.Tensor, height: int, width: int):
    """``(log_depth_b1hw, weight_b1hw, valid_b1hw)`` on a ``height x width`` grid: per cell the mean
    log depth of its hinted pixels, the mean of confidence x validity over the cell (so a cell
    half-covered by hints weighs half), and whether any pixel of the cell has a hint."""
    valid = (hint_depth_b1hw > 0) & torch.isfinite(hint_depth_b1hw)
    vf = valid.to(hint_depth_b1hw.dtype)
    logd = torch.where(valid, torch.log(hint_depth_b1hw.clamp(min=1e-6)), torch.zeros_like(hint_depth_b1hw))
    conf = torch.where(valid, hint_confidence_b1hw.clamp(0.0, 1.0), torch.zeros_like(hint_confidence_b1hw))
    if hint_depth_b1hw.shape[-2:] != (height, width):
        cover = F.interpolate(vf, size=(height, width), mode="area")
        logd = F.interpolate(logd * vf, size=(height, width), mode="area") / cover.clamp(min=1e-6)
        conf = F.interpolate(conf, size=(height, width), mode="area")
        vf = cover
    has = vf > 0
    return torch.where(has, logd, torch.zeros_like(logd)), conf, has


class HintEncoder(nn.Module):
    """``HintEncoder(num_planes, channels)``; ``forward(volume_bdhw, depths_bd, hint_depth_b1hw,
    hint_confidence_b1hw) -> volume_bdhw`` (module docstring)."""

    reach = 2  # pixels of the grid that the two 3x3 convolutions see on each side

    def __init__(self, num_planes: int, channels: int = 16):
        super().__init__()
        self.net = nn.Sequential(conv3x3(num_planes + 2, channels), nn.LeakyReLU(0.2, inplace=True),
                                 conv3x3(channels, channels), nn.LeakyReLU(0.2, inplace=True))
        self.out = nn.Conv2d(channels, num_planes, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    @staticmethod
    def hint_volume(depths_bd: torch.Tensor, log_hint_b1hw: torch.Tensor, weight_b1hw: torch.Tensor) -> torch.Tensor:
        """The per-plane bump of the hint (B, D, h, w); zero where the weight is 0."""
        log_planes = torch.log(depths_bd)[:, :, None, None].to(log_hint_b1hw.dtype)
        sigma = (log_planes[:, 1:] - log_planes[:, :-1]).abs().mean(1, keepdim=True).clamp(min=1e-6)
        return weight_b1hw * torch.exp(-0.5 * ((log_planes - log_hint_b1hw) / sigma) ** 2)

    def forward(self, volume_bdhw, depths_bd, hint_depth_b1hw, hint_confidence_b1hw):
        h, w = volume_bdhw.shape[-2:]
        log_hint, weight, has = hint_to_grid(hint_depth_b1hw.float(), hint_confidence_b1hw.float(), h, w)
        if not bool(has.any()):
            return volume_bdhw
        x = torch.cat([self.hint_volume(depths_bd.float(), log_hint, weight), weight, has.float()], 1).to(volume_bdhw.dtype)
        k = 2 * self.reach + 1
        gate = F.max_pool2d(has.to(volume_bdhw.dtype), k, stride=1, padding=self.reach)
        return volume_bdhw + gate * self.out(self.net(x))


__all__ = ["HINT_KEYS", "HintEncoder", "hint_to_grid", "sweep_hints"]
