"""Analytic ray casting of procedural scenes (numpy, CPU, no GL).

The ray through pixel (u, v) is ``world_R_cam K^-1 [u, v, 1]^T`` (integer pixel centres, as
:mod:`monoprior.geometry.camera`), so the hit parameter is the camera-frame depth. Each primitive
is tested only against the pixels inside the screen rectangle that bounds its projection (a
z-buffer over analytic intersections), which keeps a room of 50-100 primitives at a few tens of
milliseconds per 256x192 frame on one core.

Outputs: exact depth, unit camera-frame normals facing the camera, primitive ids, texture
coordinates (metres), albedo, and a Lambertian image (ambient + one point light, no shadows) with
optional Gaussian blur and sensor noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .scene import Scene

NEAR = 0.05  # metres: screen windows of primitives crossing this plane span the whole image


@dataclass
class RenderConfig:
    noise_std: float = 0.0  # sensor noise, in 8-bit grey levels
    blur_sigma: float = 0.0  # Gaussian blur of the image, pixels
    mipmap: bool = True  # filter textures by the pixel footprint (no aliasing on fine textures)
    exposure: float = 1.0


@dataclass
class RenderOutput:
    depth: np.ndarray  # (H, W) float32 metres, NaN where no surface
    normals: np.ndarray  # (H, W, 3) float32 camera frame, unit, facing the camera; 0 where invalid
    primitive_ids: np.ndarray  # (H, W) int32, -1 where no surface
    uv: np.ndarray  # (H, W, 2) float32 texture coordinates in metres
    albedo: np.ndarray  # (H, W, 3) float32 in [0, 1]
    image: np.ndarray  # (H, W, 3) uint8 RGB


def camera_ray_grid(K_33: np.ndarray, width: int, height: int) -> np.ndarray:
    """Camera-frame rays ``K^-1 [u, v, 1]`` (H, W, 3) float64 with z = 1 (integer pixel centres)."""
    K = np.asarray(K_33, dtype=np.float64)
    u = (np.arange(width) - K[0, 2]) / K[0, 0]
    v = (np.arange(height) - K[1, 2]) / K[1, 1]
    # zero skew assumed, as everywhere in the project
    rays = np.empty((height, width, 3))
    rays[..., 0] = u[None, :]
    rays[..., 1] = v[:, None]
    rays[..., 2] = 1.0
    return rays


def _screen_window(corners_w: np.ndarray, cam_T_world: np.ndarray, K: np.ndarray, width: int, height: int):
    pc = corners_w @ cam_T_world[:3, :3].T + cam_T_world[:3, 3]
    z = pc[:, 2]
    if np.all(z < NEAR):
        return None
    if np.any(z < NEAR):
        return 0, width, 0, height
    u = K[0, 0] * pc[:, 0] / z + K[0, 2]
    v = K[1, 1] * pc[:, 1] / z + K[1, 2]
    u0, u1 = int(np.floor(u.min())), int(np.ceil(u.max())) + 1
    v0, v1 = int(np.floor(v.min())), int(np.ceil(v.max())) + 1
    u0, v0 = max(u0, 0), max(v0, 0)
    u1, v1 = min(u1, width), min(v1, height)
    if u0 >= u1 or v0 >= v1:
        return None
    return u0, u1, v0, v1


class _Mips:
    """Box-filtered mip pyramid of a tiling texture, each level stored as 2x2 texel neighbourhoods so
    that a bilinear lookup is one gather."""

    def __init__(self, tex: np.ndarray):
        self.levels = [tex]
        while self.levels[-1].shape[0] > 4 and self.levels[-1].shape[1] > 4 and len(self.levels) < 8:
            t = self.levels[-1]
            h, w = t.shape[0] // 2 * 2, t.shape[1] // 2 * 2
            t = t[:h, :w]
            self.levels.append(0.25 * (t[0::2, 0::2] + t[1::2, 0::2] + t[0::2, 1::2] + t[1::2, 1::2]))
        self._quads: dict[int, np.ndarray] = {}

    def quads(self, lv: int) -> np.ndarray:
        """(h*w, 4, C): texel (y, x), (y, x+1), (y+1, x), (y+1, x+1) with wrap-around."""
        if lv not in self._quads:
            t = self.levels[lv]
            tx = np.roll(t, -1, 1)
            self._quads[lv] = np.stack([t, tx, np.roll(t, -1, 0), np.roll(tx, -1, 0)], 2).reshape(-1, 4, t.shape[2])
        return self._quads[lv]

    def sample(self, lv: int, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear, wrapping lookup at level-0 texel coordinates (texel centres at integers)."""
        sc = 2.0**lv
        if lv:
            x = (x + 0.5) / sc - 0.5
            y = (y + 0.5) / sc - 0.5
        h, w = self.levels[lv].shape[:2]
        x0 = np.floor(x)
        y0 = np.floor(y)
        fx = (x - x0).astype(np.float32)
        fy = (y - y0).astype(np.float32)
        idx = np.mod(y0.astype(np.int64), h) * w + np.mod(x0.astype(np.int64), w)
        q = self.quads(lv)[idx]  # (N, 4, C)
        gx = 1 - fx
        wts = np.stack([gx * (1 - fy), fx * (1 - fy), gx * fy, fx * fy], 1)
        return np.einsum("nk,nkc->nc", wts, q)


