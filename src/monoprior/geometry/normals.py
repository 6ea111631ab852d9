"""Surface normals from depth maps.

**Project sign convention: unit normals in the camera frame that face the camera** (``n . ray <= 0``
for the viewing ray from the camera centre). A fronto-parallel wall has ``n = (0, 0, -1)``; a floor
below an upright OpenCV camera has ``n ~ (0, -1, 0)``. This matches ray-cast normals and
Metric3D's; kornia's ``depth_to_normals`` and SimpleRecon's ``NormalGenerator`` point away and must be
negated at that boundary (:func:`face_camera`).
"""

from __future__ import annotations

import kornia
import torch
import torch.nn.functional as F

from .camera import backproject, camera_rays, unit_vectors


def sobel_gradients(depth_b1hw: torch.Tensor):
    """Sobel derivatives ``(G_u, G_v)`` of a depth map in per-pixel units (kernels / 8, replicate
    padding), docs/method.md §4.2, Eq. 8: ``kornia.filters.spatial_gradient`` (normalised Sobel). Works per
    channel, so (B, C, H, W) gives (B, C, H, W) each."""
    g = kornia.filters.spatial_gradient(depth_b1hw, mode="sobel", order=1, normalized=True)  # (B, C, 2, H, W)
    return g[:, :, 0], g[:, :, 1]


def normals_from_depth(depth_b1hw: torch.Tensor, K_b44: torch.Tensor, exact: bool = False) -> torch.Tensor:
    """Unit normals (B, 3, H, W) of a depth map from Sobel gradients (docs/method.md §4.2, Eqs. 8-9).

    Small-angle form (default): ``n ~ [-fx G_u / D, -fy G_v / D, 1]``. Exact form: the cross product
    of the back-projected tangents, ``[-fx G_u, -fy G_v, D + (u - cx) G_u + (v - cy) G_v]``. Both are
    returned facing the camera (the project convention), i.e. negated. Differentiable; pixels with
    zero or invalid depth give meaningless normals and must be masked by the caller.
    """
    gu, gv = sobel_gradients(depth_b1hw)
    fx = K_b44[:, 0, 0].view(-1, 1, 1, 1)
    fy = K_b44[:, 1, 1].view(-1, 1, 1, 1)
    if exact:
        b, _, h, w = depth_b1hw.shape
        cx = K_b44[:, 0, 2].view(-1, 1, 1, 1)
        cy = K_b44[:, 1, 2].view(-1, 1, 1, 1)
        u = torch.arange(w, device=depth_b1hw.device, dtype=depth_b1hw.dtype).view(1, 1, 1, w)
        v = torch.arange(h, device=depth_b1hw.device, dtype=depth_b1hw.dtype).view(1, 1, h, 1)
        n = torch.cat([-fx * gu, -fy * gv, depth_b1hw + (u - cx) * gu + (v - cy) * gv], 1)
    else:
        d = depth_b1hw.clamp(min=1e-6)
        n = torch.cat([-fx * gu / d, -fy * gv / d, torch.ones_like(d)], 1)
    return -unit_vectors(n)


def normals_from_points(depth_b1hw: torch.Tensor, invK_b44: torch.Tensor) -> torch.Tensor:
    """Normals from the cross product of Sobel gradients of back-projected points (SimpleRecon's
    ``NormalGenerator`` without its blur), facing the camera."""
    pts = backproject(depth_b1hw, invK_b44)
    gu, gv = sobel_gradients(pts)
    n = torch.cross(gu, gv, dim=1)
    return face_camera(unit_vectors(n), invK_b44)


def face_camera(normals_b3hw: torch.Tensor, invK_b44: torch.Tensor) -> torch.Tensor:
    """Flip each normal so that it faces the camera (``n . ray <= 0``)."""
    h, w = normals_b3hw.shape[-2:]
    rays = camera_rays(h, w, invK_b44, normalise=False)
    s = torch.where((normals_b3hw * rays).sum(1, keepdim=True) > 0, -1.0, 1.0)
    return normals_b3hw * s


def valid_sobel_mask(valid_b1hw: torch.Tensor) -> torch.Tensor:
    """Pixels whose whole 3x3 Sobel support is valid (and not on the image border)."""
    v = valid_b1hw.float()
    eroded = -F.max_pool2d(-v, 3, stride=1, padding=1)
    eroded[..., 0, :] = 0
    eroded[..., -1, :] = 0
    eroded[..., :, 0] = 0
    eroded[..., :, -1] = 0
    return eroded > 0.5
