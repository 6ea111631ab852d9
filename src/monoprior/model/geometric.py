"""A training-free geometric depth estimator: a drop-in for the MPF network with no weights.

Per keyframe tuple (the same tuples, poses and log-spaced depth planes as the network):

1. **Features**: the grey image at the matching resolution (half the input size, the network's s0
   output size), computed once per frame (:meth:`compute_matching_features`).
2. **Plane sweep + ZNCC**: every source is warped onto every plane with the project's plane-sweep
   geometry (:func:`monoprior.geometry.plane_sweep_warp`); the zero-mean normalised cross-correlation
   over a ``zncc_window`` box comes from box sums (:func:`monoprior.geometry.window_zncc`): means,
   second moments and the cross moment, no Python loop over pixels or planes.
3. **Sources**: per plane and pixel the mean of the best ``best_k`` valid sources (robust to
   occlusion and to sources that do not see the pixel).
4. **Edge-aware aggregation**: a guided filter of every plane's score with the reference grey
   image as guide (``kornia.filters.guided_blur``).
5. **Sub-plane refinement**: a parabola through the scores around the best plane
   (:func:`monoprior.geometry.subplane_argmax`).
6. **Confidence**: the peak ratio. With costs ``c = (1 - score) / 2``, ``c1`` the best and ``c2``
   the best outside the best plane's neighbours (|k - k*| > 1), ``confidence = 1 - c1 / c2`` in
   [0, 1]. A match is kept where confidence >= ``min_confidence``, its score >= ``min_score``, the
   reference window has texture (grey std >= ``min_texture_std``) and >= ``min_sources`` sources
   saw the pixel at the chosen depth.
7. **Holes** (pixels without a kept match): from the prior (``prior_depth_b1hw``, when the batch has
   it) scaled to the kept matches. The frame's scale is the median ratio matched depth / prior depth
   over the kept matches (1 when fewer than ``min_scale_pixels`` of them have a prior value).
   ``prior_scale="frame"`` uses it everywhere; ``"local"`` (default) uses per pixel the mean log ratio
   of the kept matches in a ``prior_scale_window`` box, shrunk towards the frame's log scale by
   ``prior_scale_shrink`` pseudo-matches (so the frame's scale where no match is near), which also
   corrects the prior's low-frequency shape errors. Without a prior, or where the prior has no value:
   ``fill="pushpull"`` fills each hole with the mean log depth of the kept matches of the finest
   pyramid cell (factor 2 per level) that contains any; ``fill="none"`` leaves it 0 (no depth).

Outputs follow the network's key contract (docs/interfaces.md): ``depth_pred_s{i}_b1hw`` and
``log_depth_pred_s{i}_b1hw`` (s0 at 1/2 input resolution, s1-s3 by 2x2 averaging of log depth),
``cost_volume_bdhw`` (= ``fused_cost_volume_bdhw``, the aggregated ZNCC score, higher = better, at s0),
``depth_planes_bdhw``, plus ``confidence_b1hw`` (peak-ratio confidence), ``match_mask_b1hw`` (kept
matches, float 0/1), ``matched_depth_b1hw`` (refined winner everywhere, before filling) and
``prior_scale_b`` (the per-frame prior scale; NaN without a prior); with ``source_offsets`` (the hybrid's sweep)
also ``source_log_offsets_bs`` (per source, the median log ratio of its own matches to the combined ones:
:meth:`GeometricDepthModel.source_log_offsets`) and ``scale_spread_b`` (their root mean square: how far the
sources disagree, a pose-consistency check).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from monoprior.geometry import (
    box_sum,
    resize_nearest,
    invert_intrinsics,
    invert_pose,
    log_depth_planes,
    plane_sweep_warp,
    relative_pose,
    resize_intrinsics,
    subplane_argmax,
    window_mean_var,
    window_zncc,
)

from .mpf import _section

FILL_MODES = ("pushpull", "none")
SOURCE_OFFSET_WINDOW = 0.4
"""a source's match counts towards its offset only within this log ratio (x1.5) of the combined match:
beyond it, a wrong peak, not a shifted one"""


def scale_spread(offsets_bs: torch.Tensor) -> torch.Tensor:
    """``(B,)`` the root mean square of the sources' log offsets (:meth:`GeometricDepthModel.source_log_offsets`,
    NaN ones left out): 0 when every source's matches agree; NaN when no source has an offset."""
    ok = torch.isfinite(offsets_bs)
    sq = torch.where(ok, offsets_bs, torch.zeros_like(offsets_bs)) ** 2
    n = ok.sum(1)
    return torch.where(n > 0, torch.sqrt(sq.sum(1) / n.clamp(min=1)), torch.full_like(sq[:, 0], math.nan))


