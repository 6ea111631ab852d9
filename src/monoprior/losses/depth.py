"""SimpleRecon's depth terms: multi-scale log-depth L1 (or inverse-depth L1) and the multi-scale
Sobel gradient loss (docs/method.md §4.1)."""

from __future__ import annotations

from typing import Sequence

import kornia
import torch

from .common import masked_mean, resize_nearest

DEPTH_LOSS_FORMS = ("log_l1", "inv_l1")


def depth_l1(pred_b1hw: torch.Tensor, gt_b1hw: torch.Tensor, valid_b1hw: torch.Tensor, form: str = "log_l1",
             inv_min_depth: float = 0.1) -> torch.Tensor:
    """Masked depth L1: ``|log d - log d_gt|`` (``log_l1``, SimpleRecon's training loss) or
    ``|1/d - 1/d_gt|`` (``inv_l1``, the MPF text's wording; the prediction is clamped at
    ``inv_min_depth`` = 0.1 m as SimpleRecon's ``inv_abs_loss`` only counts d > 0.1).

    ``gt_b1hw`` may hold NaN where ``valid_b1hw`` is False.
    """
    one = torch.ones((), dtype=gt_b1hw.dtype, device=gt_b1hw.device)
    gt = torch.where(valid_b1hw, gt_b1hw, one)
    if form == "log_l1":
        diff = (torch.log(pred_b1hw.clamp(min=1e-6)) - torch.log(gt)).abs()
    elif form == "inv_l1":
        diff = (1.0 / pred_b1hw.clamp(min=inv_min_depth) - 1.0 / gt).abs()
    else:
        raise ValueError(f"unknown depth loss form {form!r}; expected one of {DEPTH_LOSS_FORMS}")
    return masked_mean(diff, valid_b1hw)


def multiscale_depth_loss(preds_b1hw: Sequence[torch.Tensor], gt_b1hw: torch.Tensor, valid_b1hw: torch.Tensor,
                          form: str = "log_l1") -> torch.Tensor:
    """SimpleRecon's ``ms_loss``: ``sum_i depth_l1(up_nearest(pred_i), gt) / 2^i`` with every scale
    nearest-upsampled to the GT resolution. ``preds_b1hw[0]`` is the finest scale."""
    total = gt_b1hw.new_zeros(())
    for i, p in enumerate(preds_b1hw):
        total = total + depth_l1(resize_nearest(p, gt_b1hw.shape[-2:]), gt_b1hw, valid_b1hw, form) / (2**i)
    return total


def multiscale_gradient_loss(pred_b1hw: torch.Tensor, gt_b1hw: torch.Tensor, valid_b1hw: torch.Tensor,
                             num_scales: int = 4) -> torch.Tensor:
    """SimpleRecon's ``MSGradientLoss``: a ``blur_pool2d(., 3)`` pyramid of linear depth (pred and GT,
    ``num_scales`` levels), normalised Sobel gradients (kornia) at each level, mean ``|grad pred -
    grad gt|`` over the entries whose GT gradient is finite, summed over levels (no weighting).

    Invalid GT is set to NaN so that it spreads through the blur and the Sobel support: a gradient
    counts only where its whole support is valid GT.
    """
    nan = torch.full((), float("nan"), dtype=gt_b1hw.dtype, device=gt_b1hw.device)
    gt = torch.where(valid_b1hw, gt_b1hw, nan)
    pred = pred_b1hw
    total = gt_b1hw.new_zeros(())
    for i in range(num_scales):
        if i > 0:
            if min(pred.shape[-2:]) < 6:
                break
            pred = kornia.filters.blur_pool2d(pred, 3)
            gt = kornia.filters.blur_pool2d(gt, 3)
        g_pred = kornia.filters.spatial_gradient(pred)
        g_gt = kornia.filters.spatial_gradient(gt)
        ok = torch.isfinite(g_gt)
        g_gt = torch.where(ok, g_gt, torch.zeros_like(g_gt))
        total = total + masked_mean((g_pred - g_gt).abs(), ok)
    return total
