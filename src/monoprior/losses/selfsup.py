"""Self-supervised losses of test-time adaptation (training/adapt.py, docs/adapt.md): no GT depth.

* :func:`reprojection_loss`: Monodepth2's photometric reprojection loss with known poses. Each
  source image is warped into the keyframe through the predicted depth; the per-pixel error is
  ``0.85 (1 - SSIM) / 2 + 0.15 L1`` (3x3 SSIM, reflection padding); the per-pixel **minimum over
  the sources** is taken (occlusions: some source sees the pixel), and **auto-masking** drops the
  pixels whose error against the un-warped sources is already lower than that minimum (static
  scenes seen by a still camera, textureless areas: a photometric loss says nothing there). A source
  onto which a pixel projects outside the image or behind the camera does not count for that pixel.
* :func:`edge_aware_smoothness`: Monodepth2's first-order smoothness of the mean-normalised inverse
  depth, weighted by ``exp(-|image gradient|)``.
* :func:`pseudo_label_loss`: L1 of log depth against pseudo-labels (the plane sweep's depth that
  passed the multi-view consistency filter). A pseudo-label map carries **NaN wherever there is no
  label** (the filter rejected the pixel, or the plane sweep had no match): the mask is derived from
  the label map alone, and rejected pixels neither contribute to the loss nor receive a gradient.
  There is no separate mask argument that could disagree with the labels.

Tensors follow docs/interfaces.md: images in [0, 1], ``K_b44`` at the depth's resolution,
``src_T_ref_bs44`` maps keyframe-camera points into each source camera.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from monoprior.geometry import backproject, box_sum_valid, invert_intrinsics, pixels_to_grid_sample, project, transform_points

SSIM_WEIGHT = 0.85  # Monodepth2's alpha
_C1, _C2 = 0.01**2, 0.03**2


def ssim_dissimilarity(x_b3hw: torch.Tensor, y_b3hw: torch.Tensor) -> torch.Tensor:
    """``(1 - SSIM) / 2`` per pixel and channel, 3x3 windows with reflection padding (Monodepth2), in [0, 1]."""
    x = F.pad(x_b3hw, (1, 1, 1, 1), mode="reflect")
    y = F.pad(y_b3hw, (1, 1, 1, 1), mode="reflect")

    def mean(t):  # the 3x3 window means (avg_pool2d(t, 3, 1), by shifted adds: several times faster on the CPU)
        return box_sum_valid(t, 3) / 9.0

    mu_x, mu_y = mean(x), mean(y)
    sx = mean(x * x) - mu_x**2
    sy = mean(y * y) - mu_y**2
    sxy = mean(x * y) - mu_x * mu_y
    n = (2 * mu_x * mu_y + _C1) * (2 * sxy + _C2)
    d = (mu_x**2 + mu_y**2 + _C1) * (sx + sy + _C2)
    return torch.clamp((1 - n / d) / 2, 0, 1)


def photometric_error(pred_b3hw: torch.Tensor, target_b3hw: torch.Tensor) -> torch.Tensor:
    """Monodepth2's per-pixel error (B, 1, H, W): ``0.85 SSIM term + 0.15 L1``, channel means."""
    l1 = (pred_b3hw - target_b3hw).abs().mean(1, keepdim=True)
    return SSIM_WEIGHT * ssim_dissimilarity(pred_b3hw, target_b3hw).mean(1, keepdim=True) + (1 - SSIM_WEIGHT) * l1


def warp_sources(depth_b1hw: torch.Tensor, src_images_bs3hw: torch.Tensor, K_b44: torch.Tensor, src_K_bs44: torch.Tensor,
                 src_T_ref_bs44: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Each source sampled where the keyframe's pixels land through ``depth_b1hw``: ``(warped
    (B, S, 3, H, W), valid (B, S, 1, H, W))``; valid = in front of the source camera and inside its image."""
    b, s, _, h, w = src_images_bs3hw.shape
    pts = backproject(depth_b1hw, invert_intrinsics(K_b44)).reshape(b, 1, 3, h * w).expand(b, s, 3, h * w)
    pts_src = transform_points(src_T_ref_bs44.reshape(b * s, 4, 4), pts.reshape(b * s, 3, h * w))
    pix, z = project(pts_src, src_K_bs44.reshape(b * s, 4, 4))
    pix = pix.reshape(b * s, 2, h, w)
    grid = pixels_to_grid_sample(pix, h, w)
    warped = F.grid_sample(src_images_bs3hw.reshape(b * s, 3, h, w), grid, mode="bilinear", padding_mode="border",
                           align_corners=False)
    inside = ((pix[:, 0] >= -0.5) & (pix[:, 0] <= w - 0.5) & (pix[:, 1] >= -0.5) & (pix[:, 1] <= h - 0.5))[:, None]
    valid = inside & (z.reshape(b * s, 1, h, w) > 1e-3)
    return warped.reshape(b, s, 3, h, w), valid.reshape(b, s, 1, h, w)


def _keyframe_per_source(image_b3hw: torch.Tensor, s: int) -> torch.Tensor:
    b, _, h, w = image_b3hw.shape
    return image_b3hw[:, None].expand(b, s, 3, h, w).reshape(b * s, 3, h, w)


@torch.no_grad()
def identity_error(image_b3hw: torch.Tensor, src_images_bs3hw: torch.Tensor) -> torch.Tensor:
    """Auto-masking's reference (B, 1, H, W): the per-pixel minimum over the sources of
    :func:`photometric_error` of the **un-warped** sources against the keyframe. It does not depend on
    the depth, so one tuple's is computed once for all the scales of a step."""
    b, s, _, h, w = src_images_bs3hw.shape
    err = photometric_error(src_images_bs3hw.reshape(b * s, 3, h, w), _keyframe_per_source(image_b3hw, s))
    return err.reshape(b, s, 1, h, w).min(1).values


