"""Lens distortion (OpenCV's Brown-Conrady model) and the remaps that remove it from images and depth.

Coefficients are OpenCV's vector ``(k1, k2, p1, p2[, k3[, k4, k5, k6]])`` (4, 5 or 8 numbers): a ray
with normalised pinhole coordinates ``(x, y)``, ``r^2 = x^2 + y^2``, is imaged at

    x_d = x * (1 + k1 r^2 + k2 r^4 + k3 r^6) / (1 + k4 r^2 + k5 r^4 + k6 r^6) + 2 p1 x y + p2 (r^2 + 2 x^2)
    y_d = y * (same radial factor) + p1 (r^2 + 2 y^2) + 2 p2 x y

and then at pixel ``K [x_d, y_d, 1]``. The maths is kornia's (``kornia.geometry.calibration``), which
works on pixel coordinates relative to K's principal point, so it holds in our integer-pixel-centre
convention whenever K is in that convention (see :mod:`.camera`). kornia's inverse is a fixed-point
iteration with no convergence test; :func:`undistort_pixels` runs it long enough and marks the pixels
where it did not converge.

Undistorted images keep the same K (as ``cv2.undistort`` does): each output pixel samples the
distorted input at :func:`distort_pixels` of its own position (:func:`undistortion_map`); output
pixels whose ray falls outside the input, or beyond the radius where the radial model folds back,
have no value (0 in colour, NaN in depth).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .camera import pixels_to_grid_sample

_LENGTHS = (4, 5, 8)


@dataclass(frozen=True)
class LensDistortion:
    """A lens's Brown-Conrady distortion: ``model`` names its source (e.g. ``"TUM fr1"``,
    ``"COLMAP OPENCV"``), ``coeffs`` is OpenCV's ``(k1, k2, p1, p2[, k3[, k4, k5, k6]])``."""

    model: str
    coeffs: tuple[float, ...]

    def __post_init__(self):
        c = tuple(float(v) for v in self.coeffs)
        if len(c) not in _LENGTHS:
            raise ValueError(f"distortion needs 4, 5 or 8 OpenCV coefficients (k1 k2 p1 p2 [k3 [k4 k5 k6]]), got {len(c)}")
        if not all(math.isfinite(v) for v in c):
            raise ValueError(f"distortion coefficients must be finite, got {c}")
        object.__setattr__(self, "coeffs", c)

    @property
    def is_identity(self) -> bool:
        return all(v == 0.0 for v in self.coeffs)

    def describe(self) -> str:
        names = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")
        return f"{self.model} (" + " ".join(f"{n}={v:.6g}" for n, v in zip(names, self.coeffs) if v != 0.0 or n in names[:4]) + ")"


def _coeffs(dist) -> tuple[float, ...]:
    c = dist.coeffs if isinstance(dist, LensDistortion) else tuple(float(v) for v in np.ravel(dist))
    if len(c) not in _LENGTHS:
        raise ValueError(f"distortion needs 4, 5 or 8 OpenCV coefficients, got {len(c)}")
    return c


def _t(a) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a, dtype=np.float64))


def distort_pixels(pix_n2: np.ndarray, K_33: np.ndarray, dist) -> np.ndarray:
    """Where a lens with ``dist`` images the rays of ideal pinhole pixels ``pix_n2`` (N, 2) -> (N, 2)."""
    from kornia.geometry.calibration import distort_points

    p = np.asarray(pix_n2, dtype=np.float64).reshape(-1, 2)
    return distort_points(_t(p), _t(K_33), _t(_coeffs(dist))).numpy()


def undistort_pixels(pix_n2: np.ndarray, K_33: np.ndarray, dist, iters: int = 60, tol_px: float = 1e-4) -> np.ndarray:
    """Ideal pinhole pixels (N, 2) of measured (distorted) pixels; NaN where the inverse did not
    converge (``distort_pixels`` of the answer is more than ``tol_px`` from the input)."""
    from kornia.geometry.calibration import undistort_points

    p = np.asarray(pix_n2, dtype=np.float64).reshape(-1, 2)
    c = _coeffs(dist)
    out = undistort_points(_t(p), _t(K_33), _t(c), num_iters=int(iters)).numpy()
    back = distort_pixels(out, K_33, c)
    bad = ~(np.abs(back - p).max(1) <= tol_px) | (_norm_radius(out, K_33) >= monotonic_radius(c))
    out[bad] = np.nan
    return out


