"""Normal losses, ``0.5 (1 - cos)`` between predicted and GT normals (both from depth):

* :func:`sobel_normal_loss`: MPF Eq. 8-10, normals from Sobel depth gradients (small-angle form by
  default, exact form as a flag), over pixels whose GT depth has its full 3x3 support valid.
* :func:`sr_normal_loss`: SimpleRecon's ``NormalsLoss`` with its ``NormalGenerator`` (5x5 Gaussian
  blur, sigma 2, then the cross product of Sobel gradients of back-projected points).

Normals follow the project convention (unit, facing the camera); the loss does not depend on it as
long as prediction and GT use the same one.
"""

from __future__ import annotations

import kornia
import torch

from ..geometry import invert_intrinsics, normals_from_depth, normals_from_points, valid_sobel_mask
from .common import masked_mean


def cosine_loss(n_pred_b3hw: torch.Tensor, n_gt_b3hw: torch.Tensor, mask_b1hw: torch.Tensor) -> torch.Tensor:
    """Masked mean of ``0.5 (1 - n_pred . n_gt)``; entries outside the mask may be NaN."""
    ok = mask_b1hw & torch.isfinite(n_gt_b3hw).all(1, keepdim=True) & torch.isfinite(n_pred_b3hw).all(1, keepdim=True)
    zero = torch.zeros((), dtype=n_gt_b3hw.dtype, device=n_gt_b3hw.device)
    n_gt = torch.where(ok, n_gt_b3hw, zero)
    n_pred = torch.where(ok, n_pred_b3hw, zero)
    cos = (n_pred * n_gt).sum(1, keepdim=True)
    return masked_mean(0.5 * (1.0 - cos), ok)


def sobel_normal_loss(pred_b1hw: torch.Tensor, gt_b1hw: torch.Tensor, valid_b1hw: torch.Tensor, K_b44: torch.Tensor,
                      exact: bool = False) -> torch.Tensor:
    """MPF's normal loss (docs/method.md §4.2, Eqs. 8-10). ``K_b44`` at the resolution of the depth maps."""
    one = torch.ones((), dtype=gt_b1hw.dtype, device=gt_b1hw.device)
    gt = torch.where(valid_b1hw, gt_b1hw, one)
    mask = valid_sobel_mask(valid_b1hw)
    n_gt = normals_from_depth(gt, K_b44, exact=exact)
    n_pred = normals_from_depth(pred_b1hw, K_b44, exact=exact)
    return cosine_loss(n_pred, n_gt, mask)


def sr_normals(depth_b1hw: torch.Tensor, invK_b44: torch.Tensor, blur: bool = True) -> torch.Tensor:
    """SimpleRecon ``NormalGenerator``-style normals (blur 5x5 sigma 2, then point-gradient cross
    product), in the project's facing-the-camera sign. NaN depth gives NaN normals nearby."""
    if blur:
        depth_b1hw = kornia.filters.gaussian_blur2d(depth_b1hw, (5, 5), (2.0, 2.0))
    return normals_from_points(depth_b1hw, invK_b44)


def sr_normal_loss(pred_b1hw: torch.Tensor, gt_b1hw: torch.Tensor, valid_b1hw: torch.Tensor, K_b44: torch.Tensor,
                   blur: bool = True) -> torch.Tensor:
    """SimpleRecon's normals loss: mean ``0.5 (1 - cos)`` where both normals are finite (invalid GT is
    NaN and spreads through the blur and the gradients) and the GT pixel itself is valid."""
    nan = torch.full((), float("nan"), dtype=gt_b1hw.dtype, device=gt_b1hw.device)
    invK = invert_intrinsics(K_b44)
    n_gt = sr_normals(torch.where(valid_b1hw, gt_b1hw, nan), invK, blur)
    n_pred = sr_normals(pred_b1hw, invK, blur)
    return cosine_loss(n_pred, n_gt, valid_b1hw)
