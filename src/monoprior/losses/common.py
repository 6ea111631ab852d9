"""Shared helpers of the losses: validity masks, NaN-safe masked means, resizing GT."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from monoprior.geometry import resize_nearest  # noqa: F401 - re-exported: the one nearest resize


def depth_valid_mask(depth_b1hw: torch.Tensor, min_depth: float = 1e-3, max_depth: float = 10.0) -> torch.Tensor:
    """Valid GT depth: finite and inside (min_depth, max_depth) (SimpleRecon: 1e-3 < d < 10 m)."""
    return torch.isfinite(depth_b1hw) & (depth_b1hw > min_depth) & (depth_b1hw < max_depth)


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``x`` over ``mask`` (broadcast), normalised by the number of valid entries.

    ``x`` must already be finite where ``mask`` is False (fill invalid inputs with safe values before
    any arithmetic with the prediction: ``0 * NaN`` gradients would poison the prediction).
    Returns 0 (still attached to the graph) when nothing is valid.
    """
    mask = mask.expand_as(x)
    xm = torch.where(mask, x, torch.zeros((), dtype=x.dtype, device=x.device))
    return xm.sum() / mask.sum().clamp(min=1).to(x.dtype)


def downsample_depth_aligned(depth_b1hw: torch.Tensor, size_hw: tuple[int, int], min_depth: float = 1e-3,
                             max_depth: float = 10.0) -> torch.Tensor:
    """GT depth at a coarser resolution, sampled where the coarse pixels' centres are.

    With integer pixel centres and :func:`monoprior.geometry.scale_intrinsics`, coarse pixel ``i`` of
    a resize by an integer factor ``f`` is centred on fine coordinate ``f i + (f - 1) / 2``, between
    fine pixels: plain ``nearest`` (fine pixel ``f i``) is a quarter of a coarse pixel off for
    ``f = 2``. This takes the mean over each ``f x f`` block (centred on the coarse pixel) where every
    fine pixel of the block is valid GT, NaN elsewhere. Non-integer factors raise ``ValueError``.
    """
    h, w = depth_b1hw.shape[-2:]
    oh, ow = int(size_hw[0]), int(size_hw[1])
    if (h, w) == (oh, ow):
        return depth_b1hw
    if h % oh or w % ow or h // oh != w // ow:
        raise ValueError(f"GT depth {w}x{h} is not an integer multiple of the prediction {ow}x{oh}")
    f = h // oh
    valid = depth_valid_mask(depth_b1hw, min_depth, max_depth)
    d = torch.where(valid, depth_b1hw, torch.zeros((), dtype=depth_b1hw.dtype, device=depth_b1hw.device))
    mean = F.avg_pool2d(d, f)
    full = F.avg_pool2d(valid.to(depth_b1hw.dtype), f) > 1.0 - 1e-6
    return torch.where(full, mean, torch.full((), float("nan"), dtype=depth_b1hw.dtype, device=depth_b1hw.device))
