"""Nearest-neighbour resizing of depth maps and masks, one rule for the whole project.

**Index rule**: output index ``i`` of an axis resized from ``n_in`` to ``n_out`` reads input index
``floor(i * s)`` with ``s = n_in / n_out`` computed in float32, clamped to ``n_in - 1`` (2x
upsampling reads ``i // 2``): exactly ``torch.nn.functional.interpolate(mode="nearest")``, the
rule of SimpleRecon's test protocol. It is *not* centre-aligned (``"nearest-exact"``): a 2x
downsampling keeps the top-left pixel of each 2x2 cell. Values are copied, never blended, so NaN and
0 (invalid depth) stay where they were and invalid pixels never mix with valid ones.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def _resize_tensor(t: torch.Tensor, size_hw: tuple[int, int]) -> torch.Tensor:
    if t.dim() < 2:
        raise ValueError(f"resize_nearest needs at least (H, W), got shape {tuple(t.shape)}")
    lead = t.shape[:-2]
    x = t.reshape(1, -1, *t.shape[-2:])
    dt = x.dtype
    if not dt.is_floating_point:  # interpolate has no nearest kernel for every integer type
        x = x.to(torch.float64)
    out = F.interpolate(x, size=tuple(size_hw), mode="nearest")
    return out.to(dt).reshape(*lead, *size_hw)


def resize_nearest(x, size_hw: tuple[int, int]):
    """``x`` (numpy array or torch tensor) resized to ``size_hw`` = (H, W) over its **last two axes**
    (``(H, W)``, ``(B, 1, H, W)``, ...) by the module's index rule; same type, dtype and device as
    ``x``. Returns ``x`` itself when it already has that size."""
    size_hw = (int(size_hw[0]), int(size_hw[1]))
    if tuple(x.shape[-2:]) == size_hw:
        return x
    if isinstance(x, torch.Tensor):
        return _resize_tensor(x, size_hw)
    a = np.ascontiguousarray(x)
    t = torch.from_numpy(a if a.flags.writeable else a.copy())
    return _resize_tensor(t, size_hw).numpy()
