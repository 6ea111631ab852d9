"""Cost-volume discriminability (docs/method.md §7, the paper's Table 7).

For a score volume ``S`` (B, D, H, W; higher = better, SimpleRecon's argmax convention), its depth
planes and GT depth:

* **Rank Percentile** (lower is better, 0 = GT plane ranked first):
  ``#{k : S_k > S_k*} / (D - 1)``, ties counted half; k* is the plane nearest to the GT in log depth.
* **Depth Margin** (higher is better): ``P_k* - max_{|k - k*| > 1} P_k`` with ``P = softmax_k(S)``;
  ``depth_margin_soft`` uses ``sum_{|k - k*| <= 1} P_k`` for the first term.
* **Quadfit MAE** (metres): error of the sub-plane depth from a 3-point parabola around the argmax,
  interpolated in log-depth index space (offset clipped to ±0.5; 0 at the borders or when the
  parabola does not open downwards).

Valid pixels: GT finite and inside the plane range [d_0, d_{D-1}]. Values are averaged over the
valid pixels of the batch. :func:`multiscale_cost_volume_metrics` evaluates the volumes at each
fusion-volume resolution (1/4, 1/8, 1/16 of the input: the 1/4 volume average-pooled by 1, 2, 4),
before and after the Fusion MLP, with GT downsampled by nearest (default), min or median.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from ..geometry import resize_nearest, subplane_argmax

CV_METRIC_KEYS = ("rank_percentile", "depth_margin", "depth_margin_soft", "quadfit_mae")


def _as_b1hw(gt) -> torch.Tensor:
    t = gt.detach() if isinstance(gt, torch.Tensor) else torch.as_tensor(np.asarray(gt))
    t = t.to(torch.float32)
    if t.dim() == 2:
        t = t[None, None]
    elif t.dim() == 3:
        t = t[:, None]
    if t.dim() != 4 or t.shape[1] != 1:
        raise ValueError(f"GT depth must be (H, W), (B, H, W) or (B, 1, H, W), got {tuple(t.shape)}")
    return t


def _planes_bdhw(planes, b: int, d: int, h: int, w: int, device) -> torch.Tensor:
    p = planes.detach() if isinstance(planes, torch.Tensor) else torch.as_tensor(np.asarray(planes))
    p = p.to(device=device, dtype=torch.float32)
    if p.dim() == 1:
        p = p[None, :, None, None]
    elif p.dim() == 2:
        p = p[:, :, None, None]
    if p.dim() != 4 or p.shape[1] != d:
        raise ValueError(f"depth planes must have {d} planes, got shape {tuple(planes.shape)}")
    return p.expand(b, d, h, w)


def downsample_gt(gt_b1hw: torch.Tensor, size_hw: tuple[int, int], mode: str = "centre") -> torch.Tensor:
    """GT at ``size_hw``: ``nearest`` (:func:`monoprior.geometry.resize_nearest`, the protocol's
    resize: each cell's top-left pixel), ``min`` / ``median`` of the valid pixels of each cell
    (integer factors only), or ``centre``: the median for integer factors, else the pixel nearest to
    each cell's centre (``nearest-exact``). Invalid stays NaN."""
    h, w = gt_b1hw.shape[-2:]
    if (h, w) == tuple(size_hw):
        return gt_b1hw
    if mode == "centre":
        if h % size_hw[0] == 0 and w % size_hw[1] == 0:
            mode = "median"
        else:
            return F.interpolate(gt_b1hw, size=tuple(size_hw), mode="nearest-exact")
    if mode == "nearest":
        return resize_nearest(gt_b1hw, size_hw)
    if h % size_hw[0] or w % size_hw[1]:
        raise ValueError(f"{mode} downsampling needs integer factors, {h}x{w} -> {size_hw[0]}x{size_hw[1]}")
    fy, fx = h // size_hw[0], w // size_hw[1]
    g = gt_b1hw.clone()
    g[~(torch.isfinite(g) & (g > 0))] = float("nan")
    cells = g.reshape(g.shape[0], 1, size_hw[0], fy, size_hw[1], fx).permute(0, 1, 2, 4, 3, 5)
    cells = cells.reshape(g.shape[0], 1, size_hw[0], size_hw[1], fy * fx)
    if mode == "min":
        m = torch.where(torch.isnan(cells), torch.full_like(cells, float("inf")), cells).amin(-1)
        return torch.where(torch.isinf(m), torch.full_like(m, float("nan")), m)
    if mode == "median":
        return cells.nanmedian(-1).values
    raise ValueError(f"unknown GT downsampling {mode!r} (centre, nearest, min, median)")


@torch.no_grad()
def cost_volume_metrics(volume_bdhw, depth_planes, gt_depth, gt_downsample: str = "centre") -> dict:
    """Rank Percentile, Depth Margin (plain and soft) and Quadfit MAE of one score volume.

    ``depth_planes``: (D,), (B, D), (B, D, 1, 1) or (B, D, H, W) metres; ``gt_depth`` at any
    resolution (downsampled to the volume's with ``gt_downsample``). Returns the means over valid
    pixels and ``n_valid``.
    """
    S = volume_bdhw.detach().to(torch.float32) if isinstance(volume_bdhw, torch.Tensor) else torch.as_tensor(volume_bdhw, dtype=torch.float32)
    if S.dim() != 4:
        raise ValueError(f"volume must be (B, D, H, W), got {tuple(S.shape)}")
    b, d, h, w = S.shape
    if d < 2:
        raise ValueError("need at least two depth planes")
    planes = _planes_bdhw(depth_planes, b, d, h, w, S.device)
    gt = downsample_gt(_as_b1hw(gt_depth).to(S.device), (h, w), gt_downsample)
    if gt.shape[0] != b:
        raise ValueError(f"GT batch {gt.shape[0]} != volume batch {b}")
    g = gt[:, 0]
    valid = torch.isfinite(g) & (g >= planes[:, 0]) & (g <= planes[:, -1]) & torch.isfinite(S).all(1)
    n = int(valid.sum())
    out = {"n_valid": n}
    if n == 0:
        out.update({k: math.nan for k in CV_METRIC_KEYS})
        return out
    log_p = torch.log(planes)
    g_safe = torch.where(valid, g, planes[:, 0])
    k_star = (log_p - torch.log(g_safe)[:, None]).abs().argmin(1, keepdim=True)  # (B,1,H,W)
    s_star = S.gather(1, k_star)
    greater = (S > s_star).sum(1).to(torch.float32)
    ties = (S == s_star).sum(1).to(torch.float32) - 1.0
    rp = (greater + 0.5 * ties) / (d - 1)

    P = torch.softmax(S, 1)
    k = torch.arange(d, device=S.device)[None, :, None, None]
    near = (k - k_star).abs() <= 1
    p_star = P.gather(1, k_star)[:, 0]
    far_max = torch.where(near, torch.zeros_like(P), P).amax(1) if d > 3 else torch.zeros_like(p_star)
    dm = p_star - far_max
    dm_soft = (P * near).sum(1) - far_max

    log_d_hat, _ = subplane_argmax(S, log_p)
    d_hat = torch.exp(log_d_hat)[:, 0]
    qmae = (d_hat - g_safe).abs()

    out["rank_percentile"] = float(rp[valid].mean())
    out["depth_margin"] = float(dm[valid].mean())
    out["depth_margin_soft"] = float(dm_soft[valid].mean())
    out["quadfit_mae"] = float(qmae[valid].mean())
    return out


def _planes_from_outputs(outputs: dict):
    for key in ("depth_planes_bdhw", "depth_planes_bd", "depth_planes"):
        if key in outputs:
            return outputs[key]
    raise KeyError("model outputs carry no depth planes (depth_planes_bdhw / depth_planes_bd)")


def _pool_planes(planes, factor: int):
    if not isinstance(planes, torch.Tensor) or planes.dim() != 4 or planes.shape[-1] == 1 or factor == 1:
        return planes
    return torch.exp(F.avg_pool2d(torch.log(planes), factor, factor))


@torch.no_grad()
def multiscale_cost_volume_metrics(
    outputs: dict, gt_depth, factors=(1, 2, 4), gt_downsample: str = "centre"
) -> dict:
    """Metrics before fusion (``cost_volume_bdhw``, the matching scores) and after it (the volume the
    CV encoder receives: ``fusion_volume_bdhw`` when the model returns it, i.e. after the Fusion MLP
    and the multi-scale fusion volumes, else ``fused_cost_volume_bdhw``) at each resolution:
    ``{"before": {"128x96": {...}, ...}, "after": {...}}`` (keys are W x H). GT is downsampled to
    each volume centred on its cells (:func:`downsample_gt` ``centre``; nearest would take each
    cell's top-left pixel)."""
    planes = _planes_from_outputs(outputs)
    result: dict = {}
    after = "fusion_volume_bdhw" if "fusion_volume_bdhw" in outputs else "fused_cost_volume_bdhw"
    for stage, key in (("before", "cost_volume_bdhw"), ("after", after)):
        if key not in outputs:
            continue
        vol = outputs[key].detach().to(torch.float32)
        result[stage] = {}
        for f in factors:
            v = F.avg_pool2d(vol, f, f) if f > 1 else vol
            name = f"{v.shape[-1]}x{v.shape[-2]}"
            result[stage][name] = cost_volume_metrics(v, _pool_planes(planes, f), gt_depth, gt_downsample)
    return result
