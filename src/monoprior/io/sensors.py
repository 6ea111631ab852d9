"""Cameras that are not one ideal pinhole: lens distortion removed and depth registered at load time.

A reader describes what it knows in the :class:`~monoprior.io.sequence.FrameRecord`; the default
loaders of :class:`~monoprior.io.sequence.PosedSequence` (:func:`load_color`, :func:`load_depth`)
apply it, so every consumer (training, evaluation, fusion, ``inspect --check``) sees the same thing:
an undistorted colour image with intrinsics ``K_color``, and depth in the colour camera.

* ``record.undistort`` (:class:`~monoprior.geometry.distortion.LensDistortion`): the colour lens's
  distortion; ``K_color`` is its pinhole part and is kept (no new K). When the depth image is
  registered to the (distorted) colour image, as TUM's is, it is undistorted with the same model at
  its own intrinsics, by nearest-pixel sampling (depths are never blended).
* ``record.depth_sensor`` (:class:`DepthSensor`): the raw depth image comes from its own camera
  (7-Scenes' Kinect depth camera); it is re-projected into the colour camera with a z-buffer
  (:func:`~monoprior.geometry.registration.register_depth`) at ``DepthSensor.out_wh`` with the
  record's ``depth_K`` (``K_depth``, or ``K_color`` when that is None).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from ..geometry.camera import scale_intrinsics
from ..geometry.distortion import LensDistortion, Remap, undistortion_map
from ..geometry.registration import register_depth
from .images import image_size, read_color, read_depth_record


@dataclass(frozen=True, eq=False)
class DepthSensor:
    """The raw depth image's own camera, when it is not the colour camera.

    ``K_33``: intrinsics of the raw depth image; ``color_T_depth``: 4x4 rigid transform taking points
    of the depth camera into the colour camera; ``out_wh``: size of the registered depth map (the
    colour image's, or the colour camera at another resolution with the record's ``K_depth``);
    ``model``: where the calibration comes from (reported by ``inspect``); ``distortion``: the depth
    lens's own distortion, removed before registering (None: none known).
    """

    K_33: np.ndarray
    color_T_depth: np.ndarray
    out_wh: tuple[int, int] | None
    model: str
    distortion: LensDistortion | None = None

    def describe(self) -> str:
        t = self.color_T_depth[:3, 3]
        R = self.color_T_depth[:3, :3]
        ang = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))
        return (f"{self.model}: depth camera fx={self.K_33[0, 0]:.1f} fy={self.K_33[1, 1]:.1f} "
                f"cx={self.K_33[0, 2]:.1f} cy={self.K_33[1, 2]:.1f}, colour_T_depth translation "
                f"({t[0]:+.4f}, {t[1]:+.4f}, {t[2]:+.4f}) m, rotation {ang:.2f} deg")


_REMAPS: OrderedDict = OrderedDict()
_REMAPS_MAX = 8


def undistortion_remap(K_33: np.ndarray, dist: LensDistortion, width: int, height: int) -> Remap:
    """The :class:`~monoprior.geometry.distortion.Remap` that undistorts images of a camera (its
    :func:`~monoprior.geometry.distortion.undistortion_map`), prepared once per camera and size."""
    key = (np.asarray(K_33, dtype=np.float64).tobytes(), dist.coeffs, int(width), int(height))
    r = _REMAPS.get(key)
    if r is None:
        r = Remap(undistortion_map(K_33, dist, int(width), int(height)))
        _REMAPS[key] = r
        while len(_REMAPS) > _REMAPS_MAX:
            _REMAPS.popitem(last=False)
    else:
        _REMAPS.move_to_end(key)
    return r


def depth_intrinsics(record, depth_shape_hw) -> np.ndarray:
    """Intrinsics of a depth map of ``record`` with shape ``depth_shape_hw`` (its ``K_depth``, or
    ``K_color`` rescaled when the depth map has another resolution than the colour image)."""
    if record.K_depth is not None:
        return record.K_depth
    h, w = depth_shape_hw
    cw, ch = record.color_size if record.color_size else image_size(record.color_path)
    if (cw, ch) == (w, h):
        return record.K_color
    return scale_intrinsics(record.K_color.copy(), w / cw, h / ch)


def load_color(record) -> np.ndarray:
    """The record's colour image, undistorted when ``record.undistort`` says so."""
    img = read_color(record.color_path)
    dist = getattr(record, "undistort", None)
    if dist is None or dist.is_identity:
        return img
    h, w = img.shape[:2]
    return undistortion_remap(record.K_color, dist, w, h).bilinear(img)


def probe_color(record) -> None:
    """:func:`load_color`'s cheap check: the colour file exists and its header reads (InputError if
    not). Damaged pixel data behind a good header shows only when the frame is decoded."""
    image_size(record.color_path)


def load_depth(record) -> np.ndarray | None:
    """The record's depth in the colour camera: registered (``depth_sensor``) or undistorted with
    the colour lens (``undistort``), else as stored. Float32 metres, NaN invalid."""
    d = read_depth_record(record)
    if d is None:
        return None
    sensor = getattr(record, "depth_sensor", None)
    if sensor is not None:
        if sensor.distortion is not None and not sensor.distortion.is_identity:
            d = undistortion_remap(sensor.K_33, sensor.distortion, d.shape[1], d.shape[0]).nearest(d)
        K_out = record.K_depth if record.K_depth is not None else record.K_color
        out_wh = sensor.out_wh or record.color_size or image_size(record.color_path)
        return register_depth(d, sensor.K_33, sensor.color_T_depth, K_out, out_wh)
    dist = getattr(record, "undistort", None)
    if dist is None or dist.is_identity:
        return d
    return undistortion_remap(depth_intrinsics(record, d.shape), dist, d.shape[1], d.shape[0]).nearest(d)


__all__ = ["DepthSensor", "undistortion_remap", "depth_intrinsics", "load_color", "load_depth", "probe_color"]
