"""Validation depth metrics during training.

Uses :func:`monoprior.evaluation.depth_metrics` (the project's evaluation protocol) when that exists;
otherwise a minimal built-in subset (AbsRel, AbsDiff, SqRel, RMSE, delta < 1.25). Predictions are
nearest-upsampled to the GT resolution; frames are averaged (per-frame metrics, then the mean).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def _builtin_metrics(pred_hw: torch.Tensor, gt_hw: torch.Tensor) -> dict[str, float]:
    valid = torch.isfinite(gt_hw) & (gt_hw > 0) & torch.isfinite(pred_hw)
    if not bool(valid.any()):
        return {}
    p, g = pred_hw[valid].double().clamp(min=1e-6), gt_hw[valid].double()
    ratio = torch.maximum(p / g, g / p)
    return {
        "abs_rel": float(((p - g).abs() / g).mean()),
        "abs_diff": float((p - g).abs().mean()),
        "sq_rel": float(((p - g) ** 2 / g).mean()),
        "rmse": float(((p - g) ** 2).mean().sqrt()),
        "a1": float((ratio < 1.25).double().mean()),
    }


def _metric_fn():
    try:
        from monoprior.evaluation import depth_metrics  # type: ignore[attr-defined]

        return depth_metrics
    except ImportError:
        return None


def batch_depth_metrics(pred_b1hw: torch.Tensor, gt_b1hw: torch.Tensor) -> dict[str, float]:
    """Per-frame depth metrics averaged over the batch (keys of the evaluation module, or the
    built-in subset)."""
    if pred_b1hw.shape[-2:] != gt_b1hw.shape[-2:]:
        pred_b1hw = F.interpolate(pred_b1hw, size=gt_b1hw.shape[-2:], mode="nearest")
    fn = _metric_fn()
    sums: dict[str, float] = {}
    n = 0
    for b in range(pred_b1hw.shape[0]):
        pred, gt = pred_b1hw[b, 0].detach().cpu(), gt_b1hw[b, 0].detach().cpu()
        m = None
        if fn is not None:
            try:
                m = fn(pred.numpy(), gt.numpy())
            except Exception:
                m = None
        if m is None:
            m = _builtin_metrics(pred, gt)
        if not m:
            continue
        n += 1
        for k, v in m.items():
            if isinstance(v, (int, float)):
                sums[k] = sums.get(k, 0.0) + float(v)
    return {k: v / n for k, v in sums.items()} if n else {}
