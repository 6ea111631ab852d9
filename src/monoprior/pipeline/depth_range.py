"""The depth range of a run: which real depths the estimator's planes cover.

The network was trained with log-spaced planes over [``min_depth``, ``max_depth``] (0.25-5 m), and the
keyframe buffer's thresholds are metric too; a capture at 0.15-0.3 m (a phone's LiDAR close-up) lies
below the planes. Instead of planes the network never saw, the run scales the scene: camera
translations and prior depth times ``scale`` before frame selection and the model, predicted depth
divided by it (:class:`~.online.OnlineConfig.scene_scale`). That is exactly planes over
[``min_depth``, ``max_depth``] / ``scale`` of the real scene, with the same spacing in log depth, and
a buffer whose thresholds shrink with it; the TSDF's voxel and its depth limit scale with it too.

``--depth-range`` (:func:`choose_depth_range`):

* ``auto`` (default): the scene's median depth on three keyframes spread over the sequence, from
  the capture's own depth with ``--prior sensor``, else from a wide plane sweep
  (the median of :func:`sweep_depths`: the poses' geometry, 3 cm to 30 m), else (no match: a textureless or
  still capture) from the prior: ``scale = 1`` while it lies in [``AUTO_LOW``, ``AUTO_HIGH``] (the
  rooms the network was trained on, so these runs are unchanged), else the scale that puts it at
  ``AUTO_TARGET``;
* ``fixed``: scale 1, the planes as trained;
* ``MIN MAX`` (metres): the scale whose planes' log-centre is that of [MIN, MAX] (the planes' ratio
  max/min stays the trained one).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

from monoprior.io.frame_selection import evenly_spaced

AUTO_LOW, AUTO_HIGH = 0.5, 4.0  # metres: prior medians for which the planes stay as trained
AUTO_TARGET = 1.5  # metres: where a scene outside that band has its median put
FAR_QUANTILE = 95  # percentile of the sweep's matched depths that the run reports as the scene's far end
FAR_CUT_FRACTION = 0.8  # of the planes' far end (4 m of the trained 5 m): a far end beyond it is reported as cut


@dataclass(frozen=True)
class DepthRange:
    """The run's choice (recorded in run.json, metrics.json and the report)."""

    scale: float  # the scene scale (1 = as trained)
    planes_m: tuple[float, float]  # the real depths the planes cover: (min_depth, max_depth) / scale
    source: str  # how it was chosen, in words
    median_m: float | None = None  # the prior's median depth, when it was measured
    far_m: float | None = None  # the sweep's FAR_QUANTILE percentile, when the sweep measured the scene
    extended_m: float | None = None  # the far-range network's far plane (real metres), when the hybrid extends its depth

    @property
    def far_cut(self) -> bool:
        """Whether the scene's far end, as the sweep measured it, lies beyond ``FAR_CUT_FRACTION`` of the
        planes' far end (4 m of the trained 5 m; of whatever planes the model has): GT reached up to 1.7x
        the sweep's 95th percentile on procedural halls (far walls match least), so part of such a scene
        lies beyond the planes' max, where the depth stops. A note, not a rescale: scaling such scenes by
        their far end cost a real room-scale test scene far more than it gained (docs/capture.md, "Depth range")."""
        return self.far_m is not None and self.far_m > FAR_CUT_FRACTION * self.planes_m[1]

    def as_dict(self) -> dict:
        return {"scene_scale": self.scale, "planes_m": list(self.planes_m), "source": self.source, "prior_median_m": self.median_m,
                **({"far_m": self.far_m} if self.far_m is not None else {}),
                **({"extended_m": self.extended_m} if self.extended_m is not None else {})}

    def line(self) -> str:
        lo, hi = self.planes_m
        s = f"planes {_fmt(lo)}-{_fmt(hi)}"
        if self.scale != 1.0:
            s += f" (the scene scaled by {self.scale:.3g} into the trained planes)"
        s += f"; {self.source}"
        if self.far_cut and self.extended_m is not None:
            s += (f"; the sweep's {FAR_QUANTILE}th percentile {_fmt(self.far_m)} lies near the planes' far end: depth there "
                  f"comes from the far-range network (planes to {_fmt(self.extended_m)})")
        elif self.far_cut:
            s += (f"; the sweep's {FAR_QUANTILE}th percentile {_fmt(self.far_m)} lies near the planes' far end, so depth "
                  f"beyond {_fmt(hi)} is cut there (--depth-range MIN MAX covers more)")
        return s


def _fmt(m: float) -> str:
    return f"{100 * m:.3g} cm" if m < 1.0 else f"{m:.3g} m"


def parse_depth_range(value) -> str | tuple[float, float]:
    """``"auto"``, ``"fixed"`` or ``(min, max)`` from a config or command-line value; ValueError when bad."""
    if isinstance(value, str):
        v = value.strip().lower()
        if v in ("auto", "fixed"):
            return v
        parts = v.replace(",", " ").split()
        if len(parts) != 2:
            raise ValueError(f"depth range must be 'auto', 'fixed' or 'MIN MAX' in metres, got {value!r}")
        value = parts
    try:
        lo, hi = (float(x) for x in value)
    except (TypeError, ValueError):
        raise ValueError(f"depth range must be 'auto', 'fixed' or 'MIN MAX' in metres, got {value!r}") from None
    if not (0 < lo < hi and math.isfinite(hi)):
        raise ValueError(f"depth range needs 0 < MIN < MAX, got {lo:g} {hi:g}")
    return lo, hi


