"""SimpleRecon's feature volume: metadata over D planes and a per-pixel MLP giving matching scores.

One builder (:meth:`FeatureVolume.build_metadata`) makes the (B, 26 S + 20, Dc, H, W) metadata
vectors for any chunk of Dc planes. The *lean* path calls it plane by plane, the *fast* path once for
all planes, *auto* with the largest chunk that fits ``memory_mb``; all give the same numbers.

Channel order (S sources, C feature channels; 202 for S = 7, C = 16), SimpleRecon's order:
visual [ref C, src_1 C, ..., src_S C] | mask S | source depths S | plane depth 1 | dot products S |
ray-angle cosines S | rays: ref unit ray 3, unit rays from each source centre 3 S | pose distance:
combined S, R-measure S, t-measure S.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from monoprior.geometry import camera_rays, pixels_to_grid_sample, pose_distance, project_plane_points, unit_vectors

from .layers import ChannelMLP, channel_matmul, channel_matmul_add_


class CostVolumeGeometry:
    """Per-forward quantities shared by every plane chunk (computed once, in fp32)."""

    def __init__(self, src_T_ref_bs44, invK_ref_b44, src_K_bs44, height, width):
        b, s = src_T_ref_bs44.shape[:2]
        self.b, self.s, self.h, self.w = b, s, height, width
        self.src_T_ref = src_T_ref_bs44.float()
        self.invK_ref = invK_ref_b44.float()
        self.src_K = src_K_bs44.float()
        # ref pixel rays K^-1 [u, v, 1] (z = 1; the project's pixel grid), (B, 3, H, W), and their unit version
        self.rays_b3hw = camera_rays(height, width, self.invK_ref, normalise=False)
        self.ray_norm2_b1hw = (self.rays_b3hw * self.rays_b3hw).sum(1, keepdim=True)
        self.unit_rays_b3hw = unit_vectors(self.rays_b3hw)
        # source camera centres in the reference frame: ref_T_src translation = -R^T t
        R = self.src_T_ref[..., :3, :3]
        t = self.src_T_ref[..., :3, 3:4]
        self.src_centres_bs3 = (-R.transpose(-1, -2) @ t)[..., 0]
        comb, r_m, t_m = pose_distance(self.src_T_ref)  # (B, S) each
        self.pose_bs3 = torch.stack([comb, r_m, t_m], -1)


class FeatureVolume(nn.Module):
    """Matching scores ``s_k(p) = MLP(metadata_k(p))`` for every plane k: (B, D, H, W), higher = better."""

    def __init__(self, num_sources: int, feat_dim: int, mlp_channels: tuple[int, ...], path: str = "auto", memory_mb: float = 768.0):
        super().__init__()
        self.num_sources = num_sources
        self.feat_dim = feat_dim
        self.in_channels = mlp_channels[0]
        self.mlp = ChannelMLP(mlp_channels)
        self.path = path
        self.memory_mb = memory_mb

    # ------------------------------------------------------------------------------------------
    def metadata_parts(self, ref_feats_bchw, src_feats_bschw, depths_bd, geo: CostVolumeGeometry) -> list:
        """The metadata of a chunk of planes ``depths_bd`` (B, Dc) as (name, tensor) pairs in SimpleRecon's
        channel order. Plane-invariant parts (ref features, ref rays: (B, n, 1, H, W); pose distances:
        (B, 3S, 1, 1, 1)) are not expanded; the others are (B, n, Dc, H, W)."""
        b, s, c, h, w = src_feats_bschw.shape
        dc = depths_bd.shape[1]
        dt = ref_feats_bchw.dtype
        with torch.autocast(device_type=depths_bd.device.type, enabled=False):
            depths = depths_bd.float()
            pix, z = project_plane_points(
                depths.repeat_interleave(s, 0),
                geo.invK_ref.repeat_interleave(s, 0),
                geo.src_K.reshape(b * s, 4, 4),
                geo.src_T_ref.reshape(b * s, 4, 4),
                h,
                w,
            )  # (BS, Dc, 2, H, W), (BS, Dc, 1, H, W)
            grid = pixels_to_grid_sample(pix.permute(0, 2, 1, 3, 4).reshape(b * s, 2, dc * h, w), h, w)
            mask = (z[:, :, 0] > 0).reshape(b, s, dc, h, w)
            src_depth = (z[:, :, 0].reshape(b, s, dc, h, w)) * mask
            # Unit rays from each source centre c_s to the plane points P = d r (reference frame, r = K^-1 p):
            # |P - c|^2 = d^2 |r|^2 - 2 d r.c + |c|^2 from per-pixel scalars, without a 3-vector norm pass.
            cen = geo.src_centres_bs3  # (B, S, 3)
            d5 = depths[:, None, :, None, None]  # (B, 1, Dc, 1, 1)
            r_dot_c = torch.einsum("bkhw,bsk->bshw", geo.rays_b3hw, cen)[:, :, None]  # (B, S, 1, H, W)
            rr = geo.ray_norm2_b1hw[:, :, None]  # (B, 1, 1, H, W)
            cc = (cen * cen).sum(-1)[:, :, None, None, None]  # (B, S, 1, 1, 1)
            inv_len = torch.rsqrt((d5 * d5 * rr - 2.0 * d5 * r_dot_c + cc).clamp(min=1e-12))  # (B, S, Dc, H, W)
            src_rays = (
                geo.rays_b3hw[:, None, :, None] * (d5 * inv_len)[:, :, None] - cen[:, :, :, None, None, None] * inv_len[:, :, None]
            )  # (B, S, 3, Dc, H, W)
            # cos(ref ray, source ray) = (d |r| - c . r / |r|) / |P - c|
            rn = torch.sqrt(rr)
            ray_cos = (d5 * rn - r_dot_c / rn) * inv_len  # (B, S, Dc, H, W)
            # sampling coordinates stay fp32 (a bf16 grid would be off by a third of a pixel at 128 px)
            warped = F.grid_sample(
                src_feats_bschw.reshape(b * s, c, h, w).float(), grid, mode="bilinear", padding_mode="zeros", align_corners=False
            ).reshape(b, s, c, dc, h, w).to(dt)
        maskf = mask.to(dt)
        # dot products <F_t, warped F_s> over channels, accumulated channel by channel (no (B,S,C,Dc,H,W) temporary)
        dots = torch.zeros(b, s, dc, h, w, dtype=warped.dtype, device=warped.device)
        for i in range(c):
            dots.addcmul_(warped[:, :, i], ref_feats_bchw[:, None, i, None])
        dots = dots * maskf  # (B, S, Dc, H, W)
        return [
            ("ref_feats", ref_feats_bchw[:, :, None]),
            ("warped", warped.reshape(b, s * c, dc, h, w)),
            ("mask", maskf),
            ("src_depth", src_depth.to(dt)),
            ("plane", depths.to(dt)[:, None, :, None, None].expand(b, 1, dc, h, w)),
            ("dot", dots),
            ("ray_cos", ray_cos.to(dt)),
            ("ref_ray", geo.unit_rays_b3hw.to(dt)[:, :, None]),
            ("src_rays", src_rays.to(dt).reshape(b, s * 3, dc, h, w)),
            ("pose", geo.pose_bs3.to(dt).permute(0, 2, 1).reshape(b, 3 * s, 1, 1, 1)),
        ]

    def build_metadata(self, ref_feats_bchw, src_feats_bschw, depths_bd, geo: CostVolumeGeometry) -> torch.Tensor:
        """Metadata vectors for a chunk of planes ``depths_bd`` (B, Dc): (B, 26 S + 20, Dc, H, W)."""
        parts = self.metadata_parts(ref_feats_bchw, src_feats_bschw, depths_bd, geo)
        b, _, dc, h, w = parts[1][1].shape
        return torch.cat([p.expand(b, p.shape[1], dc, h, w) for _, p in parts], 1)

    def _scores(self, parts) -> torch.Tensor:
        """The MLP on the metadata without concatenating it: the first (linear) layer is applied part
        by part, W x = sum_i W_i x_i, and plane-invariant parts are multiplied once, not per plane.
        Equal to ``self.mlp(build_metadata(...))`` up to float rounding (tested)."""
        lin = self.mlp.layers[0]
        b, _, dc, h, w = parts[1][1].shape
        offs, o = {}, 0
        for name, p in parts:
            offs[name] = (o, o + p.shape[1])
            o += p.shape[1]
        W = lin.weight
        cols = lambda names: torch.cat([W[:, offs[n][0] : offs[n][1]] for n in names], 1)  # noqa: E731
        pd = dict(parts)
        # plane-invariant: (B, hidden, 1, H, W)
        inv = torch.cat([pd["ref_feats"], pd["ref_ray"]], 1).flatten(2)  # (B, C+3, HW)
        h_inv = channel_matmul(cols(["ref_feats", "ref_ray"]), inv)  # (B, hid, HW)
        h_pose = channel_matmul(cols(["pose"]), pd["pose"].flatten(1)[..., None])  # (B, hid, 1)
        h_inv = h_inv + h_pose + lin.bias.to(inv.dtype)[None, :, None]
        small_names = ["mask", "src_depth", "plane", "dot", "ray_cos", "src_rays"]
        small = torch.cat([pd[n] for n in small_names], 1).flatten(2)  # (B, k, Dc HW)
        # start from the plane-invariant term (bias included), then accumulate the per-plane GEMMs in place
        h1 = h_inv[:, :, None].repeat(1, 1, dc, 1).view(b, h_inv.shape[1], dc * h * w)  # a fresh copy
        channel_matmul_add_(h1, cols(["warped"]), pd["warped"].flatten(2))
        channel_matmul_add_(h1, cols(small_names), small)
        return self.mlp.forward_hidden(h1.view(b, -1, dc, h, w))[:, 0]

    def chunk_size(self, b: int, h: int, w: int, num_planes: int, device: torch.device | None = None) -> int:
        """Planes per metadata chunk: 1 (lean), D (fast) or the most that fit the memory budget (auto)."""
        if self.path == "lean":
            return 1
        if self.path == "fast":
            return num_planes
        hidden = sum(self.mlp.layers[i].out_features for i in range(len(self.mlp.layers)))
        per_plane = b * h * w * 4 * (2 * self.in_channels + hidden + 3 * self.num_sources * (self.feat_dim + 12))
        budget = self.memory_mb * 2**20
        if device is not None and device.type == "cpu":
            # never plan for more than a quarter of the memory the machine has free right now
            try:
                import psutil

                budget = min(budget, psutil.virtual_memory().available / 4)
            except Exception:  # noqa: BLE001 - psutil missing or unsupported: keep the configured budget
                pass
        return int(max(1, min(num_planes, math.floor(budget / per_plane))))

    def forward(self, ref_feats_bchw, src_feats_bschw, depths_bd, geo: CostVolumeGeometry) -> torch.Tensor:
        b, d = depths_bd.shape
        h, w = ref_feats_bchw.shape[-2:]
        step = self.chunk_size(b, h, w, d, ref_feats_bchw.device)
        scores = []
        for k0 in range(0, d, step):
            parts = self.metadata_parts(ref_feats_bchw, src_feats_bschw, depths_bd[:, k0 : k0 + step], geo)
            scores.append(self._scores(parts))  # (B, Dc, H, W)
        return torch.cat(scores, 1)