def reprojection_loss(depth_b1hw: torch.Tensor, image_b3hw: torch.Tensor, src_images_bs3hw: torch.Tensor, K_b44: torch.Tensor,
                      src_K_bs44: torch.Tensor, src_T_ref_bs44: torch.Tensor, automask: bool = True,
                      identity_b1hw: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``(loss, used_b1hw)``: the mean over the used pixels of the per-pixel minimum over sources of
    :func:`photometric_error` (module docstring). Images and intrinsics at the depth's resolution.
    ``identity_b1hw``: :func:`identity_error` of the same images when already computed (auto-masking)."""
    warped, valid = warp_sources(depth_b1hw, src_images_bs3hw, K_b44, src_K_bs44, src_T_ref_bs44)
    b, s, _, h, w = warped.shape
    err = photometric_error(warped.reshape(b * s, 3, h, w), _keyframe_per_source(image_b3hw, s)).reshape(b, s, 1, h, w)
    big = torch.full((), 1e3, dtype=err.dtype, device=err.device)
    err = torch.where(valid, err, big)
    min_err, _ = err.min(1)  # (B, 1, H, W)
    used = valid.any(1)
    if automask:
        ident = identity_error(image_b3hw, src_images_bs3hw) if identity_b1hw is None else identity_b1hw
        # strict: a tie (a source identical to the keyframe) counts as explained, as Monodepth2's tiny noise on the identity error makes it
        used = used & (min_err.detach() < ident)
    loss = torch.where(used, min_err, torch.zeros_like(min_err)).sum() / used.sum().clamp(min=1).to(err.dtype)
    return loss, used


def edge_aware_smoothness(depth_b1hw: torch.Tensor, image_b3hw: torch.Tensor) -> torch.Tensor:
    """Monodepth2's edge-aware smoothness of the mean-normalised inverse depth (image at the depth's size)."""
    disp = 1.0 / depth_b1hw.clamp(min=1e-3)
    disp = disp / disp.mean((2, 3), keepdim=True).clamp(min=1e-6)
    gx = (disp[..., :, :-1] - disp[..., :, 1:]).abs()
    gy = (disp[..., :-1, :] - disp[..., 1:, :]).abs()
    ix = (image_b3hw[..., :, :-1] - image_b3hw[..., :, 1:]).abs().mean(1, keepdim=True)
    iy = (image_b3hw[..., :-1, :] - image_b3hw[..., 1:, :]).abs().mean(1, keepdim=True)
    return (gx * torch.exp(-ix)).mean() + (gy * torch.exp(-iy)).mean()


def pseudo_label_mask(label_depth_b1hw: torch.Tensor) -> torch.Tensor:
    """The pixels that carry a pseudo-label: finite and positive (NaN = no label, module docstring)."""
    return torch.isfinite(label_depth_b1hw) & (label_depth_b1hw > 0)


def pseudo_label_loss(log_depth_pred_b1hw: torch.Tensor, label_depth_b1hw: torch.Tensor) -> tuple[torch.Tensor, int]:
    """``(mean |log pred - log label| over the labelled pixels, their count)``; 0 (attached to the
    graph) without any label. Unlabelled pixels (NaN) get an exactly zero gradient."""
    mask = pseudo_label_mask(label_depth_b1hw)
    one = torch.ones((), dtype=label_depth_b1hw.dtype, device=label_depth_b1hw.device)
    target = torch.log(torch.where(mask, label_depth_b1hw, one))
    pred = torch.where(mask, log_depth_pred_b1hw, target)  # unlabelled: no dependence on the prediction at all
    n = int(mask.sum())
    return (pred - target).abs().sum() / max(n, 1), n


__all__ = ["edge_aware_smoothness", "identity_error", "photometric_error", "pseudo_label_loss", "pseudo_label_mask", "reprojection_loss",
           "ssim_dissimilarity", "warp_sources"]