def monotonic_radius(dist, r_max: float = 4.0, samples: int = 4001) -> float:
    """Normalised radius (``tan`` of the angle off the optical axis) up to which the radial model
    ``r * radial(r)`` increases; beyond it the model folds back and means nothing (inf if it never
    does below ``r_max``)."""
    c = _coeffs(dist)
    k = list(c) + [0.0] * (8 - len(c))
    k1, k2, _, _, k3, k4, k5, k6 = k
    r = np.linspace(0.0, r_max, samples)
    r2 = r * r
    with np.errstate(divide="ignore", invalid="ignore"):
        g = r * (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
    dec = np.nonzero(~(np.diff(g) > 0))[0]
    return float(r[dec[0]]) if dec.size else math.inf


def _norm_radius(pix_n2: np.ndarray, K_33: np.ndarray) -> np.ndarray:
    K = np.asarray(K_33, dtype=np.float64)
    x = (pix_n2[:, 0] - K[0, 2]) / K[0, 0]
    y = (pix_n2[:, 1] - K[1, 2]) / K[1, 1]
    return np.sqrt(x * x + y * y)


def undistortion_map(K_33: np.ndarray, dist, width: int, height: int, K_new_33: np.ndarray | None = None) -> np.ndarray:
    """(height, width, 2) float32: for each pixel of the undistorted image (intrinsics ``K_new``,
    default ``K``), the (u, v) in the distorted image to sample; NaN where that lies outside the
    input image or beyond :func:`monotonic_radius`."""
    Kn = np.asarray(K_33 if K_new_33 is None else K_new_33, dtype=np.float64)
    K = np.asarray(K_33, dtype=np.float64)
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    pix = np.stack([u.ravel(), v.ravel()], 1)
    # the undistorted pixel's ray in K_new, imaged through K's lens
    ray = np.stack([(pix[:, 0] - Kn[0, 2]) / Kn[0, 0], (pix[:, 1] - Kn[1, 2]) / Kn[1, 1]], 1)
    pinhole = np.stack([ray[:, 0] * K[0, 0] + K[0, 2], ray[:, 1] * K[1, 1] + K[1, 2]], 1)
    m = distort_pixels(pinhole, K, dist)
    bad = (np.sqrt((ray * ray).sum(1)) >= monotonic_radius(dist))
    bad |= ~((m[:, 0] >= -0.5) & (m[:, 0] <= width - 0.5) & (m[:, 1] >= -0.5) & (m[:, 1] <= height - 0.5))
    m[bad] = np.nan
    return m.reshape(height, width, 2).astype(np.float32)


class Remap:
    """A sampling map ``map_hw2`` (for each output pixel the (u, v) to read in a source image of
    ``src_hw``, integer pixel centres, NaN for none) prepared once to be applied to many images:
    :meth:`bilinear` for colour, :meth:`nearest` for depth (values are never blended)."""

    def __init__(self, map_hw2: np.ndarray, src_hw: tuple[int, int] | None = None):
        m = np.asarray(map_hw2, dtype=np.float64)
        self.out_hw = m.shape[:2]
        self.src_hw = tuple(src_hw) if src_hw is not None else self.out_hw
        h, w = self.src_hw
        ok = np.isfinite(m).all(-1)
        ui = np.rint(np.where(ok, m[..., 0], -1.0)).astype(np.int64)
        vi = np.rint(np.where(ok, m[..., 1], -1.0)).astype(np.int64)
        ok &= (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
        self._valid = ok.ravel()
        self._flat = (vi * w + ui).ravel()[self._valid]
        pix = np.moveaxis(np.where(np.isfinite(m), m, -1e6), -1, 0).astype(np.float32)
        # grid_sample's normalised grid, once (zeros padding: no value outside the source)
        self._grid = pixels_to_grid_sample(torch.from_numpy(np.ascontiguousarray(pix))[None], h, w)

    @property
    def inside_hw(self) -> np.ndarray:
        """(H, W) bool of the output: True where the map reads a pixel of the source image."""
        return self._valid.reshape(self.out_hw)

    def nearest(self, values_hw: np.ndarray, fill: float = np.nan) -> np.ndarray:
        """Nearest-pixel sampling of a (H, W) map; ``fill`` where there is no source pixel. float32."""
        d = np.asarray(values_hw)
        if d.shape != self.src_hw:
            raise ValueError(f"image is {d.shape}, the remap was prepared for {self.src_hw}")
        out = np.full(self._valid.size, fill, dtype=np.float32)
        out[self._valid] = d.ravel()[self._flat]
        return out.reshape(self.out_hw)

    def bilinear(self, image_hwc: np.ndarray) -> np.ndarray:
        """Bilinear sampling of an (H, W) or (H, W, C) image, 0 outside; keeps the input's dtype."""
        a = np.asarray(image_hwc)
        chw = a[None].astype(np.float32) if a.ndim == 2 else np.moveaxis(a, -1, 0).astype(np.float32)
        if a.shape[:2] != self.src_hw:
            raise ValueError(f"image is {a.shape[:2]}, the remap was prepared for {self.src_hw}")
        out = torch.nn.functional.grid_sample(torch.from_numpy(np.ascontiguousarray(chw))[None], self._grid, mode="bilinear",
                                              padding_mode="zeros", align_corners=False)
        o = out[0].numpy()
        o = o[0] if a.ndim == 2 else np.moveaxis(o, 0, -1)
        if np.issubdtype(a.dtype, np.integer):
            info = np.iinfo(a.dtype)
            o = np.clip(np.rint(o), info.min, info.max)
        return np.ascontiguousarray(o.astype(a.dtype))


def remap_bilinear(image_hwc: np.ndarray, map_hw2: np.ndarray) -> np.ndarray:
    """Sample an image (H, W) or (H, W, C) bilinearly at ``map_hw2`` (integer pixel centres);
    0 where the map is NaN or outside. The output has the map's size and the input's dtype."""
    return Remap(map_hw2, np.asarray(image_hwc).shape[:2]).bilinear(image_hwc)


def remap_nearest(values_hw: np.ndarray, map_hw2: np.ndarray, fill: float = np.nan) -> np.ndarray:
    """Nearest-pixel sampling of a (H, W) map (depth: values are never blended) at ``map_hw2``;
    ``fill`` where the map is NaN or falls outside. Returns float32 of the map's size."""
    return Remap(map_hw2, np.asarray(values_hw).shape).nearest(values_hw, fill)


__all__ = ["LensDistortion", "Remap", "distort_pixels", "monotonic_radius", "remap_bilinear", "remap_nearest",
           "undistort_pixels", "undistortion_map"]
