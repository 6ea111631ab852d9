"""Plane-sweep warping: sample source-view features at the projection of reference pixels placed
at a set of hypothesis depths."""

from __future__ import annotations

import torch

from .camera import pixel_grid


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
    K = K_src_b44[:, :3, :3]
    # K (d R r + t) = d (K R r) + K t: one (3, N) product per view, then per plane only a scaled sum
    # (a batched 3x3 product per plane is several times slower on the CPU)
    KRr = (K @ src_T_ref_b44[:, :3, :3]) @ rays_b3n  # (B, 3, N)
    Kt = K @ src_T_ref_b44[:, :3, 3:4]  # (B, 3, 1)
    cam = depths_bd[:, :, None, None] * KRr[:, None] + Kt[:, None]  # (B, D, 3, N)
    z = cam[:, :, 2:3]  # = source-camera depth (K's last row is 0 0 1)
    pix = cam[:, :, :2] / z.clamp(min=eps)
    return pix.reshape(b, d, 2, height, width), z.reshape(b, d, 1, height, width)


def plane_sweep_grid(
    depths_bd: torch.Tensor,
    invK_ref_b44: torch.Tensor,
    K_src_b44: torch.Tensor,
    src_T_ref_b44: torch.Tensor,
    height: int,
    width: int,
    eps: float = 1e-6,
):
    """:func:`project_plane_points` as ``grid_sample`` coordinates (``align_corners=False``), made
    for speed: the integer-centre to [-1, 1] mapping of :func:`~.camera.pixels_to_grid_sample` is
    folded into the 3x3 matrix, and every plane costs one batched outer product and a division.

    Returns ``grid_bdhw2`` (B, D, H, W, 2) and ``z_bdhw`` (B, D, H, W), the source-camera depth.
    A grid point is inside the source image when both coordinates are in [-1, 1].
    """
    b, d = depths_bd.shape
    pix_3n = pixel_grid(height, width, depths_bd.device, depths_bd.dtype)
    rays_b3n = invK_ref_b44[:, :3, :3] @ pix_3n.unsqueeze(0)  # (B, 3, N)
    # x_norm = (2u + 1) / W - 1 with u = cam_x / cam_z: rows x' = (2/W) x + (1/W - 1) z, likewise y
    norm = torch.tensor([[2.0 / width, 0.0, 1.0 / width - 1.0], [0.0, 2.0 / height, 1.0 / height - 1.0], [0.0, 0.0, 1.0]],
                        dtype=depths_bd.dtype, device=depths_bd.device)
    NK = norm @ K_src_b44[:, :3, :3]
    M = ((NK @ src_T_ref_b44[:, :3, :3]) @ rays_b3n).transpose(1, 2).reshape(b, 1, -1)  # (B, 1, N*3) [x y z] per pixel
    t = (NK @ src_T_ref_b44[:, :3, 3:4]).reshape(b, 1, 3).repeat(1, 1, rays_b3n.shape[-1])  # (B, 1, N*3)
    cam = torch.baddbmm(t, depths_bd[:, :, None], M).view(b, d, -1, 3)  # (B, D, N, 3): d (N K R r) + N K t
    z = cam[..., 2:3]
    grid = cam[..., :2] / z.clamp(min=eps)
    return grid.view(b, d, height, width, 2), z.view(b, d, height, width)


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
    grid, z = plane_sweep_grid(depths_bd, invK_ref_b44, K_src_b44, src_T_ref_b44, h, w)
    grid = grid.view(b, d * h, w, 2)
    warped = torch.nn.functional.grid_sample(src_feats_bchw, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    warped = warped.reshape(b, c, d, h, w)
    valid = (grid.abs().amax(-1) <= 1.0).view(b, d, h, w) & (z > 0)
    return warped, valid, z
