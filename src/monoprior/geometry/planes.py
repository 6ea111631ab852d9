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
