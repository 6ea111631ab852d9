"""monoprior.fusion: TSDF fusion of depth maps into a mesh.

``TSDFFuser`` (sparse voxel blocks in torch, any device) is the default; ``make_fuser("open3d")``
gives Open3D's VoxelBlockGrid (optional dependency, imported lazily). ``ConsistencyFilter``
(``consistency.py``) removes depth that neighbouring frames do not confirm, before fusion.
"""

from __future__ import annotations

from .consistency import ConsistencyConfig, ConsistencyFilter, filter_depth_sequence, plane_sweep_filter_config, view_average_config
from .tsdf import TSDFConfig, TSDFFuser, cube_mask, mesh_from_grid


def make_fuser(backend: str = "torch", **kwargs):
    """``make_fuser("torch" | "open3d", voxel_size=..., trunc_voxels=..., max_depth=..., ...)``."""
    if backend == "torch":
        return TSDFFuser(**kwargs)
    if backend == "open3d":
        from .open3d_backend import Open3DTSDFFuser

        return Open3DTSDFFuser(**kwargs)
    raise ValueError(f"unknown fusion backend {backend!r} (choose 'torch' or 'open3d')")


def fuse_frames(frames, backend: str = "torch", **kwargs):
    """Fuse an iterable of (depth_hw, K_33, world_T_cam_44[, color_hw3]) and return the fuser."""
    fuser = make_fuser(backend, **kwargs)
    for fr in frames:
        fuser.integrate(*fr)
    return fuser


__all__ = ["ConsistencyConfig", "ConsistencyFilter", "filter_depth_sequence", "plane_sweep_filter_config", "view_average_config", "TSDFConfig", "TSDFFuser", "cube_mask", "fuse_frames", "make_fuser", "mesh_from_grid"]
