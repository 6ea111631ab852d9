"""Monocular priors: metric depth, unit normals (camera frame, facing the camera) and confidence.

``get_prior(name, weights=None, device="cpu", **kw) -> MonoPrior``; ``prior.predict(image_b3hw,
K_b44) -> PriorOutput`` at the image's resolution. See docs/priors.md.

| name                | weights (a path the user gives)                   | confidence channels |
|---------------------|---------------------------------------------------|---------------------|
| ``fastdepth``       | ``fast_depth_224.tflite`` (torch port)            | zeros               |
| ``fastdepth-tflite``| the same file through the TFLite runtime          | zeros               |
| ``metric3d``        | Metric3Dv2 checkpoint ``.pth`` + ``repo=`` clone  | tanh(conf), log k   |
| ``depth_anything_v2`` | metric DA-V2 transformers folder                | zeros               |
| ``learned``         | our safetensors (optional: random init if None)   | tanh(c), log k      |
| ``precomputed``     | folder of ``<frame_id>.png`` (mm) [+ normals]     | from files or zeros |
| ``sensor``          | none: the sequence's own depth maps (LiDAR, Kinect) | zeros             |
| ``none``            | none                                              | zeros               |

Heavy dependencies (transformers, the TFLite runtime, torch.hub clones) are imported only when the
corresponding prior is built.
"""

from __future__ import annotations

from typing import Callable

from ..io.errors import InputError
from .base import MonoPrior, PriorOutput, file_digest
from .cache import PriorCache


def _fastdepth(**kw):
    from .fastdepth import FastDepthPrior

    return FastDepthPrior(**kw)


def _fastdepth_tflite(**kw):
    from .fastdepth import FastDepthTFLitePrior

    return FastDepthTFLitePrior(**kw)


def _metric3d(**kw):
    from .metric3d import Metric3DPrior

    return Metric3DPrior(**kw)


def _depth_anything(**kw):
    from .depth_anything import DepthAnythingV2Prior

    return DepthAnythingV2Prior(**kw)


def _learned(**kw):
    from .learned import LearnedPrior

    return LearnedPrior(**kw)


def _precomputed(**kw):
    from .precomputed import PrecomputedPrior

    return PrecomputedPrior(**kw)


def _sensor(**kw):
    from .sensor import SensorPrior

    return SensorPrior(**kw)


def _none(**kw):
    from .precomputed import NoPrior

    return NoPrior(**kw)


PRIORS: dict[str, Callable[..., MonoPrior]] = {
    "fastdepth": _fastdepth,
    "fastdepth-tflite": _fastdepth_tflite,
    "metric3d": _metric3d,
    "depth_anything_v2": _depth_anything,
    "learned": _learned,
    "precomputed": _precomputed,
    "sensor": _sensor,
    "none": _none,
}

_ALIASES = {"fastdepth_tflite": "fastdepth-tflite", "depth-anything-v2": "depth_anything_v2",
            "depth_anything": "depth_anything_v2", "metric3dv2": "metric3d", "lidar": "sensor", "": "none"}


def available_priors() -> list[str]:
    return list(PRIORS)


def canonical_name(name: str | None) -> str:
    n = (name or "none").strip().lower()
    n = _ALIASES.get(n, n)
    if n not in PRIORS:
        raise InputError(None, f"unknown prior {name!r}; choose one of {', '.join(PRIORS)}")
    return n


def get_prior(name: str | None, weights=None, device="cpu", **kw) -> MonoPrior:
    """Build a prior by name. ``weights`` is always a local path (nothing is downloaded)."""
    return PRIORS[canonical_name(name)](weights=weights, device=device, **kw)


__all__ = ["MonoPrior", "PriorCache", "PriorOutput", "available_priors", "canonical_name", "file_digest", "get_prior"]
