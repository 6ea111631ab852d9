"""Windowed image statistics from box sums: means, variances and ZNCC over a square window around
every pixel. Shared by the plane-sweep estimator (``model.geometric``) and the photometric check of
the depth filter (``fusion.consistency``)."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def _box_sum_1d(x: torch.Tensor, size: int, dim: int) -> torch.Tensor:
    """Sums over ``size`` consecutive elements centred on each one along ``dim`` (-1 or -2), zero outside."""
    r = size // 2
    pad = (r + 1, r, 0, 0) if dim == -1 else (0, 0, r + 1, r)
    c = F.pad(x, pad).cumsum(dim)
    n = c.shape[dim]
    return c.narrow(dim, size, n - size) - c.narrow(dim, 0, n - size)


def box_sum_valid(x_bchw: torch.Tensor, size: int) -> torch.Tensor:
    """Sum over every ``size`` x ``size`` box that lies wholly inside the image, shape
    ``(..., H - size + 1, W - size + 1)``: ``avg_pool2d(x, size, stride=1) * size**2``, from shifted
    adds (2 (size - 1) per pixel, exact up to the adds' rounding; on the CPU several times faster than
    ``avg_pool2d`` for small boxes)."""
    for dim in (-1, -2):
        n = x_bchw.shape[dim] - size + 1
        if n < 1:
            raise ValueError(f"a {size} x {size} box does not fit a {tuple(x_bchw.shape[-2:])} image")
        acc = x_bchw.narrow(dim, 0, n)
        for k in range(1, size):
            acc = acc + x_bchw.narrow(dim, k, n)
        x_bchw = acc
    return x_bchw


def box_sum(x_bchw: torch.Tensor, size: int) -> torch.Tensor:
    """Sum over a ``size`` x ``size`` box around every pixel (zero outside the image), from running
    sums: a few passes per pixel whatever the box size."""
    return _box_sum_1d(_box_sum_1d(x_bchw, size, -1), size, -2)


def box_mean(x_bchw: torch.Tensor, size: int) -> torch.Tensor:
    """Mean over a ``size`` x ``size`` box around every pixel; at the borders over the part inside
    (``avg_pool2d(..., count_include_pad=False)``)."""
    if size <= 1:
        return x_bchw
    h, w = x_bchw.shape[-2:]
    return box_sum(x_bchw, size) / box_sum(torch.ones(1, 1, h, w, dtype=x_bchw.dtype, device=x_bchw.device), size)


def window_mean_var(x_bchw: torch.Tensor, size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and variance (>= 0) over a ``size`` x ``size`` window around every pixel."""
    mu = box_mean(x_bchw, size)
    return mu, (box_mean(x_bchw * x_bchw, size) - mu * mu).clamp(min=0)


def window_zncc(ref_b1hw: torch.Tensor, other_nchw: torch.Tensor, size: int, eps: float = 0.0
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """ZNCC over a ``size`` x ``size`` window between ``ref`` and each of ``other``'s channels:
    ``(zncc in [-1, 1] (N, C, H, W), var_ref (N, 1, H, W), var_other (N, C, H, W))``.

    ``other`` holds ``N = B * r`` images, ``r`` consecutive ones per ``ref`` image (its statistics are
    computed once and repeated). ``eps`` is added to both variances; with ``eps = 0`` a blank window
    gives a non-finite ZNCC (mask such windows by their variances). The box sums are running sums in
    the input's dtype: centre the images near 0 (e.g. grey - 0.5) so their cancellation stays small."""
    reps = other_nchw.shape[0] // ref_b1hw.shape[0]
    mu_r, var_r = window_mean_var(ref_b1hw, size)
    var_r, mu_r = var_r.repeat_interleave(reps, 0), mu_r.repeat_interleave(reps, 0)
    mu_o, var_o = window_mean_var(other_nchw, size)
    cov = box_mean(other_nchw * ref_b1hw.repeat_interleave(reps, 0), size) - mu_o * mu_r
    zncc = (cov * torch.rsqrt((var_o + eps) * (var_r + eps))).clamp(-1.0, 1.0)
    return zncc, var_r, var_o


__all__ = ["box_mean", "box_sum", "box_sum_valid", "window_mean_var", "window_zncc"]
