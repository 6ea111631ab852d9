"""SimpleRecon's multi-view depth loss (``MVDepthLoss``, docs/method.md §4.3).

For each source view, the keyframe's **GT** depth is back-projected, moved into the source camera
and projected; the source GT depth is sampled there (nearest, as SimpleRecon). A pixel counts only
where that GT point's depth in the source is ``< 1.05`` x the sampled source GT (both > 0, inside the
image): an occlusion test done with GT only. The loss compares ``|log d_src_gt - log z_src|``, with
``z_src`` the **predicted** point's depth in the source camera and ``d_src_gt`` the source GT sampled
where the GT point projects (``sample_at="gt"``, SimpleRecon's ``get_error_for_pair``).

``sample_at="prediction"`` is this project's *reprojection* variant: the source GT is sampled again
where the predicted point projects (the pixel must also pass the GT occlusion test), so the target
follows the prediction's own correspondence; it is not SimpleRecon's loss and is never the default.

The per-source means over valid pixels are averaged over the sources that have any valid pixel;
with no valid pixel at all the loss is 0 (SimpleRecon's nanmean would give NaN). A grossly wrong
pose (e.g. inverted) can therefore score 0 because nothing projects into the source: check poses
with ``monoprior inspect --check``, not with this loss.
"""

from __future__ import annotations

import torch

from ..geometry import backproject, invert_intrinsics, project, sample_at_pixels, transform_points
from .common import masked_mean

MV_SAMPLE_AT = ("gt", "prediction")


def multiview_depth_loss(pred_b1hw: torch.Tensor, gt_b1hw: torch.Tensor, valid_b1hw: torch.Tensor,
                         K_b44: torch.Tensor, world_T_cam_b44: torch.Tensor, src_cam_T_world_bs44: torch.Tensor,
                         src_depth_bs1hw: torch.Tensor, src_K_bs44: torch.Tensor, occlusion_ratio: float = 1.05,
                         sample_mode: str = "nearest", sample_at: str = "gt") -> torch.Tensor:
    """Multi-view depth loss.

    ``pred_b1hw``/``gt_b1hw`` (GT may be NaN where ``valid_b1hw`` is False) and ``K_b44`` share one
    resolution; ``src_depth_bs1hw`` (NaN or <= 0 invalid) and ``src_K_bs44`` share another.
    ``sample_mode``: how the source GT is sampled for the compared value, ``nearest`` (SimpleRecon)
    or ``bilinear`` (exact on smooth surfaces; a sample counts only when all four neighbours are
    valid). ``sample_at``: ``gt`` (SimpleRecon) or ``prediction`` (module docstring).
    """
    if sample_mode not in ("nearest", "bilinear"):
        raise ValueError(f"sample_mode must be 'nearest' or 'bilinear', got {sample_mode!r}")
    if sample_at not in MV_SAMPLE_AT:
        raise ValueError(f"sample_at must be one of {MV_SAMPLE_AT}, got {sample_at!r}")
    b, _, h, w = pred_b1hw.shape
    num_src = src_depth_bs1hw.shape[1]
    one = torch.ones((), dtype=gt_b1hw.dtype, device=gt_b1hw.device)
    gt = torch.where(valid_b1hw, gt_b1hw, one)
    invK = invert_intrinsics(K_b44)
    pts_gt = backproject(gt, invK).reshape(b, 3, -1)
    pts_pred = backproject(pred_b1hw, invK).reshape(b, 3, -1)
    losses = []
    for s in range(num_src):
        src_T_cur = src_cam_T_world_bs44[:, s] @ world_T_cam_b44
        K_src = src_K_bs44[:, s]
        d_src = src_depth_bs1hw[:, s]
        src_ok = torch.isfinite(d_src) & (d_src > 0)
        d_src = torch.where(src_ok, d_src, torch.zeros_like(d_src))
        src_ok = src_ok.to(d_src.dtype)

        pix_gt, z_gt = project(transform_points(src_T_cur, pts_gt), K_src)
        samp_gt, inside_gt = sample_at_pixels(d_src, pix_gt.reshape(b, 2, h, w), mode="nearest")
        z_gt = z_gt.reshape(b, 1, h, w)
        mask = valid_b1hw & inside_gt & (z_gt > 0) & (samp_gt > 0) & (z_gt < occlusion_ratio * samp_gt)

        pix_pr, z_pr = project(transform_points(src_T_cur, pts_pred), K_src)
        z_pr = z_pr.reshape(b, 1, h, w)
        pix_at = pix_gt.reshape(b, 2, h, w) if sample_at == "gt" else pix_pr.reshape(b, 2, h, w)
        samp_pr, inside_pr = sample_at_pixels(d_src, pix_at, mode=sample_mode)
        if sample_mode == "bilinear":
            ok_pr, _ = sample_at_pixels(src_ok, pix_at, mode="bilinear")
            samp_ok = ok_pr > 0.999
        else:
            samp_ok = samp_pr > 0
        mask = mask & inside_pr & (z_pr > 0) & samp_ok
        if not bool(mask.any()):
            continue
        d_safe = torch.where(mask, samp_pr, one)
        z_safe = torch.where(mask, z_pr, one)
        losses.append(masked_mean((torch.log(d_safe) - torch.log(z_safe)).abs(), mask))
    if not losses:
        return pred_b1hw.sum() * 0.0
    return torch.stack(losses).mean()