def prior_median_depth(seq, prior, prepare, frames: int = 3) -> float | None:
    """The median of the prior's valid depth over ``frames`` frames spread over ``seq`` (None when it
    has none: no prior, or no readable frame)."""
    from monoprior.io.errors import InputError

    if getattr(prior, "name", "none") == "none" or len(seq) == 0:
        return None
    picks = evenly_spaced(range(len(seq)), frames)
    values = []
    for i in picks:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                f = seq[i]
        except InputError:
            continue
        img, K = prepare(f.image, f.K_color)
        d = prior.predict(img, K, frame_ids=[f.frame_id]).depth_b1hw.detach().float().cpu().numpy().ravel()
        d = d[np.isfinite(d) & (d > 0)]
        if d.size:
            values.append(d)
    if not values:
        return None
    return float(np.median(np.concatenate(values)))


SWEEP_RANGE_M = (0.03, 30.0)  # the probe's planes: every scene a handheld camera films
SWEEP_MIN_KEPT = 0.05  # share of the probe's pixels that must match for its median to count
_SWEEPS: dict = {}  # the last few probes by what decides them: run's jitter trigger and its depth range ask for the same one
_SWEEPS_KEPT = 4


def sweep_depths(seq, width: int, height: int, device="cpu", frames: int = 3, offset: int = 6) -> np.ndarray | None:
    """The depths of the training-free plane sweep's kept matches (:mod:`monoprior.model.geometric`,
    planes over :data:`SWEEP_RANGE_M`) on ``frames`` keyframes spread over ``seq``, each with the
    frames ``offset`` before and after it as sources: the scene's depth from the poses alone. None
    when fewer than :data:`SWEEP_MIN_KEPT` of the pixels match (a textureless or still capture). The last few
    probes are kept (by the frames they read, their poses and intrinsics, size and device): run's jitter trigger
    and its depth range, and an adaptation before the run, read the same one once (read-only)."""
    import torch

    from monoprior.io.errors import InputError
    from monoprior.model.geometric import GeometricConfig, GeometricDepthModel

    from .online import prepare_frame, tuple_batch

    n = len(seq)
    if n < 3:
        return None
    off = max(1, min(offset, (n - 1) // 2))
    picks = evenly_spaced(range(off, n - off), frames)
    # what decides the probe: its size and device, and each frame it reads (pixels by path and lens, pose, K)
    key = (str(seq.root), int(width), int(height), str(device), tuple(
        (str(r.color_path), r.frame_id, r.world_T_cam.tobytes(), r.K_color.tobytes(), repr(r.undistort), repr(r.extra))
        for i in picks for r in (seq.records[j] for j in (i, i - off, i + off))))
    if key in _SWEEPS:
        return _SWEEPS[key]
    model = GeometricDepthModel(GeometricConfig(image_width=width, image_height=height, num_sources=2, num_depth_planes=64,
                                                min_depth=SWEEP_RANGE_M[0], max_depth=SWEEP_RANGE_M[1])).to(device).eval()
    values = []
    for i in picks:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                fr = [seq[j] for j in (i, i - off, i + off)]
        except InputError:
            continue
        prep = [prepare_frame(f.image, f.K_color, width, height, device) for f in fr]
        batch = tuple_batch([p[0] for p in prep], [p[1] for p in prep], [f.world_T_cam for f in fr], device)
        with torch.no_grad():
            out = model(batch)
        keep = (out["match_mask_b1hw"] > 0) & (out["matched_depth_b1hw"] > 0)
        if float(keep.float().mean()) >= SWEEP_MIN_KEPT:
            values.append(out["matched_depth_b1hw"][keep].float().cpu().numpy())
    out = np.concatenate(values) if values else None
    if out is not None:
        out.setflags(write=False)  # shared by the probe's callers
    while len(_SWEEPS) >= _SWEEPS_KEPT:
        _SWEEPS.pop(next(iter(_SWEEPS)))
    _SWEEPS[key] = out
    return out


def choose_depth_range(mode, planes_m: tuple[float, float], median_m=None) -> DepthRange:
    """The :class:`DepthRange` of ``mode`` (``"auto"``, ``"fixed"``, ``(min, max)``) for a model whose
    planes are ``planes_m``; ``median_m``: the scene's median depth, or ``(median, whose)`` or
    ``(median, whose, far end)`` (a callable giving one is called only for ``auto``)."""
    p0, p1 = float(planes_m[0]), float(planes_m[1])
    mode = parse_depth_range(mode)
    if mode == "fixed":
        return DepthRange(1.0, (p0, p1), "as trained (--depth-range fixed)")
    if isinstance(mode, tuple):
        lo, hi = mode
        scale = math.sqrt(p0 * p1) / math.sqrt(lo * hi)
        return DepthRange(scale, (p0 / scale, p1 / scale), f"centred on the given {_fmt(lo)}-{_fmt(hi)} (--depth-range)")
    med = median_m() if callable(median_m) else median_m
    what, far = "the prior's", None
    if isinstance(med, tuple):  # (value, whose[, far end])
        med, what, far = (*med, None)[:3]
    if med is None or not (med > 0 and math.isfinite(med)):
        return DepthRange(1.0, (p0, p1), "as trained (no depth to choose from)", None)
    if AUTO_LOW <= med <= AUTO_HIGH:
        return DepthRange(1.0, (p0, p1), f"as trained: {what} median depth {_fmt(med)} is inside "
                          f"{_fmt(AUTO_LOW)}-{_fmt(AUTO_HIGH)}", med, far)
    scale = AUTO_TARGET / med
    return DepthRange(scale, (p0 / scale, p1 / scale), f"from {what} median depth {_fmt(med)} (--depth-range auto)", med, far)


__all__ = ["AUTO_HIGH", "AUTO_LOW", "AUTO_TARGET", "FAR_CUT_FRACTION", "FAR_QUANTILE", "SWEEP_RANGE_M", "DepthRange", "choose_depth_range",
           "parse_depth_range", "prior_median_depth", "sweep_depths"]
