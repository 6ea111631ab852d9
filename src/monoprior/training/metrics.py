"""Validation depth metrics during training: the evaluation protocol, nothing else.

One implementation: :func:`monoprior.evaluation.depth_metrics` per frame (nearest upsampling of the
prediction to the GT, valid GT 0.5 m < d < 10 m, the keys of ``DEPTH_METRIC_KEYS``), averaged over
the frames of the batch. A frame without any valid GT pixel has no metrics: it is skipped and
counted (``num_skipped``), never averaged in as NaN. Errors are not caught.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from monoprior.evaluation import DEPTH_METRIC_KEYS, DepthMetricsAccumulator


@dataclass
class BatchDepthMetrics:
    """Frame-averaged metrics of the frames with valid GT (``{}`` when there is none)."""

    metrics: dict[str, float] = field(default_factory=dict)
    num_frames: int = 0  # frames averaged
    num_skipped: int = 0  # frames without valid GT


def batch_depth_metrics(pred_b1hw: torch.Tensor, gt_b1hw: torch.Tensor, min_depth: float = 0.5,
                        max_depth: float = 10.0) -> BatchDepthMetrics:
    """Per-frame protocol metrics of a batch, averaged over the frames that have valid GT."""
    if pred_b1hw.shape[0] != gt_b1hw.shape[0]:
        raise ValueError(f"prediction and GT batch sizes differ: {tuple(pred_b1hw.shape)} vs {tuple(gt_b1hw.shape)}")
    acc = DepthMetricsAccumulator(min_depth, max_depth)
    for b in range(pred_b1hw.shape[0]):
        acc.add_frame(pred_b1hw[b, 0].detach().cpu(), gt_b1hw[b, 0].detach().cpu())
    return BatchDepthMetrics(acc.frame_average(), len(acc), acc.skipped)


__all__ = ["BatchDepthMetrics", "DEPTH_METRIC_KEYS", "batch_depth_metrics"]
