"""Depth metrics, SimpleRecon's test protocol (docs/method.md §6.2).

* The prediction is upsampled to the GT resolution with **nearest** (:func:`monoprior.geometry.resize_nearest`,
  i.e. ``F.interpolate(mode="nearest")`` as SimpleRecon's ``test.py``); it is neither clipped nor median-scaled.
* Valid GT: finite and ``min_depth < d < max_depth`` (0.5 m and 10 m: SimpleRecon's ``> 0.5`` mask
  on a loader that NaNs out depths of 10 m and more).
* Per-frame metrics: AbsDiff, AbsRel, SqRel, RMSE, logRMSE, and the percentage of pixels with
  ``max(d / d*, d* / d)`` below 1.05, 1.10, 1.25, 1.25², 1.25³. The headline is the average over all
  frames; the per-scene averages averaged over scenes are reported beside it.
* ``scale_ratio``: the frame's median of ``d* / d`` over its valid pixels, how far the frame's metric
  scale is off (1 = right); :func:`scale_spread` gives the median absolute deviation of these
  ratios over a set of frames, the per-frame scale spread (0 = one consistent scale).
"""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np
import torch

from ..geometry import resize_nearest

DEPTH_METRIC_KEYS = (
    "abs_diff",
    "abs_rel",
    "sq_rel",
    "rmse",
    "log_rmse",
    "delta_105",
    "delta_110",
    "delta_125",
    "delta_125_2",
    "delta_125_3",
    "scale_ratio",
)
DELTA_THRESHOLDS = {
    "delta_105": 1.05,
    "delta_110": 1.10,
    "delta_125": 1.25,
    "delta_125_2": 1.25**2,
    "delta_125_3": 1.25**3,
}


def _to_hw(x, name: str) -> torch.Tensor:
    t = x.detach().cpu() if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x))
    t = t.to(torch.float64)
    while t.dim() > 2 and t.shape[0] == 1:
        t = t[0]
    if t.dim() != 2:
        raise ValueError(f"{name} must be (H, W) (leading singleton dims allowed), got {tuple(t.shape)}")
    return t


def depth_metrics(pred_hw, gt_hw, min_depth: float = 0.5, max_depth: float = 10.0) -> dict:
    """Metrics of one frame. ``pred_hw`` at any resolution (nearest-resized to ``gt_hw``'s); GT
    invalid as NaN/0. Returns the metrics (deltas in %) and ``n_valid``; with no valid pixel every
    metric is NaN and ``n_valid`` is 0."""
    gt = _to_hw(gt_hw, "gt")
    pred = resize_nearest(_to_hw(pred_hw, "pred"), tuple(gt.shape))
    gt_n, pred_n = gt.numpy(), pred.numpy()  # numpy: its boolean indexing is ~5x torch's on CPU
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(gt_n) & (gt_n > min_depth) & (gt_n < max_depth)
    n = int(valid.sum())
    out: dict = {"n_valid": n}
    if n == 0:
        out.update({k: math.nan for k in DEPTH_METRIC_KEYS})
        return out
    d = pred_n[valid]
    g = gt_n[valid]
    diff = d - g
    rel = d / g
    with np.errstate(divide="ignore", invalid="ignore"):  # a prediction <= 0 gives inf/NaN, as before
        log_r = np.log(rel)  # log d - log d*
        ratio = np.maximum(rel, g / d)
    out["abs_diff"] = float(np.abs(diff).mean())
    out["abs_rel"] = float(np.abs(rel - 1.0).mean())
    out["sq_rel"] = float((diff * (rel - 1.0)).mean())
    out["rmse"] = float(np.sqrt(np.square(diff).mean()))
    out["log_rmse"] = float(np.sqrt(np.square(log_r).mean()))
    for k, t in DELTA_THRESHOLDS.items():
        out[k] = float(np.count_nonzero(ratio < t)) * 100.0 / n
    with np.errstate(divide="ignore", invalid="ignore"):
        out["scale_ratio"] = float(np.median(g / d))
    return out


def scale_spread(ratios) -> dict:
    """``{"scale_ratio_median", "scale_ratio_mad"}`` of per-frame ``scale_ratio`` values (non-finite
    left out): their median and median absolute deviation from it; empty without a finite value."""
    r = np.asarray([float(x) for x in ratios], dtype=np.float64)
    r = r[np.isfinite(r)]
    if not len(r):
        return {}
    med = float(np.median(r))
    return {"scale_ratio_median": med, "scale_ratio_mad": float(np.median(np.abs(r - med)))}


def _mean_dicts(dicts: list[dict], keys=None) -> dict:
    if not dicts:
        return {}
    keys = keys or [k for k, v in dicts[0].items() if isinstance(v, (int, float)) and k != "n_valid"]
    return {k: float(np.mean([d[k] for d in dicts])) for k in keys}


class MetricsAccumulator:
    """Per-frame metric dicts grouped by scene: frame average, and scene average (mean of per-scene
    means). Frames whose ``n_valid`` is 0 are skipped and counted."""

    def __init__(self, keys=None):
        self.keys = tuple(keys) if keys is not None else None
        self.frames: list[tuple[str, str | None, dict]] = []
        self.skipped = 0

    def add(self, metrics: dict, scene: str = "scene", frame_id: str | None = None) -> None:
        if metrics.get("n_valid", 1) == 0:
            self.skipped += 1
            return
        keys = self.keys or [k for k, v in metrics.items() if isinstance(v, (int, float)) and k != "n_valid"]
        if self.keys is None:
            self.keys = tuple(keys)
        self.frames.append((str(scene), None if frame_id is None else str(frame_id), {k: float(metrics[k]) for k in keys}))

    def __len__(self) -> int:
        return len(self.frames)

    def frame_average(self) -> dict:
        return _mean_dicts([m for _, _, m in self.frames], self.keys)

    def per_scene(self) -> dict:
        by = defaultdict(list)
        for s, _, m in self.frames:
            by[s].append(m)
        return {s: _mean_dicts(ms, self.keys) for s, ms in by.items()}

    def scene_average(self) -> dict:
        return _mean_dicts(list(self.per_scene().values()), self.keys)

    def scale_spread(self) -> dict:
        """:func:`scale_spread` of the frames' ``scale_ratio`` (empty when not a metric here)."""
        return scale_spread([m["scale_ratio"] for _, _, m in self.frames if "scale_ratio" in m])

    def to_dict(self, include_frames: bool = True) -> dict:
        out = {
            "frame_avg": self.frame_average(),
            "scene_avg": self.scene_average(),
            "per_scene": self.per_scene(),
            "num_frames": len(self.frames),
            "num_scenes": len({s for s, _, _ in self.frames}),
            "num_skipped": self.skipped,
        }
        if include_frames:
            out["frames"] = [{"scene": s, "frame_id": f, **m} for s, f, m in self.frames]
        return out


class DepthMetricsAccumulator(MetricsAccumulator):
    """:class:`MetricsAccumulator` for :func:`depth_metrics`; ``add_frame(pred, gt, scene, id)``."""

    def __init__(self, min_depth: float = 0.5, max_depth: float = 10.0):
        super().__init__(DEPTH_METRIC_KEYS)
        self.min_depth = min_depth
        self.max_depth = max_depth

    def add_frame(self, pred_hw, gt_hw, scene: str = "scene", frame_id: str | None = None) -> dict:
        m = depth_metrics(pred_hw, gt_hw, self.min_depth, self.max_depth)
        self.add(m, scene, frame_id)
        return m
