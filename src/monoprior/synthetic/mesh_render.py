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
from monoprior.io.optional import import_open3d

from .render import camera_ray_grid


@dataclass
class MeshRenderOutput:
    depth: np.ndarray  # (H, W) float32 metres, NaN where no hit
    normals: np.ndarray  # (H, W, 3) float32 camera frame face normals, facing the camera; 0 where no hit
    triangle_ids: np.ndarray  # (H, W) int64, -1 where no hit
    image: np.ndarray  # (H, W, 3) uint8 interpolated vertex colours (0 where no hit)


class MeshRenderer:
    """Renders one triangle mesh from many views.

    ``vertices`` (V, 3), ``faces`` (F, 3); colour from ``colors`` (V, 3|4) uint8 vertex colours, or
    from a texture: ``uvs`` (V, 2) per-vertex texture coordinates (OBJ/glTF convention, v up) and
    ``texture`` (H, W, 3) uint8, sampled bilinearly at the barycentric interpolation of the uvs.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None,
                 uvs: np.ndarray | None = None, texture: np.ndarray | None = None):
        o3d = import_open3d("mesh rendering")
        self.vertices = np.ascontiguousarray(vertices, dtype=np.float32)
        self.faces = np.ascontiguousarray(faces, dtype=np.uint32)
        self.colors = None if colors is None else np.asarray(colors)[:, :3].astype(np.float32)
        self.uvs = None if uvs is None or texture is None else np.asarray(uvs, dtype=np.float64)
        self.texture = None if self.uvs is None else np.asarray(texture)[..., :3].astype(np.float32)
        self._o3d = o3d
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(self.vertices), o3d.core.Tensor(self.faces))

    @classmethod
    def from_file(cls, path: str | Path) -> "MeshRenderer":
        """Load a PLY/OBJ/GLB/... mesh with trimesh (vertex colours or a UV texture when present)."""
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
        colors = uvs = texture = None
        vis = m.visual
        if getattr(vis, "kind", None) == "texture" and getattr(vis, "uv", None) is not None:
            img = getattr(getattr(vis, "material", None), "image", None)
            if img is None:
                img = getattr(getattr(vis, "material", None), "baseColorTexture", None)
            if img is not None and len(vis.uv) == len(m.vertices):
                uvs, texture = np.asarray(vis.uv), np.asarray(img.convert("RGB"))
        if texture is None:
            vc = getattr(vis, "vertex_colors", None)
            if vc is not None and len(vc) == len(m.vertices):
                colors = np.asarray(vc)
        return cls(np.asarray(m.vertices), np.asarray(m.faces), colors, uvs, texture)

    def _shade(self, tri_hit: np.ndarray, bary: np.ndarray) -> np.ndarray:
        f = self.faces[tri_hit]
        w = np.stack([1.0 - bary[:, 0] - bary[:, 1], bary[:, 0], bary[:, 1]], 1)
        if self.texture is not None:
            uv = (self.uvs[f] * w[:, :, None]).sum(1)
            th, tw = self.texture.shape[:2]
            # texture coordinates: u right, v up, (0, 0) the bottom-left corner of the image
            # (repeat outside [0, 1], clamp to the edge texels inside, as an atlas wants)
            x = np.clip(np.mod(uv[:, 0], 1.0) * tw - 0.5, 0, tw - 1)
            y = np.clip((1.0 - np.mod(uv[:, 1], 1.0)) * th - 0.5, 0, th - 1)
            x0, y0 = np.floor(x), np.floor(y)
            fx, fy = (x - x0)[:, None], (y - y0)[:, None]
            xi, yi = x0.astype(np.int64), y0.astype(np.int64)
            xj, yj = np.minimum(xi + 1, tw - 1), np.minimum(yi + 1, th - 1)
            t = self.texture
            return ((t[yi, xi] * (1 - fx) + t[yi, xj] * fx) * (1 - fy) + (t[yj, xi] * (1 - fx) + t[yj, xj] * fx) * fy)
        return (self.colors[f] * w[:, :, None]).sum(1)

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
        if (self.colors is not None or self.texture is not None) and hit.any():
            col = self._shade(tri[hit], ans["primitive_uvs"].numpy()[hit].astype(np.float64))
            image[hit] = np.clip(np.round(col), 0, 255).astype(np.uint8)
        return MeshRenderOutput(depth=depth, normals=n_c.astype(np.float32), triangle_ids=tri, image=image)


def read_poses_txt(path: str | Path) -> np.ndarray:
    """Poses file with one row-major 4x4 camera-to-world per line (Replica traj.txt, dvmvs poses.txt)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "poses file not found")
    try:
        a = np.loadtxt(path, ndmin=2)
    except ValueError as e:
        raise InputError(path, f"cannot parse poses ({e})") from None
    if a.shape[1] != 16:
        raise InputError(path, f"expected 16 numbers per line (a row-major 4x4), found {a.shape[1]}")
    return a.reshape(-1, 4, 4)


def write_mesh_sequence(mesh_path: str | Path, world_T_cams: np.ndarray, K_33: np.ndarray, width: int, height: int,
                        out_dir: str | Path, progress=None, compress_level: int = 1) -> Path:
    """Render a mesh along poses and write the dvmvs layout (images, depth mm, normals, poses, K)."""
    from monoprior.io.writers import write_dvmvs_frame, write_dvmvs_poses

    r = MeshRenderer.from_file(mesh_path)
    out = Path(out_dir)
    poses = np.asarray(world_T_cams, dtype=np.float64).reshape(-1, 4, 4)
    ids = [f"{k:06d}" for k in range(len(poses))]
    for fid, T in zip(ids, poses):
        o = r.render(K_33, T, width, height)
        write_dvmvs_frame(out, fid, o.image, o.depth, o.normals, compress_level=compress_level)
        if progress:
            progress(1)
    write_dvmvs_poses(out, ids, list(poses), K_33)
    return out


def render_mesh(mesh_path: str | Path, K_33: np.ndarray, world_T_cams: np.ndarray, width: int, height: int) -> list[MeshRenderOutput]:
    """Render a mesh file along poses ``world_T_cams`` (N, 4, 4) (OpenCV axes, camera-to-world)."""
    r = MeshRenderer.from_file(mesh_path)
    return [r.render(K_33, T, width, height) for T in np.asarray(world_T_cams).reshape(-1, 4, 4)]
