"""Pinhole camera maths.

Conventions (one place for the whole project):

* OpenCV camera axes: x right, y down, z forward.
* **Integer pixel centres**: the centre of the top-left pixel is (u, v) = (0, 0); an image of width W
  spans u in [-0.5, W - 0.5]. This is OpenCV's, SimpleRecon's and ICL-NUIM/Replica's (cx = 319.5 at
  640 px) convention. Libraries with +0.5 centres (``grid_sample(align_corners=False)``, Open3D's
  ``RaycastingScene`` and ``VoxelBlockGrid``) are converted at the call site with
  :func:`pixels_to_grid_sample` / :data:`OPEN3D_PIXEL_OFFSET`.
* Intrinsics are ``K_b44`` (4x4, batched) in network code and ``K_33`` in readers; helpers convert.
"""

from __future__ import annotations

import torch

# Add this to our (integer-centre) pixel coordinates to get Open3D / grid_sample(+0.5) coordinates.
OPEN3D_PIXEL_OFFSET = 0.5


def K_33_to_44(K_b33: torch.Tensor) -> torch.Tensor:
    """Embed (..., 3, 3) intrinsics into (..., 4, 4) homogeneous form."""
    out = torch.zeros(K_b33.shape[:-2] + (4, 4), dtype=K_b33.dtype, device=K_b33.device)
    out[..., :3, :3] = K_b33
    out[..., 3, 3] = 1.0
    return out


def invert_intrinsics(K_b44: torch.Tensor) -> torch.Tensor:
    """Closed-form inverse of pinhole intrinsics (zero skew), (..., 4, 4) or (..., 3, 3)."""
    n = K_b44.shape[-1]
    fx, fy = K_b44[..., 0, 0], K_b44[..., 1, 1]
    cx, cy = K_b44[..., 0, 2], K_b44[..., 1, 2]
    inv = torch.zeros_like(K_b44)
    inv[..., 0, 0] = 1.0 / fx
    inv[..., 1, 1] = 1.0 / fy
    inv[..., 0, 2] = -cx / fx
    inv[..., 1, 2] = -cy / fy
    inv[..., 2, 2] = 1.0
    if n == 4:
        inv[..., 3, 3] = 1.0
    return inv


def scale_intrinsics(K: torch.Tensor, sx: float, sy: float) -> torch.Tensor:
    """Intrinsics of an image resized by (sx, sy) (new size / old size), keeping pixel centres.

    With integer pixel centres, continuous coordinate u maps to ``(u + 0.5) * sx - 0.5``, so
    ``fx' = sx * fx`` and ``cx' = sx * (cx + 0.5) - 0.5``. Works on (..., 3, 3) and (..., 4, 4),
    torch or numpy.
    """
    K2 = K.clone() if isinstance(K, torch.Tensor) else K.copy()
    K2[..., 0, 0] = K[..., 0, 0] * sx
    K2[..., 1, 1] = K[..., 1, 1] * sy
    K2[..., 0, 1] = K[..., 0, 1] * sx
    K2[..., 0, 2] = (K[..., 0, 2] + 0.5) * sx - 0.5
    K2[..., 1, 2] = (K[..., 1, 2] + 0.5) * sy - 0.5
    return K2


def resize_intrinsics(K: torch.Tensor, old_wh: tuple[int, int], new_wh: tuple[int, int]) -> torch.Tensor:
    """:func:`scale_intrinsics` for a resize from ``old_wh`` to ``new_wh`` (width, height)."""
    return scale_intrinsics(K, new_wh[0] / old_wh[0], new_wh[1] / old_wh[1])


def crop_intrinsics(K: torch.Tensor, x0: float, y0: float) -> torch.Tensor:
    """Intrinsics after cropping the image so that pixel (x0, y0) becomes (0, 0)."""
    K2 = K.clone() if isinstance(K, torch.Tensor) else K.copy()
    K2[..., 0, 2] = K[..., 0, 2] - x0
    K2[..., 1, 2] = K[..., 1, 2] - y0
    return K2


def flip_intrinsics_horizontal(K: torch.Tensor, width: int) -> torch.Tensor:
    """Intrinsics of a horizontally flipped image (u -> W - 1 - u); fx keeps its sign.

    The mirrored camera is modelled by flipping the x axis of the camera frame instead (see
    :func:`monoprior.geometry.poses.flip_pose_horizontal`), so K stays a proper pinhole matrix.
    """
    K2 = K.clone() if isinstance(K, torch.Tensor) else K.copy()
    K2[..., 0, 2] = (width - 1) - K[..., 0, 2]
    return K2