@dataclass(frozen=True)
class GeometricConfig:
    """Settings of :class:`GeometricDepthModel` (no trainable weights). Tuned on synthetic rooms and
    the first 75 % of ICL-NUIM kt2 only (see docs/geometric.md)."""

    name: str = "geometric"
    """the estimator's name in tables and run.json"""
    image_width: int = 256
    """input width (as the network's: the online estimator resizes frames to it); matching and the s0
    output run at half of it"""
    image_height: int = 192
    """input height (as image_width)"""
    num_sources: int = 7
    """source frames per keyframe"""
    num_depth_planes: int = 32
    """depth hypotheses (as the lite network's)"""
    min_depth: float = 0.25
    """nearest plane, metres"""
    max_depth: float = 5.0
    """farthest plane, metres"""
    zncc_window: int = 7
    """odd box side of the ZNCC window, pixels at the matching resolution"""
    zncc_eps: float = 1e-4
    """added to each window variance (grey in [0, 1])"""
    best_k: int = 3
    """sources averaged per plane and pixel (the best-matching ones)"""
    guided_window: int = 9
    """odd box side of the guided filter; 0 or 1 = no aggregation"""
    guided_eps: float = 1e-3
    """guided filter regularisation (grey variance units)"""
    min_confidence: float = 0.05
    """peak-ratio confidence to keep a match"""
    min_score: float = 0.3
    """aggregated ZNCC to keep a match"""
    min_texture_std: float = 0.01
    """grey std in the ZNCC window to keep a match"""
    min_sources: int = 2
    """sources that see the pixel at the chosen depth"""
    min_scale_pixels: int = 50
    """kept matches with a prior value needed to scale the prior"""
    prior_scale: str = "local"
    """"frame": one prior scale per frame (the median ratio); "local": per pixel, the kept matches' mean
    log ratio in a prior_scale_window box, shrunk towards the frame's"""
    prior_scale_window: int = 31
    """box side of the local prior scale, pixels at s0"""
    prior_scale_shrink: float = 20.0
    """pseudo-matches at the frame's scale the local scale is shrunk with"""
    fill: str = "pushpull"
    """holes without a prior value: "pushpull" or "none" (0 = no depth)"""

    def __post_init__(self):
        problems = []
        if self.image_width <= 0 or self.image_height <= 0 or self.image_width % 16 or self.image_height % 16:
            problems.append(f"image size {self.image_width}x{self.image_height} must be positive multiples of 16 (s3 output)")
        if self.num_sources < 1:
            problems.append("num_sources must be >= 1")
        if self.num_depth_planes < 4:
            problems.append("num_depth_planes must be >= 4")
        if not (0 < self.min_depth < self.max_depth):
            problems.append(f"depth range must satisfy 0 < min_depth < max_depth, got {self.min_depth}, {self.max_depth}")
        for k in ("zncc_window", "guided_window"):
            v = getattr(self, k)
            if v < 0 or (v > 1 and v % 2 == 0) or (k == "zncc_window" and v < 3):
                problems.append(f"{k} must be odd (zncc_window >= 3), got {v}")
        if not 1 <= self.best_k:
            problems.append("best_k must be >= 1")
        if self.prior_scale not in ("frame", "local"):
            problems.append(f"prior_scale must be 'frame' or 'local', got {self.prior_scale!r}")
        if self.prior_scale_window < 1 or self.prior_scale_window % 2 == 0 or self.prior_scale_shrink <= 0:
            problems.append("prior_scale_window must be odd and prior_scale_shrink positive")
        if self.fill not in FILL_MODES:
            problems.append(f"fill must be one of {', '.join(FILL_MODES)}, got {self.fill!r}")
        if problems:
            raise ValueError("invalid GeometricConfig: " + "; ".join(problems))

    @property
    def ablation(self) -> str:
        """Shown where the network's Table 6 row is: this is no row of it."""
        return "training-free"

    @property
    def prior_fusion(self) -> bool:
        """It uses a prior when the batch has one (to fill holes), never needs one."""
        return False


