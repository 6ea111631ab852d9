"""Plane-sweep warping: sample source-view features at the projection of reference pixels placed
at a set of hypothesis depths."""

from __future__ import annotations

import torch

from .camera import pixel_grid, sample_at_pixels


def project_plane_points(
    depths_bd: torch.Tensor,
    invK_ref_b44: torch.Tensor,
    K_src_b44: torch.Tensor,
    src_T_ref_b44: torch.Tensor,
    height: int,
    width: int,
    eps: float = 1e-6,
):
    """Project reference pixels at each hypothesis depth into a source view.

    ``depths_bd`` (B, D) are fronto-parallel plane depths. Returns ``pix_bd2hw`` (B, D, 2, H, W):
    integer-centre source pixel coordinates, and ``z_bd1hw`` (B, D, 1, H, W): depth in the source
    camera. Differentiable.
    """
    b, d = depths_bd.shape
    pix_3n = pixel_grid(height, width, depths_bd.device, depths_bd.dtype)
    rays_b3n = invK_ref_b44[:, :3, :3] @ pix_3n.unsqueeze(0)  # (B, 3, N)
    R = src_T_ref_b44[:, :3, :3]
    t = src_T_ref_b44[:, :3, 3:4]
    Rr = R @ rays_b3n  # (B, 3, N)
    # P_src = d * R r + t, for every plane: (B, D, 3, N)
    P = depths_bd[:, :, None, None] * Rr[:, None] + t[:, None]
    cam = K_src_b44[:, None, :3, :3] @ P
    z = cam[:, :, 2:3]
    pix = cam[:, :, :2] / z.clamp(min=eps)
    return pix.reshape(b, d, 2, height, width), P[:, :, 2:3].reshape(b, d, 1, height, width)


def plane_sweep_warp(
    src_feats_bchw: torch.Tensor,
    depths_bd: torch.Tensor,
    invK_ref_b44: torch.Tensor,
    K_src_b44: torch.Tensor,
    src_T_ref_b44: torch.Tensor,
):
    """Warp source features onto reference-view planes.

    Returns ``warped_bcdhw`` (B, C, D, H, W), ``valid_bdhw`` (projection inside the source image and
    in front of the camera) and ``z_bdhw`` (source-camera depth). The intrinsics must be those of the
    feature maps' resolution (reference and source maps of the same size).
    """
    b, c, h, w = src_feats_bchw.shape
    d = depths_bd.shape[1]
    pix, z = project_plane_points(depths_bd, invK_ref_b44, K_src_b44, src_T_ref_b44, h, w)
    pix_b2_dh_w = pix.permute(0, 2, 1, 3, 4).reshape(b, 2, d * h, w)
    warped, inside = sample_at_pixels(src_feats_bchw, pix_b2_dh_w)
    warped = warped.reshape(b, c, d, h, w)
    valid = inside.reshape(b, d, h, w) & (z[:, :, 0] > 0)
    return warped, valid, z[:, :, 0]
