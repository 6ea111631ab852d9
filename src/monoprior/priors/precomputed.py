"""``precomputed`` (prior maps read from a folder) and ``none`` (no prior).

Folder layout for ``precomputed`` (``weights`` = the folder), one set of files per frame id:

* ``<frame_id>.png``: depth, uint16, millimetres (``depth_scale=1000``), 0 = invalid (required);
* ``<frame_id>_normals.npy``: optional float normals, (H, W, 3) or (3, H, W), camera frame, OpenCV
  axes; flipped to face the camera if needed. Absent: normals from the depth (as for FastDepth);
* ``<frame_id>_confidence.npy``: optional float (2, H, W) or (H, W, 2), the two confidence channels.

Maps may have any resolution: depth is resized with nearest neighbours (no mixing across edges),
normals bilinearly and renormalised. ``predict`` needs ``frame_ids`` (one per image).
:func:`write_precomputed` writes any prior's output in this layout (atomically).
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from ..geometry import face_camera, invert_intrinsics, resize_nearest, unit_vectors
from ..io.atomic import atomic_path
from ..io.errors import InputError
from .base import MonoPrior, PriorOutput, check_inputs, require_weights
from .fastdepth import depth_to_prior_output


def _load_map(path: Path, channels: int) -> np.ndarray:
    try:
        a = np.load(path, allow_pickle=False)
    except Exception as e:
        raise InputError(path, f"cannot read array ({type(e).__name__}: {e})") from None
    if a.ndim == 3 and a.shape[-1] == channels and a.shape[0] != channels:
        a = np.moveaxis(a, -1, 0)
    if a.ndim != 3 or a.shape[0] != channels or not np.issubdtype(a.dtype, np.floating):
        raise InputError(path, f"expected a float ({channels}, H, W) or (H, W, {channels}) array, got {a.shape} {a.dtype}")
    return np.ascontiguousarray(a.astype(np.float32))


class PrecomputedPrior(MonoPrior):
    name = "precomputed"
    needs_weights = True

    def __init__(self, weights=None, device="cpu", depth_scale: float = 1000.0, normal_sigma: float = 1.0):
        super().__init__(device)
        self.root = require_weights(self.name, weights)
        if not self.root.is_dir():
            raise InputError(self.root, "precomputed prior: expected a folder of <frame_id>.png depth maps")
        self.depth_scale = float(depth_scale)
        self.normal_sigma = normal_sigma
        self.weights_id = "dir-" + hashlib.sha256(str(self.root.resolve()).encode()).hexdigest()[:12]

    def predict(self, image_b3hw: torch.Tensor, K_b44: torch.Tensor, frame_ids: Sequence[str] | None = None):
        check_inputs(image_b3hw, K_b44)
        if frame_ids is None or len(frame_ids) != image_b3hw.shape[0]:
            raise ValueError("prior 'precomputed' needs frame_ids, one per image")
        if K_b44.shape[-1] == 3:
            from ..geometry import K_33_to_44

            K_b44 = K_33_to_44(K_b44)
        out_hw = tuple(image_b3hw.shape[-2:])
        outs = [self._one(str(f), K_b44[i:i + 1].float().cpu(), out_hw) for i, f in enumerate(frame_ids)]
        return PriorOutput.cat(outs).to(image_b3hw.device)

    __call__ = predict

    def _one(self, frame_id: str, K_144: torch.Tensor, out_hw) -> PriorOutput:
        from ..io.images import read_depth

        p = self.root / f"{frame_id}.png"
        if not p.is_file():
            raise InputError(p, f"no precomputed depth for frame {frame_id!r}")
        d = read_depth(p, self.depth_scale)
        d = torch.from_numpy(np.nan_to_num(d, nan=0.0))[None, None]
        npath, cpath = self.root / f"{frame_id}_normals.npy", self.root / f"{frame_id}_confidence.npy"
        if npath.is_file():
            depth = resize_nearest(d, out_hw)
            n = torch.from_numpy(_load_map(npath, 3))[None]
            n = F.interpolate(n, size=out_hw, mode="bilinear", align_corners=False)
            n = unit_vectors(n)
            n = face_camera(n, invert_intrinsics(K_144)) * (depth > 0)
            out = PriorOutput(depth, n, torch.zeros(1, 2, *out_hw))
        else:
            out = depth_to_prior_output(d, K_144, out_hw, self.normal_sigma)
            out.depth_b1hw = resize_nearest(d, out_hw)
            out.normals_b3hw = out.normals_b3hw * (out.depth_b1hw > 0)
        if cpath.is_file():
            c = torch.from_numpy(_load_map(cpath, 2))[None]
            out.confidence_b2hw = F.interpolate(c, size=out_hw, mode="bilinear", align_corners=False)
        return out


def write_precomputed(root, frame_id: str, output: PriorOutput, index: int = 0, depth_scale: float = 1000.0,
                      normals: bool = True, confidence: bool = True) -> None:
    """Write item ``index`` of ``output`` as ``<root>/<frame_id>.png`` (+ ``_normals.npy``,
    ``_confidence.npy``), atomically. Depth is rounded to 1/``depth_scale`` m (1 mm by default)."""
    from PIL import Image

    root = Path(root)
    d = output.depth_b1hw[index, 0].detach().float().cpu().numpy()
    q = np.clip(np.round(np.nan_to_num(d, nan=0.0) * depth_scale), 0, 65535).astype(np.uint16)
    with atomic_path(root / f"{frame_id}.png") as tmp:
        Image.fromarray(q).save(tmp)
    if normals:
        with atomic_path(root / f"{frame_id}_normals.npy") as tmp:
            np.save(tmp, output.normals_b3hw[index].detach().float().cpu().numpy())
    if confidence:
        with atomic_path(root / f"{frame_id}_confidence.npy") as tmp:
            np.save(tmp, output.confidence_b2hw[index].detach().float().cpu().numpy())


class NoPrior(MonoPrior):
    """``none``: the SimpleRecon baseline has no prior; outputs are zeros (depth 0 = invalid)."""

    name = "none"
    needs_weights = False

    def __init__(self, weights=None, device="cpu"):
        super().__init__(device)
        if weights is not None:
            raise InputError(weights, "prior 'none' takes no weights")

    def _predict(self, image_b3hw, K_b44):
        b, _, h, w = image_b3hw.shape
        return PriorOutput.empty(b, h, w, device=image_b3hw.device)
