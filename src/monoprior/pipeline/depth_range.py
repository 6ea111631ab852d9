"""The depth range of a run: which real depths the estimator's planes cover.

The network was trained with log-spaced planes over [``min_depth``, ``max_depth``] (0.25-5 m), and the
keyframe buffer's thresholds are metric too; a capture at 0.15-0.3 m (a phone's LiDAR close-up) lies
below the planes. Instead of planes the network never saw, the run scales the scene: camera
translations and prior depth times ``scale`` before frame selection and the model, predicted depth
divided by it (:class:`~.online.OnlineConfig.scene_scale`). That is exactly planes over
[``min_depth``, ``max_depth``] / ``scale`` of the real scene, with the same spacing in log depth, and
a buffer whose thresholds shrink with it; the TSDF's voxel and its depth limit scale with it too.

``--depth-range`` (:func:`choose_depth_range`):

* ``auto`` (default): from the prior's depth (with ``--prior sensor`` the capture's own) on three
  frames spread over the sequence: ``scale = 1`` while its median lies in [``AUTO_LOW``,
  ``AUTO_HIGH``] (the rooms the network was trained on, so these runs are unchanged), else the scale
  that puts the median at ``AUTO_TARGET``;
* ``fixed``: scale 1, the planes as trained;
* ``MIN MAX`` (metres): the scale whose planes' log-centre is that of [MIN, MAX] (the planes' ratio
  max/min stays the trained one).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

AUTO_LOW, AUTO_HIGH = 0.5, 4.0  # metres: prior medians for which the planes stay as trained
AUTO_TARGET = 1.5  # metres: where a scene outside that band has its median put


@dataclass(frozen=True)
class DepthRange:
    """The run's choice (recorded in run.json, metrics.json and the report)."""

    scale: float  # the scene scale (1 = as trained)
    planes_m: tuple[float, float]  # the real depths the planes cover: (min_depth, max_depth) / scale
    source: str  # how it was chosen, in words
    median_m: float | None = None  # the prior's median depth, when it was measured

    def as_dict(self) -> dict:
        return {"scene_scale": self.scale, "planes_m": list(self.planes_m), "source": self.source, "prior_median_m": self.median_m}

    def line(self) -> str:
        lo, hi = self.planes_m
        s = f"planes {_fmt(lo)}-{_fmt(hi)}"
        if self.scale != 1.0:
            s += f" (the scene scaled by {self.scale:.3g} into the trained planes)"
        return s + f"; {self.source}"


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
    picks = sorted({int(round(x)) for x in np.linspace(0, len(seq) - 1, min(frames, len(seq)))})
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


def choose_depth_range(mode, planes_m: tuple[float, float], median_m=None) -> DepthRange:
    """The :class:`DepthRange` of ``mode`` (``"auto"``, ``"fixed"``, ``(min, max)``) for a model whose
    planes are ``planes_m``; ``median_m``: the prior's median depth (a callable is called only for
    ``auto``)."""
    p0, p1 = float(planes_m[0]), float(planes_m[1])
    mode = parse_depth_range(mode)
    if mode == "fixed":
        return DepthRange(1.0, (p0, p1), "as trained (--depth-range fixed)")
    if isinstance(mode, tuple):
        lo, hi = mode
        scale = math.sqrt(p0 * p1) / math.sqrt(lo * hi)
        return DepthRange(scale, (p0 / scale, p1 / scale), f"centred on the given {_fmt(lo)}-{_fmt(hi)} (--depth-range)")
    med = median_m() if callable(median_m) else median_m
    if med is None or not (med > 0 and math.isfinite(med)):
        return DepthRange(1.0, (p0, p1), "as trained (no prior depth to choose from)", None)
    if AUTO_LOW <= med <= AUTO_HIGH:
        return DepthRange(1.0, (p0, p1), f"as trained: the prior's median depth {_fmt(med)} is inside "
                          f"{_fmt(AUTO_LOW)}-{_fmt(AUTO_HIGH)}", med)
    scale = AUTO_TARGET / med
    return DepthRange(scale, (p0 / scale, p1 / scale), f"from the prior's median depth {_fmt(med)} (--depth-range auto)", med)


__all__ = ["AUTO_HIGH", "AUTO_LOW", "AUTO_TARGET", "DepthRange", "choose_depth_range", "parse_depth_range", "prior_median_depth"]