def geometric_config_from_dict(d: dict) -> GeometricConfig:
    """A :class:`GeometricConfig` from a JSON-like dict (:func:`monoprior.config.from_dict`); unknown keys
    and wrong types raise a ConfigError (a ValueError) naming the field."""
    from monoprior.config import from_dict

    return from_dict(GeometricConfig, d, "geometric")


def pushpull_fill(value_b1hw: torch.Tensor, mask_b1hw: torch.Tensor) -> torch.Tensor:
    """Fill pixels outside ``mask`` with the mean of the masked values of the finest enclosing pyramid
    cell (2x2 cells per level, as many levels as needed) that contains any; masked pixels keep their
    value. Pixels of an image without any masked value stay 0."""
    m = mask_b1hw.to(value_b1hw.dtype)
    sums = [value_b1hw * m]
    cnts = [m]
    while min(sums[-1].shape[-2:]) > 1:
        sums.append(F.avg_pool2d(sums[-1], 2, ceil_mode=True) * 4)
        cnts.append(F.avg_pool2d(cnts[-1], 2, ceil_mode=True) * 4)
    # pull: from coarse to fine, a cell without samples takes its parent's mean
    mean = sums[-1] / cnts[-1].clamp(min=1e-12)
    have = cnts[-1] > 0
    for s, c in zip(reversed(sums[:-1]), reversed(cnts[:-1])):
        up = resize_nearest(mean, s.shape[-2:])
        up_have = resize_nearest(have.to(s.dtype), s.shape[-2:]) > 0
        own = c > 0
        mean = torch.where(own, s / c.clamp(min=1e-12), up)
        have = own | up_have
    return torch.where(have, mean, torch.zeros_like(mean))


def depth_pyramid(depth_b1hw: torch.Tensor, scales: int = 4) -> dict:
    """The network's output keys for a depth map (0 = none) at s0: ``depth_pred_s{i}_b1hw`` and
    ``log_depth_pred_s{i}_b1hw``, s_i the geometric mean over 2^i x 2^i blocks (0 where a block has a
    pixel without depth)."""
    out = {}
    log_depth = torch.log(depth_b1hw.clamp(min=1e-6))
    for i in range(scales):
        if i:
            ld = F.avg_pool2d(log_depth, 2**i)
            has = F.avg_pool2d((depth_b1hw > 0).to(depth_b1hw.dtype), 2**i) > 0.999
            di = torch.where(has, torch.exp(ld), torch.zeros_like(ld))
        else:
            ld, di = log_depth, depth_b1hw
        out[f"log_depth_pred_s{i}_b1hw"] = ld
        out[f"depth_pred_s{i}_b1hw"] = di
    return out


