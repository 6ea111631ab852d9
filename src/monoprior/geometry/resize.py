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


def aspect_size(width: int, height: int, pixels: int, multiple: int) -> tuple[int, int]:
    """``(W, H)``, both positive multiples of ``multiple``, for resizing a ``width x height`` image to
    about ``pixels`` pixels without distorting it: of the sizes around the exact
    ``sqrt(pixels * a) x sqrt(pixels / a)`` (``a = width / height``), the one with the least
    ``|log(W / H / a)| + |log(W * H / pixels)|`` (relative aspect error plus relative pixel-count
    error; ties to the smaller). A size whose aspect is already exact at that pixel count is returned
    unchanged: ``aspect_size(640, 480, 256 * 192, 32) == (256, 192)``."""
    import math

    width, height, pixels, multiple = int(width), int(height), int(pixels), int(multiple)
    if min(width, height, pixels, multiple) <= 0:
        raise ValueError(f"aspect_size needs positive sizes, got {width}x{height}, {pixels} pixels, multiple {multiple}")
    a = width / height
    h0, w0 = math.sqrt(pixels / a) / multiple, math.sqrt(pixels * a) / multiple
    best = None
    for hm in {max(1, math.floor(h0)), max(1, math.ceil(h0))}:
        for wm in {max(1, math.floor(w0)), max(1, math.ceil(w0)), max(1, round(hm * a))}:
            W, H = wm * multiple, hm * multiple
            cost = abs(math.log(W / H / a)) + abs(math.log(W * H / pixels))
            key = (round(cost, 12), W * H, W)
            if best is None or key < best[0]:
                best = (key, (W, H))
    return best[1]