def _bilinear_wrap(tex: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Sample a tiling texture at texel coordinates (texel centres at integers), wrapping around."""
    return _Mips(tex).sample(0, x, y)


class Renderer:
    """Renders one :class:`Scene`; keeps per-scene caches (mip pyramids)."""

    def __init__(self, scene: Scene, cfg: RenderConfig | None = None):
        self.scene = scene
        self.cfg = cfg or RenderConfig()
        self._mips: dict[int, _Mips] = {}
        self._corners = [p.corners() for p in scene.primitives]
        self._rays_key = None
        self._rays = None

    def _mip(self, m: int) -> _Mips:
        if m not in self._mips:
            self._mips[m] = _Mips(self.scene.materials[m].texture)
        return self._mips[m]

    def render(self, K_33: np.ndarray, world_T_cam: np.ndarray, width: int, height: int,
               rng: np.random.Generator | None = None) -> RenderOutput:
        """Render one view. ``rng`` drives the sensor noise (needed when ``noise_std > 0``)."""
        K = np.asarray(K_33, dtype=np.float64)
        T = np.asarray(world_T_cam, dtype=np.float64)
        R, o = T[:3, :3], T[:3, 3]
        rx, ry = self._camera_rays(K, width, height)
        R32 = R.astype(np.float32)
        d = np.stack([R32[j, 0] * rx + R32[j, 1] * ry + R32[j, 2] for j in range(3)])  # (3, H, W) world dirs
        tbest, ids = self._cast(o, d, np.linalg.inv(T), K, width, height)
        valid = ids >= 0
        order, n_all, uv_all, col_all = self._surfaces(ids, tbest, o, d, K)

        def scatter(vals_nc):
            out = np.zeros((vals_nc.shape[1], height * width), dtype=np.float32)
            for c in range(vals_nc.shape[1]):
                out[c][order] = vals_nc[:, c]
            return out.reshape(-1, height, width)

        nx, ny, nz = scatter(n_all)  # world-frame normals, component planes
        uv = np.stack(list(scatter(uv_all)), -1)
        albedo = np.stack(list(scatter(col_all)), -1)

        # normals in the camera frame (R^T n), facing the camera
        nc = [R32[0, j] * nx + R32[1, j] * ny + R32[2, j] * nz for j in range(3)]
        sign = np.where(nc[0] * rx + nc[1] * ry + nc[2] > 0, np.float32(-1.0), np.float32(1.0))  # ray = (rx, ry, 1)
        normals = np.stack([c * sign for c in nc], -1)
        depth = np.where(valid, tbest, np.float32(np.nan))
        image = self._shade(albedo, (nx, ny, nz), sign, tbest, valid, o, d, rng)
        return RenderOutput(depth=depth, normals=normals, primitive_ids=ids, uv=uv, albedo=albedo, image=image)

    def _camera_rays(self, K: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """The camera-frame ray directions (x, y components at z = 1) of every pixel centre, cached per K and size."""
        key = (K.tobytes(), width, height)
        if self._rays_key != key:
            rays_cam = camera_ray_grid(K, width, height)  # (H, W, 3), z = 1
            self._rays = (rays_cam[..., 0].astype(np.float32), rays_cam[..., 1].astype(np.float32))
            self._rays_key = key
        return self._rays

    def _cast(self, o, d, cam_T_world, K, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """``(ray length to the nearest hit, its primitive index or -1)`` per pixel; each primitive is
        intersected only inside its projected screen window."""
        tbest = np.full((height, width), np.inf, dtype=np.float32)
        ids = np.full((height, width), -1, dtype=np.int32)
        for i, prim in enumerate(self.scene.primitives):
            win = _screen_window(self._corners[i], cam_T_world, K, width, height)
            if win is None:
                continue
            u0, u1, v0, v1 = win
            t = prim.intersect(o, d[:, v0:v1, u0:u1])
            tb = tbest[v0:v1, u0:u1]
            closer = t < tb
            if closer.any():
                np.copyto(tb, t, where=closer)
                np.copyto(ids[v0:v1, u0:u1], np.int32(i), where=closer)
        return tbest, ids

    def _surfaces(self, ids, tbest, o, d, K):
        """``(hit pixels in primitive order, their world normals, texture coordinates, albedo)``."""
        # gather the hit pixels grouped by primitive (one sort instead of a mask per primitive)
        flat_ids = ids.reshape(-1)
        small = flat_ids.astype(np.int16) if len(self.scene.primitives) < 32000 else flat_ids
        order = np.argsort(small, kind="stable")  # radix sort for int16
        order = order[flat_ids[order] >= 0]
        sorted_ids = flat_ids[order]
        prim_list, starts = np.unique(sorted_ids, return_index=True)
        ends = np.r_[starts[1:], len(order)]
        t_all = tbest.reshape(-1)[order].astype(np.float64)
        # 1-D gathers per component: much faster than fancy indexing (N, 3) rows
        d_all = np.stack([d[c].reshape(-1)[order] for c in range(3)], 1).astype(np.float64)  # (N, 3)
        p_all = o + t_all[:, None] * d_all
        n_all = np.zeros((len(order), 3))
        uv_all = np.zeros((len(order), 2))
        col_all = np.zeros((len(order), 3), dtype=np.float32)
        pixel_angle = 1.0 / np.sqrt(K[0, 0] * K[1, 1])  # radians per pixel
        for i, s0, s1 in zip(prim_list, starts, ends):
            prim = self.scene.primitives[i]
            n, tc = prim.surface(p_all[s0:s1])
            tc = tc + np.asarray(prim.uv_offset)
            n_all[s0:s1] = n
            uv_all[s0:s1] = tc
            col_all[s0:s1] = self._albedo(prim.material, tc, n, d_all[s0:s1], t_all[s0:s1], pixel_angle)
        return order, n_all, uv_all, col_all

    def _albedo(self, material: str, tc, n, dd, t, pixel_angle: float) -> np.ndarray:
        """Texture colour at texture coordinates ``tc``, from the mip level of each pixel's footprint."""
        mat = self.scene.materials[material]
        mips = self._mip(material)
        x = tc[:, 0] / mat.texel_size - 0.5
        y = tc[:, 1] / mat.texel_size - 0.5
        if mat.kind == "plain":
            # textureless: only a faint low-frequency tint, so one coarse mip level is exact enough
            return mips.sample(min(len(mips.levels) - 1, 4), x, y)
        if not (self.cfg.mipmap and len(mips.levels) > 1):
            return mips.sample(0, x, y)
        dn = np.sqrt(np.einsum("ij,ij->i", dd, dd))
        cos = np.abs(np.einsum("ij,ij->i", n, dd)) / dn
        footprint = t * dn * pixel_angle / np.maximum(cos, 0.3) / mat.texel_size  # texels per pixel
        level = np.clip(np.round(np.log2(np.maximum(footprint, 1e-6))), 0, len(mips.levels) - 1).astype(np.int64)
        lo, hi = int(level.min()), int(level.max())
        if lo == hi:
            return mips.sample(lo, x, y)
        col = np.empty((len(x), 3), dtype=np.float32)
        for lv in range(lo, hi + 1):
            sel = level == lv
            if sel.any():
                col[sel] = mips.sample(lv, x[sel], y[sel])
        return col

    def _shade(self, albedo, normals_world, sign, tbest, valid, o, d, rng) -> np.ndarray:
        """The 8-bit image: ambient + Lambertian point light with distance falloff (no shadows), then the
        sensor's blur and noise."""
        nx, ny, nz = normals_world
        light = self.scene.light
        tz = np.where(valid, tbest, np.float32(0.0))
        lx, ly, lz = (np.float32(light.position[j] - o[j]) - tz * d[j] for j in range(3))
        r2 = lx * lx + ly * ly + lz * lz
        ndl = (nx * lx + ny * ly + nz * lz) * sign
        lam = np.maximum(ndl, 0.0) / np.sqrt(np.maximum(r2, np.float32(1e-12)))
        shade = np.float32(self.scene.ambient) + np.float32(light.intensity) * lam / (np.float32(1.0) + np.float32(light.falloff) * r2)
        rgb = albedo * (np.float32(self.cfg.exposure * 255.0) * shade)[..., None]
        if self.cfg.blur_sigma > 0:
            from scipy.ndimage import gaussian_filter

            rgb = gaussian_filter(rgb, sigma=(self.cfg.blur_sigma, self.cfg.blur_sigma, 0), mode="nearest")
        if self.cfg.noise_std > 0:
            if rng is None:
                raise ValueError("RenderConfig.noise_std > 0 needs an rng")
            rgb = rgb + rng.standard_normal(rgb.shape, dtype=np.float32) * np.float32(self.cfg.noise_std)
        return np.clip(np.round(rgb), 0, 255).astype(np.uint8)
