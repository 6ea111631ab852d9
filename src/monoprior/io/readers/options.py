"""The reader's options as a typed section of the config trees (:class:`ReaderConfig`): what
``monoprior run``, ``inspect`` and ``evaluate`` take on their command lines (generated from it, the
options without a prefix: ``--format``, ``--stride``, ``--no-undistort``...)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from tyro.conf import arg

from monoprior.config import ConfigError
from monoprior.config import from_dict as tree_from_dict


@dataclass
class ReaderConfig:
    """How the sequence is read (``monoprior.io.readers.read_sequence``'s options; None: the layout's own)."""

    format: str | None = None
    """input layout (default: auto-detect); one of monoprior.io.readers.FORMATS"""
    subsequence: Annotated[str | None, arg(name="sequence")] = None
    """sequence / scan to read from a multi-sequence root"""
    K: Annotated[str | None, arg(name="K")] = None
    """colour intrinsics 'fx,fy,cx,cy' (integer pixel centres), overriding the layout's"""
    camera: str | None = None
    """TUM camera: fr1, fr2 or fr3"""
    scale: float | None = None
    """multiply translations by this (COLMAP / nerfstudio units -> metres)"""
    depth_scale: float | None = None
    """raw depth value / this = metres"""
    tolerance: float | None = None
    """TUM timestamp association tolerance in seconds"""
    stride: int | None = None
    """keep every k-th frame"""
    start: int | None = None
    """skip the first N valid frames (before --stride)"""
    max_frames: int | None = None
    """keep at most this many frames"""
    trajectory: str | None = None
    """Redwood .log / GMU .mat pose file"""
    images: str | None = None
    """COLMAP image folder"""
    undistort: bool = True
    """undistort the images' lens distortion (TUM fr1/fr2, COLMAP RADIAL/OPENCV...)"""
    register_depth: bool = True
    """register depth into the colour camera where they differ (7-Scenes)"""
    min_confidence: int | None = None
    """Record3D / Stray Scanner: drop LiDAR depth whose ARKit confidence is below this (0-2; default 2)"""
    crop: str | None = None
    """crop the colour images to 'x,y,w,h' (pixels, after undistortion; K follows, depth is read whole)"""
    pose_noise: str | None = None
    """robustness study: seeded Gaussian noise 'metres,degrees' per axis on every pose (pixels and GT untouched);
    'metres,degrees,frames': correlated over about that many frames (drift rather than jitter)"""
    focal_error: float | None = None
    """robustness study: the estimator is given every focal length (fx, fy, of colour and depth) times this
    factor, as with nominal intrinsics (pixels, poses and GT untouched)"""
    smooth_poses: int | None = None
    """replace each pose by a local quadratic fit over its 2K+1 neighbouring frames (K; 0: off): tracked or
    reconstructed poses with per-frame jitter (README "Pose error"). Default: off, except in run and adapt,
    which smooth with K = 3 when the metric camera centres jitter by more than 2 mm per axis (inspect's
    "pose jitter"; times the depth range's scale for a close-up, --scaled-jitter-trigger), after refining such
    poses against the images (--refine-poses-auto)"""
    smooth_causal: bool = False
    """fit each pose over the 2K+1 frames up to it (no later frame, as a live tracker has) instead of around it"""
    allow_outside: bool = False
    """let file lists (manifest, TUM, COLMAP, nerfstudio...) point outside the sequence folder"""

    def validate(self) -> None:
        """The readers' own checks (:meth:`ReaderOptions.from_kwargs`, the one place that knows the valid
        values), their message's leading option name as the field."""
        from dataclasses import fields

        from monoprior.io.errors import InputError
        from monoprior.io.readers import FORMATS

        from ._common import ReaderOptions

        if self.format is not None and self.format not in FORMATS:
            raise ConfigError("format", f"must be one of {', '.join(FORMATS)}, got {self.format!r}")
        try:
            ReaderOptions.from_kwargs(**self.read_options())
        except InputError as e:
            head, _, rest = e.problem.partition(" ")
            if head in {f.name for f in fields(self)}:
                raise ConfigError(head, rest) from None
            raise ConfigError("", e.problem) from None

    @classmethod
    def from_options(cls, format: str | None = None, options: dict | None = None) -> "ReaderConfig":
        """The section that gives ``read_sequence(path, format, **options)`` (a data split's reader options)."""
        o = dict(options or {})
        if any(k in o for k in ("fx", "fy", "cx", "cy")):
            o["K"] = ",".join(f"{float(o.pop(k))!r}" for k in ("fx", "fy", "cx", "cy"))
        if "sequence" in o:
            o["subsequence"] = o.pop("sequence")
        for key in ("undistort", "register_depth", "allow_outside"):
            if key in o and o[key] is None:
                del o[key]
        return tree_from_dict(cls, {"format": format, **o}, "reader")

    def intrinsics(self) -> dict:
        """``{fx, fy, cx, cy}`` from ``K`` (empty without it)."""
        if not self.K:
            return {}
        try:
            fx, fy, cx, cy = (float(v) for v in self.K.replace(" ", ",").strip(",").split(","))
        except ValueError:
            raise ConfigError("K", f"must be 'fx,fy,cx,cy', got {self.K!r}") from None
        return {"fx": fx, "fy": fy, "cx": cx, "cy": cy}

    def options(self) -> dict:
        """``read_sequence`` keyword options: the ones set, without ``format`` and ``max_frames`` (the
        run applies those itself)."""
        opts = {"sequence": self.subsequence, "camera": self.camera, "scale": self.scale, "depth_scale": self.depth_scale,
                "tolerance": self.tolerance, "stride": self.stride, "start": self.start, "trajectory": self.trajectory,
                "images": self.images, "allow_outside": self.allow_outside or None,
                "undistort": None if self.undistort else False, "register_depth": None if self.register_depth else False,
                "min_confidence": self.min_confidence, "crop": self.crop, "pose_noise": self.pose_noise, "focal_error": self.focal_error,
                "smooth_poses": self.smooth_poses, "smooth_causal": self.smooth_causal or None,
                **self.intrinsics()}
        return {k: v for k, v in opts.items() if v is not None}

    def read_options(self) -> dict:
        """``read_sequence``'s keyword options with ``max_frames`` (a reader that reads it all at once)."""
        return {**self.options(), **({"max_frames": self.max_frames} if self.max_frames is not None else {})}


__all__ = ["ReaderConfig"]