def unit_vectors(v: torch.Tensor, dim: int = 1, eps: float = 1e-12) -> torch.Tensor:
    """``v / |v|`` along ``dim`` (zero vectors stay zero; ``eps`` inside the square root keeps the
    gradient finite there). Written out because ``F.normalize`` over a non-last size-3 dimension is
    about 60x slower on the CPU (docs/method.md §9.2)."""
    return v / torch.sqrt((v * v).sum(dim, keepdim=True) + eps)


def pixel_grid(height: int, width: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Homogeneous pixel-centre coordinates, shape (3, H*W): rows u, v, 1 (row-major order)."""
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype),
        torch.arange(width, device=device, dtype=dtype),
        indexing="ij",
    )
    return torch.stack([u.reshape(-1), v.reshape(-1), torch.ones_like(u).reshape(-1)], 0)


def backproject(depth_b1hw: torch.Tensor, invK_b44: torch.Tensor) -> torch.Tensor:
    """Camera-frame 3-D points of every pixel: (B, 1, H, W) depth -> (B, 3, H, W) points.

    ``P = depth * K^-1 [u, v, 1]^T`` with integer pixel centres. Differentiable.
    """
    b, _, h, w = depth_b1hw.shape
    pix_3n = pixel_grid(h, w, depth_b1hw.device, depth_b1hw.dtype)
    rays_b3n = invK_b44[:, :3, :3] @ pix_3n.unsqueeze(0)
    return (rays_b3n * depth_b1hw.reshape(b, 1, -1)).reshape(b, 3, h, w)


def camera_rays(height: int, width: int, invK_b44: torch.Tensor, normalise: bool = True) -> torch.Tensor:
    """Viewing rays (B, 3, H, W) through each pixel centre; unit length when ``normalise``."""
    pix_3n = pixel_grid(height, width, invK_b44.device, invK_b44.dtype)
    rays = (invK_b44[:, :3, :3] @ pix_3n.unsqueeze(0)).reshape(-1, 3, height, width)
    return unit_vectors(rays) if normalise else rays


def project(points_b3n: torch.Tensor, K_b44: torch.Tensor, eps: float = 1e-8):
    """Project camera-frame points (B, 3, N) -> pixels (B, 2, N) and depth (B, 1, N).

    Points at or behind the camera get their z clamped to ``eps`` for the division; callers mask
    them with ``depth > 0``.
    """
    z = points_b3n[:, 2:3]
    cam = K_b44[:, :3, :3] @ points_b3n
    pix = cam[:, :2] / z.clamp(min=eps)
    return pix, z


def transform_points(T_b44: torch.Tensor, points_b3n: torch.Tensor) -> torch.Tensor:
    """Apply rigid transforms (B, 4, 4) to points (B, 3, N)."""
    return T_b44[:, :3, :3] @ points_b3n + T_b44[:, :3, 3:4]


def pixels_to_grid_sample(pix_b2hw: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Integer-centre pixel coordinates (B, 2, H', W') -> grid for ``grid_sample(align_corners=False)``.

    Returns (B, H', W', 2) in [-1, 1]: x_norm = (2u + 1) / W - 1.
    """
    u = (2.0 * pix_b2hw[:, 0] + 1.0) / width - 1.0
    v = (2.0 * pix_b2hw[:, 1] + 1.0) / height - 1.0
    return torch.stack([u, v], -1)


def sample_at_pixels(
    image_bchw: torch.Tensor, pix_b2hw: torch.Tensor, mode: str = "bilinear", padding_mode: str = "zeros"
):
    """Sample an image at integer-centre pixel coordinates; returns (values, inside_mask_b1hw)."""
    h, w = image_bchw.shape[-2:]
    grid = pixels_to_grid_sample(pix_b2hw, h, w)
    out = torch.nn.functional.grid_sample(image_bchw, grid, mode=mode, padding_mode=padding_mode, align_corners=False)
    inside = (
        (pix_b2hw[:, 0] >= -0.5) & (pix_b2hw[:, 0] <= w - 0.5) & (pix_b2hw[:, 1] >= -0.5) & (pix_b2hw[:, 1] <= h - 0.5)
    ).unsqueeze(1)
    return out, inside
