"""Depth hypotheses for plane sweeps."""

from __future__ import annotations

import math

import torch


def log_depth_planes(d_min: float, d_max: float, num_planes: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Log-spaced depths ``d_k = exp(log d_min + k / (D - 1) * log(d_max / d_min))``, k = 0..D-1."""
    if not (0 < d_min < d_max):
        raise ValueError(f"depth range must satisfy 0 < d_min < d_max, got {d_min}, {d_max}")
    if num_planes < 2:
        raise ValueError("need at least two depth planes")
    k = torch.arange(num_planes, device=device, dtype=torch.float64)
    d = torch.exp(math.log(d_min) + k / (num_planes - 1) * math.log(d_max / d_min))
    return d.to(dtype)


def depth_to_plane_index(depth: torch.Tensor, d_min: float, d_max: float, num_planes: int) -> torch.Tensor:
    """Continuous plane index of a depth on the log-spaced planes (inverse of :func:`log_depth_planes`)."""
    return (torch.log(depth) - math.log(d_min)) / math.log(d_max / d_min) * (num_planes - 1)


def subplane_argmax(scores_bdhw: torch.Tensor, log_planes_bdhw: torch.Tensor):
    """Sub-plane maximum of a score volume (higher = better) on its depth planes.

    A 3-point parabola through the scores at the argmax k^ and its two neighbours, in plane-index
    space: offset ``delta = (s_- - s_+) / (2 (s_- - 2 s_0 + s_+))`` clipped to +-0.5 and applied in log
    depth with the local half spacing ``(log d_+ - log d_-) / 2``. No offset at the first or last plane
    or where the parabola does not open downwards. ``log_planes_bdhw`` broadcasts against the scores
    (e.g. (B, D, 1, 1)). Returns ``(log_depth_b1hw, k_hat_b1hw)``.
    """
    S = scores_bdhw
    d = S.shape[1]
    lp = log_planes_bdhw.expand_as(S)
    k_hat = S.argmax(1, keepdim=True)
    km = (k_hat - 1).clamp(min=0)
    kp = (k_hat + 1).clamp(max=d - 1)
    s0, sm, sp = S.gather(1, k_hat), S.gather(1, km), S.gather(1, kp)
    denom = sm - 2 * s0 + sp
    interior = (k_hat > 0) & (k_hat < d - 1) & (denom < 0)
    delta = torch.where(interior, (sm - sp) / (2 * torch.where(interior, denom, -torch.ones_like(denom))), torch.zeros_like(denom))
    delta = delta.clamp(-0.5, 0.5)
    lp0, lpm, lpp = lp.gather(1, k_hat), lp.gather(1, km), lp.gather(1, kp)
    step = torch.where(interior, (lpp - lpm) / 2, torch.zeros_like(lp0))
    return lp0 + delta * step, k_hat
