"""``sensor``: the capture's own depth (a phone's LiDAR, a Kinect, any reader's depth maps) as the
network's prior (``monoprior run --prior sensor``).

Each frame's depth map (metres, NaN invalid, in the colour camera; a reader's confidence mask already
applied, :mod:`monoprior.io.phone`) is resampled onto the model's image grid through the two
intrinsics (nearest: no depth mixed across an edge; the map's own ``K_depth`` at its own resolution),
with normals from the depth and zero confidence channels, as the FastDepth prior's
(:func:`~.fastdepth.depth_to_prior_output`). A frame without a depth map gets an empty prior.

**Scoring against the same sensor.** When the sensor's depth is also the ground truth, a run that fed
it to the network would score the network on what it was given. ``holdout_cell > 0`` withholds a
checkerboard of cells from the prior (:func:`holdout_mask_hw`: cells of ``holdout_cell`` in
normalised image coordinates, i.e. the same scene directions at any resolution), and the run then
scores only the withheld pixels: the network must fill them from the views and the neighbouring
sensor depth (``monoprior run --prior sensor --sensor-holdout``).
"""

from __future__ import annotations

import hashlib
from typing import Callable, Sequence

import numpy as np
import torch

from ..geometry import Remap, intrinsics_pixel_map
from .base import MonoPrior, PriorOutput, check_inputs
from .fastdepth import depth_to_prior_output

# (depth_hw float32 metres, NaN or <= 0 invalid; its 3x3 intrinsics at its own resolution) of a frame id,
# or None when the frame has no depth map
DepthLookup = Callable[[str], "tuple[np.ndarray, np.ndarray] | None"]


def holdout_mask_hw(K_33: np.ndarray, hw: tuple[int, int], cell: float) -> np.ndarray:
    """``(H, W)`` bool, True on the withheld cells of a checkerboard in normalised image coordinates
    (``((u - cx) / fx, (v - cy) / fy)`` in cells of side ``cell``, withheld where the cell indices'
    sum is odd), so one scene direction is withheld or not whatever the map's resolution."""
    K = np.asarray(K_33, dtype=np.float64)
    h, w = int(hw[0]), int(hw[1])
    x = (np.arange(w) - K[0, 2]) / K[0, 0]
    y = (np.arange(h) - K[1, 2]) / K[1, 1]
    cx = np.floor(x / cell).astype(np.int64)
    cy = np.floor(y / cell).astype(np.int64)
    return ((cy[:, None] + cx[None, :]) % 2) == 1


def resample_depth(depth_hw: np.ndarray, K_depth_33: np.ndarray, K_33: np.ndarray, hw: tuple[int, int],
                   remap: Remap | None = None) -> np.ndarray:
    """A depth map of one camera (``K_depth_33`` at its own size) sampled at the pixel centres of a
    ``hw`` image of the same camera with intrinsics ``K_33`` (nearest, through
    :func:`~monoprior.geometry.intrinsics_pixel_map`); 0 where invalid or outside. ``remap``: the
    prepared :class:`~monoprior.geometry.Remap` of that camera pair, when the caller keeps one."""
    if remap is None:
        remap = Remap(intrinsics_pixel_map(K_depth_33, K_33, hw), depth_hw.shape)
    out = remap.nearest(depth_hw, fill=0.0)
    return np.where(np.isfinite(out) & (out > 0), out, np.float32(0.0)).astype(np.float32)


class SensorPrior(MonoPrior):
    """``SensorPrior(depth_of, holdout_cell=0.0)`` (module docstring); ``predict`` needs ``frame_ids``."""

    name = "sensor"
    needs_weights = False

    def __init__(self, depth_of: DepthLookup | None = None, weights=None, device="cpu", holdout_cell: float = 0.0,
                 normal_sigma: float = 1.0, source: str = ""):
        super().__init__(device)
        if depth_of is None:
            raise ValueError("prior 'sensor' reads the sequence's own depth maps: it is built by the run, "
                             "for a sequence that has them (monoprior run --prior sensor)")
        if holdout_cell < 0:
            raise ValueError(f"holdout_cell must be >= 0, got {holdout_cell}")
        self.depth_of = depth_of
        self.holdout_cell = float(holdout_cell)
        self._remaps: dict = {}  # (K_depth, K, sizes) -> Remap: one per camera pair, not per frame
        self.normal_sigma = normal_sigma
        tag = f"{source}|holdout={self.holdout_cell:g}|sigma={normal_sigma:g}"
        self.weights_id = "sensor-" + hashlib.sha256(tag.encode()).hexdigest()[:12]

    def predict(self, image_b3hw: torch.Tensor, K_b44: torch.Tensor, frame_ids: Sequence[str] | None = None) -> PriorOutput:
        check_inputs(image_b3hw, K_b44)
        if frame_ids is None or len(frame_ids) != image_b3hw.shape[0]:
            raise ValueError("prior 'sensor' needs frame_ids, one per image")
        b, _, h, w = image_b3hw.shape
        maps = []
        for i, fid in enumerate(frame_ids):
            got = self.depth_of(str(fid))
            K = K_b44[i, :3, :3].detach().cpu().double().numpy()
            if got is None:
                maps.append(np.zeros((h, w), np.float32))
                continue
            key = (np.asarray(got[1], np.float64).tobytes(), K.tobytes(), got[0].shape, (h, w))
            if key not in self._remaps:
                self._remaps[key] = Remap(intrinsics_pixel_map(got[1], K, (h, w)), got[0].shape)
            d = resample_depth(got[0], got[1], K, (h, w), self._remaps[key])
            if self.holdout_cell > 0:
                d = np.where(holdout_mask_hw(K, (h, w), self.holdout_cell), np.float32(0.0), d)
            maps.append(d)
        depth = torch.from_numpy(np.stack(maps))[:, None].to(self.device)
        K4 = K_b44.to(self.device, torch.float32)
        if K4.shape[-1] == 3:
            from ..geometry import K_33_to_44

            K4 = K_33_to_44(K4)
        with torch.no_grad():
            out = depth_to_prior_output(depth, K4, (h, w), normal_sigma=self.normal_sigma)
        return out.to(image_b3hw.device)


def sequence_depth_lookup(seq) -> DepthLookup:
    """A :data:`DepthLookup` over a :class:`~monoprior.io.sequence.PosedSequence`'s depth maps (read
    when asked; a frame without one, or whose map cannot be read, gives None)."""
    from ..io.errors import InputError
    from ..io.sensors import depth_intrinsics

    by_id = {r.frame_id: r for r in seq.records if r.depth_path is not None}

    def lookup(frame_id: str):
        rec = by_id.get(frame_id)
        if rec is None:
            return None
        try:
            d = seq.load_depth(rec)
        except InputError:
            return None
        if d is None:
            return None
        return np.asarray(d, dtype=np.float32), np.asarray(depth_intrinsics(rec, d.shape), dtype=np.float64)

    return lookup


__all__ = ["SensorPrior", "holdout_mask_hw", "resample_depth", "sequence_depth_lookup"]
