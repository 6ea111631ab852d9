"""Sparse, device-agnostic TSDF fusion in torch (voxel blocks allocated only where depth lands).

Storage: voxel blocks of ``block_size``^3 voxels (default 8^3). Voxel ``(i, j, k)`` (global integer
index) has its centre at ``(i, j, k) * voxel_size`` in world coordinates (as in Open3D's
VoxelBlockGrid). A block is identified by a 1-D linear key built from its integer block
coordinates; the table of allocated blocks is a sorted key array searched with
:func:`torch.searchsorted` (docs/method.md §9.3: ``torch.unique`` on (N, 3) coordinates is ~20x slower than
on a 1-D key). The blocks a frame touches are found without any sort: samples along each pixel's
band mark half-block cells on a small bitmap over the frame's extent, which is dilated by one cell
and pooled to blocks. The number of samples is chosen so that every voxel whose centre lies in the
band of the pixel it projects to is within one cell of a sample (half a pixel sideways plus half a
sample step along the ray), so no band voxel is ever missed (tests/test_fusion.py checks this by
brute force).

Per frame only those blocks are allocated and updated; every voxel of them is projected into the
depth map (nearest pixel, integer pixel centres as in :mod:`monoprior.geometry.camera`), exactly as
SimpleRecon's dense fuser does for its whole grid (docs/method.md §6.3):

* ``sdf = d_sampled - z_voxel``, ``tsdf = clamp(sdf / trunc, -1, 1)``;
* valid: ``z_voxel > 0``, ``sdf > -trunc``, ``d_sampled > 0``, ``z_voxel < max_depth``, weight > 0;
* ``weighting="simplerecon"``: ``conf = clamp(1 - (d - min_depth) / (max_depth - min_depth), 0, 1)^2``,
  ``w_new = conf * r / 100`` with ``r = 2 if conf < w_old else 5``; running average; the stored
  weight is ``min(w_old + w_new, 1)``;
* ``weighting="uniform"``: ``w_new = 1`` (Open3D / KinectFusion), weight capped at ``max_weight``.

Meshing uses :func:`skimage.measure.marching_cubes` with an observed-voxel mask that is eroded
over each cube's eight corners and shifted by one voxel (skimage reads the mask at the cube's
upper corner; see docs/method.md §9.4). Without that, a false wall appears one truncation
behind every surface, where observed voxels (tsdf = -1) meet unobserved ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

_KEY_BITS = 21  # block coordinates in [-2^20, 2^20) per axis
_KEY_OFF = 1 << (_KEY_BITS - 1)
_KEY_SPAN = 1 << _KEY_BITS


@dataclass
class TSDFConfig:
    """Options of :class:`TSDFFuser` (defaults: SimpleRecon's paper setting, 4 cm, 3 m)."""

    voxel_size: float = 0.04
    trunc_voxels: float = 3.0
    trunc_m: float | None = None  # overrides trunc_voxels when given
    max_depth: float = 3.0
    min_depth: float = 0.5  # only used by the SimpleRecon weight
    weighting: str = "simplerecon"  # or "uniform"
    max_weight: float = 100.0  # cap for "uniform" weighting
    with_color: bool = False
    block_size: int = 8
    alloc_stride: int = 1  # pixel stride when finding the blocks a frame touches
    device: str = "cpu"

    @property
    def trunc(self) -> float:
        return float(self.trunc_m) if self.trunc_m is not None else float(self.trunc_voxels) * self.voxel_size

    def validate(self) -> None:
        if self.voxel_size <= 0:
            raise ValueError(f"voxel_size must be > 0, got {self.voxel_size}")
        if self.trunc <= 0:
            raise ValueError(f"truncation must be > 0, got {self.trunc}")
        if self.max_depth <= 0:
            raise ValueError(f"max_depth must be > 0, got {self.max_depth}")
        if self.weighting == "simplerecon" and not self.min_depth < self.max_depth:
            raise ValueError(f"the SimpleRecon weight needs min_depth < max_depth, got {self.min_depth} and {self.max_depth}")
        if self.weighting not in ("simplerecon", "uniform"):
            raise ValueError(f"weighting must be 'simplerecon' or 'uniform', got {self.weighting!r}")
        if self.block_size < 2:
            raise ValueError("block_size must be >= 2")


def _as_tensor(x, dtype, device) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.detach().to(device=device, dtype=dtype)
    return torch.as_tensor(np.asarray(x), dtype=dtype, device=device)


def _squeeze_hw(depth: torch.Tensor) -> torch.Tensor:
    while depth.dim() > 2 and depth.shape[0] == 1:
        depth = depth[0]
    if depth.dim() != 2:
        raise ValueError(f"depth must be (H, W) (or with leading singleton dims), got {tuple(depth.shape)}")
    return depth


def _keys_from_coords(coords_n3: torch.Tensor) -> torch.Tensor:
    c = coords_n3.to(torch.int64) + _KEY_OFF
    return (c[:, 0] * _KEY_SPAN + c[:, 1]) * _KEY_SPAN + c[:, 2]


def _coords_from_keys(keys_n: torch.Tensor) -> torch.Tensor:
    z = keys_n % _KEY_SPAN
    y = (keys_n // _KEY_SPAN) % _KEY_SPAN
    x = keys_n // (_KEY_SPAN * _KEY_SPAN)
    return torch.stack([x, y, z], 1) - _KEY_OFF


class TSDFFuser:
    """Sparse voxel-block TSDF fusion; see the module docstring for the maths.

    ``TSDFFuser(voxel_size=0.04, trunc_voxels=3, max_depth=3.0, device="cpu")`` or
    ``TSDFFuser(config=TSDFConfig(...))``.
    """

    def __init__(self, config: TSDFConfig | None = None, **kwargs):
        if config is None:
            config = TSDFConfig(**kwargs)
        elif kwargs:
            raise TypeError("pass either a TSDFConfig or keyword options, not both")
        config.validate()
        self.cfg = config
        self.device = torch.device(config.device)
        bs = config.block_size
        self._nvox = bs**3
        # local voxel offsets inside a block, x slowest, z fastest: (bs^3, 3)
        g = torch.arange(bs, device=self.device)
        lx, ly, lz = torch.meshgrid(g, g, g, indexing="ij")
        self._local_n3 = torch.stack([lx.reshape(-1), ly.reshape(-1), lz.reshape(-1)], 1)
        self._n = 0
        cap = 64
        self._keys = torch.empty(cap, dtype=torch.int64, device=self.device)
        self._tsdf = torch.ones(cap, self._nvox, device=self.device)
        self._weight = torch.zeros(cap, self._nvox, device=self.device)
        self._color = torch.zeros(cap, self._nvox, 3, device=self.device) if config.with_color else None
        self._sorted_keys = torch.empty(0, dtype=torch.int64, device=self.device)
        self._sorted_idx = torch.empty(0, dtype=torch.int64, device=self.device)
        self.frames_integrated = 0

    # ------------------------------------------------------------------ storage
    @property
    def num_blocks(self) -> int:
        return self._n

    def block_coords(self) -> torch.Tensor:
        """Integer coordinates (N, 3) of the allocated blocks."""
        return _coords_from_keys(self._keys[: self._n])

    def _grow(self, need: int) -> None:
        cap = self._keys.shape[0]
        if need <= cap:
            return
        new_cap = max(need, 2 * cap)
        extra = new_cap - cap
        dev = self.device
        self._keys = torch.cat([self._keys, torch.empty(extra, dtype=torch.int64, device=dev)])
        self._tsdf = torch.cat([self._tsdf, torch.ones(extra, self._nvox, device=dev)])
        self._weight = torch.cat([self._weight, torch.zeros(extra, self._nvox, device=dev)])
        if self._color is not None:
            self._color = torch.cat([self._color, torch.zeros(extra, self._nvox, 3, device=dev)])

    def _lookup_or_allocate(self, keys: torch.Tensor) -> torch.Tensor:
        """Storage rows of the blocks with these (unique) keys, allocating missing ones."""
        if self._sorted_keys.numel() > 0:
            pos = torch.searchsorted(self._sorted_keys, keys).clamp(max=self._sorted_keys.numel() - 1)
            found = self._sorted_keys[pos] == keys
        else:
            pos = torch.zeros_like(keys)
            found = torch.zeros_like(keys, dtype=torch.bool)
        rows = torch.empty_like(keys)
        rows[found] = self._sorted_idx[pos[found]]
        new_keys = keys[~found]
        m = new_keys.numel()
        if m:
            self._grow(self._n + m)
            new_rows = torch.arange(self._n, self._n + m, device=self.device)
            self._keys[self._n : self._n + m] = new_keys
            rows[~found] = new_rows
            self._n += m
            self._sorted_keys, order = torch.sort(self._keys[: self._n])
            self._sorted_idx = order
        return rows

    # ------------------------------------------------------------------ integration
    def _touched_blocks(self, depth_hw, K_33, world_T_cam_44) -> torch.Tensor:
        """Unique linear keys of the blocks that the band [d - trunc, d + trunc] touches."""
        cfg = self.cfg
        s = max(1, int(cfg.alloc_stride))
        d_full = depth_hw[::s, ::s]
        w_s = d_full.shape[1]
        trunc = cfg.trunc
        sel = ((d_full > 0) & (d_full <= cfg.max_depth)).reshape(-1).nonzero().squeeze(1)
        if sel.numel() == 0:
            return torch.empty(0, dtype=torch.int64, device=self.device)
        d = torch.take(d_full, sel)
        uu = (sel % w_s).to(torch.float32) * s
        vv = torch.div(sel, w_s, rounding_mode="floor").to(torch.float32) * s
        fx, fy, cx, cy = K_33[0, 0], K_33[1, 1], K_33[0, 2], K_33[1, 2]
        rays_p3 = torch.stack([(uu - cx) / fx, (vv - cy) / fy, torch.ones_like(uu)], 1)
        dirs_p3 = rays_p3 @ world_T_cam_44[:3, :3].T  # world direction per unit of z-depth
        # longest ray (per unit z-depth) is at an image corner
        H, W = depth_hw.shape
        fxf, fyf, cxf, cyf = float(fx), float(fy), float(cx), float(cy)
        rx = max(abs(0 - cxf), abs(W - 1 - cxf)) / fxf
        ry = max(abs(0 - cyf), abs(H - 1 - cyf)) / fyf
        dir_len = math.sqrt(rx * rx + ry * ry + 1.0)
        vs = cfg.voxel_size
        # Samples along each pixel's band, ``step`` apart in z-depth. A voxel c in the band of the
        # pixel it projects to lies within R of some sample: half a (strided) pixel sideways
        # plus half a step along the ray. Every block holding a voxel centre within R (per axis)
        # of a sample is allocated, so no band voxel is ever missed.
        bs = cfg.block_size
        cell = bs // 2 if bs % 2 == 0 else bs
        per_block = bs // cell
        lateral = cfg.max_depth * 0.5 * s * math.sqrt(1.0 / float(fx) ** 2 + 1.0 / float(fy) ** 2)
        # fewest samples whose bound R stays within one cell (so a 1-cell dilation suffices)
        for n_steps in range(2, 64):
            step = 2 * trunc / (n_steps - 1)
            R = (lateral + 0.5 * step * dir_len) / vs + 1e-3  # voxels
            if R <= cell:
                break
        offs = torch.linspace(-trunc, trunc, n_steps, device=self.device)
        z_sp = (d[None, :] + offs[:, None]).clamp(min=1e-3)
        inv_vs = 1.0 / vs
        # Mark the cells (half-blocks) holding a sample on a small bitmap over the frame's extent,
        # dilate it by the cells within R, and pool it to blocks: no sort, few large-tensor ops.
        k = int(math.ceil(R / cell))
        tw = world_T_cam_44[:3, 3] * (inv_vs / cell)
        dv = dirs_p3 * (inv_vs / cell)
        cidx = []
        for ax in range(3):  # one contiguous tensor per axis; float maths (exact small integers)
            pa = torch.addcmul(tw[ax].expand_as(z_sp), z_sp, dv[:, ax].expand_as(z_sp)).reshape(-1)
            cidx.append(torch.floor(pa))
        lo = [int(math.floor((float(c.min()) - k) / per_block)) * per_block for c in cidx]
        ext = [int(float(c.max())) + k - l + 1 for c, l in zip(cidx, lo)]
        ext = [int(math.ceil(e / per_block)) * per_block for e in ext]
        ex, ey, ez = ext
        lin = ((cidx[0] - lo[0]) * ey + (cidx[1] - lo[1])) * ez + (cidx[2] - lo[2])
        occ = torch.zeros(ex * ey * ez, dtype=torch.float32, device=self.device)
        occ[lin.to(torch.int64)] = 1.0
        occ = occ.view(1, 1, ex, ey, ez)
        if k > 0:
            occ = torch.nn.functional.max_pool3d(occ, 2 * k + 1, stride=1, padding=k)
        if per_block > 1:
            occ = torch.nn.functional.max_pool3d(occ, per_block, stride=per_block)
        nz = occ[0, 0].nonzero()
        coords = nz + torch.tensor([l // per_block for l in lo], device=self.device, dtype=torch.int64)
        return _keys_from_coords(coords)

    @torch.no_grad()
    def integrate(self, depth_hw, K_33, world_T_cam_44, color_hw3=None) -> None:
        """Fuse one depth map (metres; NaN, 0 or negative = invalid) seen from ``world_T_cam_44``.

        ``K_33`` are the intrinsics at the depth map's resolution (integer pixel centres; a 4x4 K
        is accepted). ``color_hw3`` (uint8 or float in [0, 1]) at the same resolution is fused when
        the fuser was built ``with_color=True``.
        """
        cfg = self.cfg
        dev = self.device
        depth = _squeeze_hw(_as_tensor(depth_hw, torch.float32, dev))
        depth = torch.where(torch.isfinite(depth) & (depth > 0), depth, torch.zeros_like(depth))
        K = _as_tensor(K_33, torch.float64, dev)[:3, :3]
        world_T_cam = _as_tensor(world_T_cam_44, torch.float64, dev)
        if world_T_cam.shape != (4, 4):
            raise ValueError(f"world_T_cam must be 4x4, got {tuple(world_T_cam.shape)}")
        if not bool(torch.isfinite(world_T_cam).all()):
            raise ValueError("world_T_cam contains non-finite values")
        h, w = depth.shape
        K32 = K.to(torch.float32)
        keys = self._touched_blocks(depth, K32, world_T_cam.to(torch.float32))
        self.frames_integrated += 1
        if keys.numel() == 0:
            return
        rows = self._lookup_or_allocate(keys)
        coords = _coords_from_keys(keys)  # (M, 3)

        # camera-frame voxel centres: R (origin_block + local) * vs + t, split to save work
        cam_T_world = torch.linalg.inv(world_T_cam)
        R = cam_T_world[:3, :3]
        t = cam_T_world[:3, 3]
        vs = cfg.voxel_size
        blk_origin_m3 = (coords.to(torch.float64) * (cfg.block_size * vs)) @ R.T + t  # (M, 3) f64
        local_n3 = (self._local_n3.to(torch.float64) * vs) @ R.T  # (V, 3)
        blk_origin_m3 = blk_origin_m3.to(torch.float32)
        local_n3 = local_n3.to(torch.float32)
        x = blk_origin_m3[:, 0:1] + local_n3[None, :, 0]
        y = blk_origin_m3[:, 1:2] + local_n3[None, :, 1]
        z = blk_origin_m3[:, 2:3] + local_n3[None, :, 2]  # (M, V)
        fx, fy, cx, cy = (float(K32[0, 0]), float(K32[1, 1]), float(K32[0, 2]), float(K32[1, 2]))
        inv_z = 1.0 / z.clamp(min=1e-6)
        u = torch.round(x * inv_z * fx + cx)
        v = torch.round(y * inv_z * fy + cy)
        inside = (z > 0) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1) & (z < cfg.max_depth)
        pix = (v.clamp(0, h - 1) * w + u.clamp(0, w - 1)).to(torch.int64)
        d = torch.take(depth, pix)
        trunc = cfg.trunc
        sdf = d - z
        valid = inside & (d > 0) & (sdf > -trunc)
        if cfg.weighting == "simplerecon":
            valid &= d < cfg.max_depth  # its confidence (below) is 0 from max_depth on
        else:
            valid &= d <= cfg.max_depth
        # only the voxels that change: gathered from, and written back into, the flat storage
        flat = valid.reshape(-1).nonzero().squeeze(1)
        if flat.numel() == 0:
            return
        nvox = self._nvox
        lin = rows[flat // nvox] * nvox + flat % nvox
        d, tsdf_new = d.reshape(-1)[flat], (sdf.reshape(-1)[flat] / trunc).clamp(-1.0, 1.0)
        tsdf_s, weight_s = self._tsdf.view(-1), self._weight.view(-1)
        w_old, t_old = weight_s[lin], tsdf_s[lin]
        if cfg.weighting == "simplerecon":
            conf = (1.0 - (d - cfg.min_depth) / (cfg.max_depth - cfg.min_depth)).clamp(0.0, 1.0) ** 2
            w_new = conf * torch.where(conf < w_old, 2.0, 5.0) / 100.0
            w_sum = w_old + w_new
            w_store = w_sum.clamp(max=1.0)
        else:
            w_new = torch.ones_like(w_old)
            w_sum = w_old + w_new
            w_store = w_sum.clamp(max=cfg.max_weight)
        tsdf_s[lin] = (t_old * w_old + tsdf_new * w_new) / w_sum
        weight_s[lin] = w_store
        if self._color is not None and color_hw3 is not None:
            col = _as_tensor(color_hw3, torch.float32, dev)
            if col.shape[:2] != (h, w):
                raise ValueError(f"colour {tuple(col.shape)} does not match depth {(h, w)}")
            if isinstance(color_hw3, np.ndarray) and color_hw3.dtype == np.uint8 or (
                isinstance(color_hw3, torch.Tensor) and color_hw3.dtype == torch.uint8
            ):
                col = col / 255.0
            c_new = col.reshape(-1, 3)[pix.reshape(-1)[flat]]  # (n, 3)
            color_s = self._color.view(-1, 3)
            c_old = color_s[lin]
            color_s[lin] = (c_old * w_old[:, None] + c_new * w_new[:, None]) / w_sum[:, None]

    # ------------------------------------------------------------------ extraction
    def dense_grid(self, weight_threshold: float = 0.0, block_x_range: tuple[int, int] | None = None):
        """Dense copy of the allocated region: (tsdf, observed, colour or None, origin_voxel_index).

        ``observed`` is ``weight > weight_threshold``; arrays are numpy, indexed [x, y, z];
        unallocated voxels read tsdf 1, unobserved. ``block_x_range=(bx0, bx1)`` restricts the copy
        to blocks with x coordinate in [bx0, bx1] (the grid then starts at block bx0).
        """
        n = self._n
        if n == 0:
            return None
        bs = self.cfg.block_size
        coords = self.block_coords()
        lo = coords.min(0).values
        hi = coords.max(0).values
        rows = torch.arange(n, device=self.device)
        if block_x_range is not None:
            bx0, bx1 = int(block_x_range[0]), int(block_x_range[1])
            keep = (coords[:, 0] >= bx0) & (coords[:, 0] <= bx1)
            coords, rows = coords[keep], rows[keep]
            lo = lo.clone()
            hi = hi.clone()
            lo[0], hi[0] = bx0, bx1
        ext = hi - lo + 1
        nb = int(ext[0] * ext[1] * ext[2])
        local = coords - lo
        lin = (local[:, 0] * ext[1] + local[:, 1]) * ext[2] + local[:, 2]
        ex, ey, ez = (int(e) for e in ext)

        def scatter(values_nv, fill, channels=None):
            shape = (nb, self._nvox) if channels is None else (nb, self._nvox, channels)
            out = torch.full(shape, fill, dtype=values_nv.dtype, device=self.device)
            out[lin] = values_nv
            if channels is None:
                out = out.view(ex, ey, ez, bs, bs, bs).permute(0, 3, 1, 4, 2, 5).reshape(ex * bs, ey * bs, ez * bs)
            else:
                out = (
                    out.view(ex, ey, ez, bs, bs, bs, channels)
                    .permute(0, 3, 1, 4, 2, 5, 6)
                    .reshape(ex * bs, ey * bs, ez * bs, channels)
                )
            return out.cpu().numpy()

        tsdf = scatter(self._tsdf[rows], 1.0)
        observed = scatter(self._weight[rows] > weight_threshold, False)
        color = scatter(self._color[rows], 0.0, 3) if self._color is not None else None
        origin = (lo * bs).cpu().numpy()
        return tsdf, observed, color, origin

    def extract_mesh(self, weight_threshold: float = 0.0, max_chunk_voxels: int = 16_000_000):
        """Marching-cubes mesh of the zero level set (trimesh.Trimesh, world metres).

        Only cubes whose eight corners are all observed (``weight > weight_threshold``) are meshed.
        Faces are oriented so that normals point into free space (towards the cameras). Large
        volumes are meshed in slabs along x of at most ``max_chunk_voxels`` voxels (bounded
        memory); vertices on the slab faces are merged.
        """
        import trimesh

        if self._n == 0:
            return _empty_mesh()
        bs = self.cfg.block_size
        coords = self.block_coords()
        lo = coords.min(0).values.tolist()
        hi = coords.max(0).values.tolist()
        slab = (hi[1] - lo[1] + 1) * (hi[2] - lo[2] + 1) * bs**3  # voxels per block-x layer
        per_chunk = max(1, int(max_chunk_voxels) // max(1, slab) - 1)
        if hi[0] - lo[0] + 1 <= per_chunk + 1:
            tsdf, observed, color, origin = self.dense_grid(weight_threshold)
            return mesh_from_grid(tsdf, observed, origin, self.cfg.voxel_size, color)
        parts = []
        for bx0 in range(lo[0], hi[0] + 1, per_chunk):
            bx1 = min(bx0 + per_chunk - 1, hi[0])
            last = bx1 == hi[0]
            # one more block layer so the cubes at the slab's upper x face have their corners
            tsdf, observed, color, origin = self.dense_grid(weight_threshold, (bx0, bx1 if last else bx1 + 1))
            if not last:
                nx = (bx1 - bx0 + 1) * bs + 1
                tsdf, observed = tsdf[:nx], observed[:nx]
                color = color[:nx] if color is not None else None
            m = mesh_from_grid(tsdf, observed, origin, self.cfg.voxel_size, color)
            if len(m.faces):
                parts.append(m)
        if not parts:
            return _empty_mesh()
        mesh = trimesh.util.concatenate(parts) if len(parts) > 1 else parts[0]
        mesh.merge_vertices()
        return mesh


def _empty_mesh():
    import trimesh

    return trimesh.Trimesh(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3), dtype=np.int64), process=False)


def cube_mask(observed_xyz: np.ndarray) -> np.ndarray:
    """Mask for ``skimage.measure.marching_cubes``: True at (i+1, j+1, k+1) iff the cube with lower
    corner (i, j, k) has all eight corners observed (skimage reads the mask at the upper corner)."""
    o = observed_xyz
    all8 = (
        o[:-1, :-1, :-1]
        & o[1:, :-1, :-1]
        & o[:-1, 1:, :-1]
        & o[:-1, :-1, 1:]
        & o[1:, 1:, :-1]
        & o[1:, :-1, 1:]
        & o[:-1, 1:, 1:]
        & o[1:, 1:, 1:]
    )
    mask = np.zeros_like(o)
    mask[1:, 1:, 1:] = all8
    return mask


def mesh_from_grid(tsdf_xyz, observed_xyz, origin_voxel, voxel_size, color_xyz3=None, mask_mode: str = "eroded"):
    """Mesh a dense TSDF grid (voxel (i, j, k) at ``(origin + (i, j, k)) * voxel_size``).

    ``mask_mode="naive"`` passes the observed mask to skimage unchanged; it exists only to show
    (in tests) the false wall that the default ``"eroded"`` mask avoids.
    """
    import trimesh
    from skimage.measure import marching_cubes

    if min(tsdf_xyz.shape) < 2:
        return _empty_mesh()
    if mask_mode == "eroded":
        mask = cube_mask(observed_xyz)
    elif mask_mode == "naive":
        mask = observed_xyz.copy()
    else:
        raise ValueError(f"mask_mode must be 'eroded' or 'naive', got {mask_mode!r}")
    if not mask.any():
        return _empty_mesh()
    vol = np.where(observed_xyz, tsdf_xyz, 1.0).astype(np.float32)
    if not (vol.min() <= 0 <= vol.max()):
        return _empty_mesh()
    try:
        verts, faces, _normals, _ = marching_cubes(vol, level=0.0, mask=mask, allow_degenerate=False)
    except (ValueError, RuntimeError):
        return _empty_mesh()
    if len(faces) == 0:
        return _empty_mesh()
    # skimage's default "descent" orientation makes face normals point towards larger values, i.e.
    # into free space (positive TSDF), which faces the cameras.
    vcol = None
    if color_xyz3 is not None:
        idx = np.clip(np.round(verts).astype(np.int64), 0, np.array(tsdf_xyz.shape) - 1)
        rgb = color_xyz3[idx[:, 0], idx[:, 1], idx[:, 2]]
        vcol = np.concatenate([np.clip(rgb * 255.0 + 0.5, 0, 255), np.full((len(rgb), 1), 255)], 1).astype(np.uint8)
    verts_w = (verts + np.asarray(origin_voxel, dtype=np.float64)[None]) * voxel_size
    return trimesh.Trimesh(vertices=verts_w, faces=faces, vertex_colors=vcol, process=False)
