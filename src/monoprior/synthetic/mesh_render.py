"""Ray casting of an arbitrary triangle mesh (e.g. a scanned Replica room) with vertex colours.

Uses Open3D's ``RaycastingScene`` (Embree) when installed (``open3d`` / ``open3d-cpu``; imported
only here, lazily). Rays are built from K with **integer pixel centres** (``R K^-1 [u, v, 1]``,
as :mod:`monoprior.geometry.camera`) instead of Open3D's ``create_rays_pinhole`` (which puts pixel
centres at +0.5), and the hit distance along such a ray is the camera-frame depth.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from monoprior.io.errors import InputError

from .render import camera_ray_grid


@dataclass
class MeshRenderOutput:
    depth: np.ndarray  # (H, W) float32 metres, NaN where no hit
    normals: np.ndarray  # (H, W, 3) float32 camera frame face normals, facing the camera; 0 where no hit
    triangle_ids: np.ndarray  # (H, W) int64, -1 where no hit
    image: np.ndarray  # (H, W, 3) uint8 interpolated vertex colours (0 where no hit)


def _import_open3d():
    try:
        import open3d as o3d  # noqa: PLC0415
    except Exception as e:  # ImportError, or OSError for a missing libusb
        raise RuntimeError(f"mesh rendering needs open3d (pip install open3d-cpu): {type(e).__name__}: {e}") from None
    return o3d


class MeshRenderer:
    """Renders one triangle mesh from many views. ``vertices`` (V, 3), ``faces`` (F, 3), ``colors`` (V, 3|4) uint8."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None):
        o3d = _import_open3d()
        self.vertices = np.ascontiguousarray(vertices, dtype=np.float32)
        self.faces = np.ascontiguousarray(faces, dtype=np.uint32)
        self.colors = None if colors is None else np.asarray(colors)[:, :3].astype(np.float32)
        self._o3d = o3d
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(self.vertices), o3d.core.Tensor(self.faces))

    @classmethod
    def from_file(cls, path: str | Path) -> "MeshRenderer":
        import trimesh

        path = Path(path)
        if not path.is_file():
            raise InputError(path, "mesh file not found")
        try:
            m = trimesh.load(path, process=False, force="mesh")
        except Exception as e:
            raise InputError(path, f"cannot read mesh ({type(e).__name__}: {e})") from None
        if len(m.faces) == 0:
            raise InputError(path, "mesh has no triangles")
        colors = None
        vc = getattr(m.visual, "vertex_colors", None)
        if vc is not None and len(vc) == len(m.vertices):
            colors = np.asarray(vc)
        return cls(np.asarray(m.vertices), np.asarray(m.faces), colors)

    def render(self, K_33: np.ndarray, world_T_cam: np.ndarray, width: int, height: int) -> MeshRenderOutput:
        T = np.asarray(world_T_cam, dtype=np.float64)
        R, o = T[:3, :3], T[:3, 3]
        rays_cam = camera_ray_grid(K_33, width, height)  # z = 1: t_hit is depth
        d = rays_cam @ R.T
        rays = np.concatenate([np.broadcast_to(o, d.shape), d], -1).astype(np.float32)
        ans = self.scene.cast_rays(self._o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy()
        hit = np.isfinite(t)
        tri = ans["primitive_ids"].numpy().astype(np.int64)
        tri = np.where(hit, tri, -1)
        depth = np.where(hit, t, np.nan).astype(np.float32)
        n_w = ans["primitive_normals"].numpy().astype(np.float64)
        n_c = n_w @ R  # R^T n
        flip = (n_c * rays_cam).sum(-1) > 0
        n_c[flip] *= -1
        n_c[~hit] = 0
        image = np.zeros((height, width, 3), dtype=np.uint8)
        if self.colors is not None and hit.any():
            uvb = ans["primitive_uvs"].numpy()[hit]
            f = self.faces[tri[hit]]
            w0 = 1.0 - uvb[:, 0] - uvb[:, 1]
            col = (self.colors[f[:, 0]] * w0[:, None] + self.colors[f[:, 1]] * uvb[:, :1] + self.colors[f[:, 2]] * uvb[:, 1:2])
            image[hit] = np.clip(np.round(col), 0, 255).astype(np.uint8)
        return MeshRenderOutput(depth=depth, normals=n_c.astype(np.float32), triangle_ids=tri, image=image)


def render_mesh(mesh_path: str | Path, K_33: np.ndarray, world_T_cams: np.ndarray, width: int, height: int) -> list[MeshRenderOutput]:
    """Render a mesh file along poses ``world_T_cams`` (N, 4, 4) (OpenCV axes, camera-to-world)."""
    r = MeshRenderer.from_file(mesh_path)
    return [r.render(K_33, T, width, height) for T in np.asarray(world_T_cams).reshape(-1, 4, 4)]
