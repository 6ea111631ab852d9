"""Depth registration: a depth map seen by one camera re-projected into another (two-camera RGB-D
sensors such as the Kinect v1, whose depth camera sits beside the colour camera)."""

from __future__ import annotations

import numpy as np


def register_depth(depth_hw: np.ndarray, K_depth_33: np.ndarray, color_T_depth_44: np.ndarray,
                   K_color_33: np.ndarray, out_wh: tuple[int, int]) -> np.ndarray:
    """The depth map of a camera with intrinsics ``K_color`` (output size ``out_wh`` = (width,
    height)) placed at ``color_T_depth`` (maps depth-camera points into the colour camera) from the
    depth image ``depth_hw`` (metres, NaN or <= 0 invalid) of a camera with ``K_depth``.

    Every valid depth pixel (integer pixel centres) is back-projected, moved into the colour camera
    and splatted to its nearest colour pixel; where several land on one pixel the nearest surface
    wins (z-buffer), so surfaces the colour camera cannot see are not written. Values are never
    blended or interpolated; pixels no depth sample reaches are NaN. Vectorised (no loop over
    pixels). Returns float32 (height, width) z-depth in the colour camera.
    """
    d = np.asarray(depth_hw, dtype=np.float32)
    Kd = np.asarray(K_depth_33, dtype=np.float64)
    Kc = np.asarray(K_color_33, dtype=np.float64)
    T = np.asarray(color_T_depth_44, dtype=np.float64)
    w, h = int(out_wh[0]), int(out_wh[1])
    vv, uu = np.nonzero(np.isfinite(d) & (d > 0))
    z = d[vv, uu]
    # float32 is ample here (1e-4 px, 1e-7 relative depth) and halves the memory traffic
    P = np.empty((3, z.size), dtype=np.float32)
    P[0] = (uu - Kd[0, 2]) * (1.0 / Kd[0, 0]) * z
    P[1] = (vv - Kd[1, 2]) * (1.0 / Kd[1, 1]) * z
    P[2] = z
    Q = T[:3, :3].astype(np.float32) @ P + T[:3, 3:4].astype(np.float32)
    zc = Q[2]
    front = zc > 1e-6
    inv_z = 1.0 / np.where(front, zc, 1.0)
    u = np.rint((Kc[0, 0] * Q[0] + Kc[0, 1] * Q[1]) * inv_z + Kc[0, 2])
    v = np.rint(Kc[1, 1] * Q[1] * inv_z + Kc[1, 2])
    ok = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    idx = v[ok].astype(np.int64) * w + u[ok].astype(np.int64)
    zbuf = np.full(w * h, np.inf, dtype=np.float32)
    np.minimum.at(zbuf, idx, zc[ok])  # z-buffer: the nearest surface of each pixel
    out = np.where(np.isfinite(zbuf), zbuf, np.nan).astype(np.float32)
    return out.reshape(h, w)


def intrinsics_pixel_map(K_from_33: np.ndarray, K_to_33: np.ndarray, to_hw: tuple[int, int]) -> np.ndarray:
    """(height, width, 2) float64: for each pixel of an image of ``to_hw`` = (height, width) taken
    with intrinsics ``K_to``, the (u, v) where the same ray meets an image taken with ``K_from`` from
    the same optical centre and orientation (two pinholes of one camera, e.g. ScanNet's colour and
    depth images). Integer pixel centres; feed it to :class:`~monoprior.geometry.distortion.Remap` to
    sample (nearest for depth)."""
    h, w = int(to_hw[0]), int(to_hw[1])
    M = np.asarray(K_from_33, dtype=np.float64) @ np.linalg.inv(np.asarray(K_to_33, dtype=np.float64))
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    p = M @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    return np.stack([p[0] / p[2], p[1] / p[2]], -1).reshape(h, w, 2)


__all__ = ["intrinsics_pixel_map", "register_depth"]