class GeometricDepthModel(nn.Module):
    """Plane-sweep ZNCC stereo over the keyframe tuple (module docstring); no trainable weights.

    Same interface as :class:`monoprior.model.MPFModel` where the online estimator uses it:
    ``cfg``, ``compute_matching_features(images_n3hw)`` and ``forward(batch, timings=None)``.
    """

    def __init__(self, cfg: GeometricConfig | None = None, source_offsets: bool = False):
        super().__init__()
        self.cfg = cfg = cfg or GeometricConfig()
        # also measure each source's agreement (source_log_offsets_bs, scale_spread_b): the hybrid asks for it
        self.source_offsets = bool(source_offsets)
        self.register_buffer("depth_planes_d", log_depth_planes(cfg.min_depth, cfg.max_depth, cfg.num_depth_planes), persistent=False)

    @property
    def match_size(self) -> tuple[int, int]:
        """(height, width) of the matching grid and of the s0 output."""
        return self.cfg.image_height // 2, self.cfg.image_width // 2

    def compute_matching_features(self, images_n3hw: torch.Tensor) -> torch.Tensor:
        """Grey images minus 0.5 at the matching resolution, (N, 1, h, w); cache these per frame online."""
        h, w = images_n3hw.shape[-2:]
        if (w, h) != (self.cfg.image_width, self.cfg.image_height):
            raise ValueError(f"images are {w}x{h}, but the geometric config expects {self.cfg.image_width}x{self.cfg.image_height}")
        from kornia.color import rgb_to_grayscale  # kornia is imported lazily (CLI start-up time)

        g = rgb_to_grayscale(images_n3hw.float()) - 0.5  # centred: the box sums' float32 cancellation stays small
        return F.interpolate(g, size=self.match_size, mode="area")

    # ------------------------------------------------------------------------------------------
    def matching_scores(self, ref_bchw, src_bschw, src_T_ref_bs44, K_b44, src_K_bs44,
                        per_source: bool = False) -> tuple[torch.Tensor, ...]:
        """Per-plane scores (B, D, h, w) (mean ZNCC of the ``best_k`` best valid sources, -1 where
        no source sees the pixel) and the number of valid sources (B, D, h, w); with ``per_source``
        also each source's own ZNCC (B, S, D, h, w; -2 where it does not see the pixel)."""
        cfg = self.cfg
        b, s, _, h, w = src_bschw.shape
        d = cfg.num_depth_planes
        depths = self.depth_planes_d.to(ref_bchw.dtype)[None].expand(b * s, d)
        invK = invert_intrinsics(K_b44.float())
        warped, valid, _ = plane_sweep_warp(
            src_bschw.reshape(b * s, 1, h, w), depths, invK.repeat_interleave(s, 0),
            src_K_bs44.reshape(b * s, 4, 4).float(), src_T_ref_bs44.reshape(b * s, 4, 4).float())
        W = warped.reshape(b * s, d, h, w)  # one channel per plane: the box filters run over all at once
        zncc = window_zncc(ref_bchw, W, cfg.zncc_window, cfg.zncc_eps)[0]
        zncc = torch.where(valid, zncc, torch.full_like(zncc, -2.0)).reshape(b, s, d, h, w)
        kk = min(cfg.best_k, s)
        top = zncc.topk(kk, dim=1).values if kk < s else zncc
        ok = top > -1.5
        n_ok = ok.sum(1)
        score = torch.where(ok, top, torch.zeros_like(top)).sum(1) / n_ok.clamp(min=1)
        score = torch.where(n_ok > 0, score, torch.full_like(score, -1.0))
        if per_source:
            return score, valid.reshape(b, s, d, h, w).sum(1), zncc
        return score, valid.reshape(b, s, d, h, w).sum(1)

    def forward(self, batch: dict, timings: dict | None = None) -> dict:
        """``timings`` (optional dict) receives seconds per section: matching_features, cost_volume,
        aggregation, refinement, fill."""
        cfg = self.cfg
        image = batch["image_b3hw"]
        b, _, H, W = image.shape
        if (W, H) != (cfg.image_width, cfg.image_height):
            raise ValueError(f"image_b3hw is {W}x{H}, but the geometric config expects {cfg.image_width}x{cfg.image_height}")
        h, w = self.match_size
        dev = image.device

        with _section("matching_features", timings, dev):
            ref = batch.get("matching_feats_bchw")
            if ref is None:
                ref = self.compute_matching_features(image)
            src = batch.get("src_matching_feats_bschw")
            if src is None:
                src = self.compute_matching_features(batch["src_images_bs3hw"].flatten(0, 1)).unflatten(0, (b, -1))
        s = src.shape[1]
        if s != cfg.num_sources:
            raise ValueError(f"batch has {s} source views, the geometric config expects {cfg.num_sources}")

        with _section("cost_volume", timings, dev):
            if "src_cam_T_world_bs44" in batch:
                src_cam_T_world = batch["src_cam_T_world_bs44"].float()
            else:
                src_cam_T_world = invert_pose(batch["src_world_T_cam_bs44"].float())
            src_T_ref = relative_pose(src_cam_T_world, batch["world_T_cam_b44"].float()[:, None])
            K = resize_intrinsics(batch["K_b44"].float(), (W, H), (w, h))
            srcK = resize_intrinsics(batch["src_K_bs44"].float(), (W, H), (w, h))
            score, n_valid, *per_source = self.matching_scores(ref, src, src_T_ref, K, srcK, per_source=self.source_offsets)

        with _section("aggregation", timings, dev):
            if cfg.guided_window > 1:
                from kornia.filters import guided_blur

                score = guided_blur(ref, score, cfg.guided_window, cfg.guided_eps)

        with _section("refinement", timings, dev):
            log_planes = torch.log(self.depth_planes_d.to(score.dtype))[None, :, None, None]
            log_d, k_hat = subplane_argmax(score, log_planes)
            matched = torch.exp(log_d)
            best = score.gather(1, k_hat)
            kidx = torch.arange(score.shape[1], device=score.device)[None, :, None, None]
            far = (kidx - k_hat).abs() > 1
            second = torch.where(far, score, torch.full_like(score, -1.0)).amax(1, keepdim=True)
            c1 = (1.0 - best).clamp(min=0) / 2
            c2 = (1.0 - second).clamp(min=0) / 2
            conf = torch.where(c2 > 0, 1.0 - c1 / c2.clamp(min=1e-12), torch.zeros_like(c1)).clamp(0.0, 1.0)
            std = torch.sqrt(window_mean_var(ref, cfg.zncc_window)[1])
            keep = ((conf >= cfg.min_confidence) & (best >= cfg.min_score) & (std >= cfg.min_texture_std)
                    & (n_valid.gather(1, k_hat) >= min(cfg.min_sources, s)))

            offsets_bs = self.source_log_offsets(per_source[0], log_planes, log_d, keep) if per_source else None

        with _section("fill", timings, dev):
            depth, scale = self.fill_holes(matched, keep, batch.get("prior_depth_b1hw"))

        out = depth_pyramid(depth)
        out["cost_volume_bdhw"] = score
        out["fused_cost_volume_bdhw"] = score
        out["depth_planes_bdhw"] = self.depth_planes_d[None, :, None, None].expand(b, -1, h, w)
        out["confidence_b1hw"] = conf
        out["match_mask_b1hw"] = keep.to(score.dtype)
        out["matched_depth_b1hw"] = matched
        out["prior_scale_b"] = scale
        if offsets_bs is not None:
            out["source_log_offsets_bs"] = offsets_bs
            out["scale_spread_b"] = scale_spread(offsets_bs)
        return out

    def source_log_offsets(self, zncc_bsdhw, log_planes, log_depth_b1hw, keep_b1hw) -> torch.Tensor:
        """``(B, S)``: per source, the median log ratio of the depth that source alone matches
        (sub-plane maximum of its own ZNCC) to the combined match, over the kept matches that source
        sees with a score >= ``min_score`` and within ``SOURCE_OFFSET_WINDOW`` (NaN with fewer than
        ``min_scale_pixels``). With exact poses and parallax every source agrees (offsets near 0); a
        source whose pose is off, or whose baseline is too short for its pose error, sees the scene
        nearer or farther, so their spread (:func:`scale_spread`) measures how far the frame's metric
        scale from the sweep can be trusted."""
        cfg = self.cfg
        b, s, d, h, w = zncc_bsdhw.shape
        z = zncc_bsdhw.reshape(b * s, d, h, w)
        log_j, k_j = subplane_argmax(z, log_planes)
        peak = z.gather(1, k_j)
        delta = (log_j - log_depth_b1hw.repeat_interleave(s, 0)).reshape(b, s, h, w)
        ok = (keep_b1hw.repeat_interleave(s, 0) & (peak >= cfg.min_score)).reshape(b, s, h, w) & (delta.abs() < SOURCE_OFFSET_WINDOW)
        med = torch.where(ok, delta, torch.full_like(delta, math.nan)).flatten(2).nanmedian(dim=2).values
        return torch.where(ok.flatten(2).sum(2) >= cfg.min_scale_pixels, med, torch.full_like(med, math.nan))

    def prior_scale(self, matched_b1hw, keep_b1hw, prior_depth_b1hw) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(log_scale_b1hw, scale_b, prior_b1hw)``: the factor that brings the prior to the kept matches
        (``prior_scale``: the frame's median ratio, or its local version), per pixel as a log, per frame
        (1 with fewer than ``min_scale_pixels`` kept matches that have a prior value), and the prior on
        the matches' grid (0 = none)."""
        cfg = self.cfg
        b = matched_b1hw.shape[0]
        p = prior_depth_b1hw.to(matched_b1hw.dtype)
        if p.shape[-2:] != matched_b1hw.shape[-2:]:
            p = F.interpolate(p, size=matched_b1hw.shape[-2:], mode="nearest-exact")
        p_ok = torch.isfinite(p) & (p > 0)
        p = torch.where(p_ok, p, torch.zeros_like(p))
        scale = torch.ones((b,), dtype=matched_b1hw.dtype, device=matched_b1hw.device)
        for i in range(b):
            both = keep_b1hw[i] & p_ok[i]
            if int(both.sum()) >= cfg.min_scale_pixels:
                scale[i] = (matched_b1hw[i][both] / p[i][both]).median()
        log_s = torch.log(scale)[:, None, None, None].expand_as(p)
        if cfg.prior_scale == "local":
            both = (keep_b1hw & p_ok).to(p.dtype)
            r = torch.where(both > 0, torch.log(matched_b1hw.clamp(min=1e-6) / p.clamp(min=1e-6)), torch.zeros_like(p))
            k, n0 = cfg.prior_scale_window, cfg.prior_scale_shrink
            log_s = (box_sum(r, k) + n0 * log_s) / (box_sum(both, k) + n0)
        return log_s, scale, p

    def fill_holes(self, matched_b1hw, keep_b1hw, prior_depth_b1hw=None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(depth_b1hw, prior_scale_b)``: kept matches, the scaled prior (:meth:`prior_scale`) in the
        holes, then the ``fill`` rule where neither has a value (module docstring)."""
        cfg = self.cfg
        b = matched_b1hw.shape[0]
        depth = torch.where(keep_b1hw, matched_b1hw, torch.zeros_like(matched_b1hw))
        scale = torch.full((b,), math.nan, dtype=matched_b1hw.dtype, device=matched_b1hw.device)
        have = keep_b1hw
        if prior_depth_b1hw is not None:
            log_s, scale, p = self.prior_scale(matched_b1hw, keep_b1hw, prior_depth_b1hw)
            p_ok = p > 0
            scaled = torch.where(p_ok, p * torch.exp(log_s), torch.zeros_like(p))
            depth = torch.where(keep_b1hw, depth, scaled)
            have = keep_b1hw | p_ok
        if cfg.fill == "pushpull" and not bool(have.all()):
            log_filled = pushpull_fill(torch.log(depth.clamp(min=1e-6)), have)
            any_ = have.flatten(1).any(1)[:, None, None, None]
            depth = torch.where(have, depth, torch.where(any_, torch.exp(log_filled), torch.zeros_like(depth)))
        return depth, scale


__all__ = ["FILL_MODES", "GeometricConfig", "GeometricDepthModel", "depth_pyramid", "geometric_config_from_dict", "pushpull_fill", "scale_spread"]
