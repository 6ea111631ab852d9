"""Open3D ``t.geometry.VoxelBlockGrid`` fuser (optional; ``open3d`` / ``open3d-cpu`` imported lazily).

Same interface as :class:`monoprior.fusion.tsdf.TSDFFuser`. Differences to keep in mind:

* Open3D samples the depth pixel ``floor(u)``, i.e. its pixel centres sit at +0.5; our intrinsics
  use integer centres, so ``cx, cy`` are shifted by :data:`OPEN3D_PIXEL_OFFSET` at the boundary.
* Depth is passed as float32 metres with ``depth_scale=1``; ``depth_max`` drops pixels beyond
  ``max_depth``; truncation is ``trunc_voxel_multiplier * voxel_size``.
* Weights are uniform (+1 per observation); ``weighting`` other than ``"uniform"`` is refused.
* The legacy ``ScalableTSDFVolume`` is deliberately not used (empty meshes in Open3D 0.20), and
  ``extract_triangle_mesh`` gets ``weight_threshold`` explicitly (its default is 3).
"""

from __future__ import annotations

import numpy as np

from ..geometry.camera import OPEN3D_PIXEL_OFFSET
from ..io.optional import import_open3d
from .tsdf import TSDFConfig, _empty_mesh


class Open3DTSDFFuser:
    """TSDF fusion with Open3D's VoxelBlockGrid (CPU), optionally with colour."""

    def __init__(self, config: TSDFConfig | None = None, block_count: int = 40000, **kwargs):
        if config is None:
            kwargs.setdefault("weighting", "uniform")
            config = TSDFConfig(**kwargs)
        config.validate()
        if config.weighting != "uniform":
            raise ValueError("the open3d backend only supports weighting='uniform'")
        self.cfg = config
        o3d = import_open3d("the 'open3d' fusion backend")
        self._o3d = o3d
        o3c = o3d.core
        self._dev = o3c.Device("CPU:0")
        names = ("tsdf", "weight", "color") if config.with_color else ("tsdf", "weight")
        dtypes = (o3c.float32,) * len(names)
        channels = ((1), (1), (3)) if config.with_color else ((1), (1))
        self._vbg = o3d.t.geometry.VoxelBlockGrid(
            attr_names=names,
            attr_dtypes=dtypes,
            attr_channels=channels,
            voxel_size=float(config.voxel_size),
            block_resolution=int(config.block_size),
            block_count=int(block_count),
            device=self._dev,
        )
        self.frames_integrated = 0

    @property
    def _trunc_mult(self) -> float:
        return self.cfg.trunc / self.cfg.voxel_size

    def integrate(self, depth_hw, K_33, world_T_cam_44, color_hw3=None) -> None:
        o3d, o3c = self._o3d, self._o3d.core
        depth = np.asarray(depth_hw.detach().cpu() if hasattr(depth_hw, "detach") else depth_hw, dtype=np.float32)
        depth = np.squeeze(depth)
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
        K = np.array(K_33.detach().cpu() if hasattr(K_33, "detach") else K_33, dtype=np.float64)[:3, :3].copy()
        K[0, 2] += OPEN3D_PIXEL_OFFSET
        K[1, 2] += OPEN3D_PIXEL_OFFSET
        T = np.asarray(world_T_cam_44.detach().cpu() if hasattr(world_T_cam_44, "detach") else world_T_cam_44, dtype=np.float64)
        extrinsic = o3c.Tensor(np.linalg.inv(T))
        intrinsic = o3c.Tensor(K)
        depth_img = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depth)))
        self.frames_integrated += 1
        if not (depth > 0).any():
            return
        cfg = self.cfg
        coords = self._vbg.compute_unique_block_coordinates(
            depth_img, intrinsic, extrinsic, 1.0, float(cfg.max_depth), float(self._trunc_mult)
        )
        if cfg.with_color and color_hw3 is not None:
            col = np.asarray(color_hw3.detach().cpu() if hasattr(color_hw3, "detach") else color_hw3)
            col = col.astype(np.float32) / 255.0 if col.dtype == np.uint8 else col.astype(np.float32)
            color_img = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(col)))
            self._vbg.integrate(
                coords, depth_img, color_img, intrinsic, intrinsic, extrinsic, 1.0, float(cfg.max_depth),
                float(self._trunc_mult),
            )
        else:
            self._vbg.integrate(coords, depth_img, intrinsic, extrinsic, 1.0, float(cfg.max_depth), float(self._trunc_mult))

    def extract_mesh(self, weight_threshold: float = 1.0):
        """Mesh of voxels with weight >= ``weight_threshold`` (passed explicitly; Open3D defaults to 3)."""
        import trimesh

        if self.frames_integrated == 0 or self._vbg.hashmap().size() == 0:
            return _empty_mesh()
        mesh = self._vbg.extract_triangle_mesh(weight_threshold=float(weight_threshold))
        verts = mesh.vertex.positions.numpy().astype(np.float64)
        if len(verts) == 0:
            return _empty_mesh()
        faces = mesh.triangle.indices.numpy().astype(np.int64)
        vcol = None
        if "colors" in mesh.vertex:
            rgb = np.clip(mesh.vertex.colors.numpy() * 255.0 + 0.5, 0, 255)
            vcol = np.concatenate([rgb, np.full((len(rgb), 1), 255)], 1).astype(np.uint8)
        out = trimesh.Trimesh(vertices=verts, faces=faces, vertex_colors=vcol, process=False)
        return out
