"""nerfstudio / instant-ngp ``transforms.json``.

Global intrinsics ``fl_x, fl_y, cx, cy, w, h`` (optionally overridden per frame), ``frames`` with
``file_path`` (relative to the json's folder), ``transform_matrix`` (4x4 camera-to-world with
OpenGL camera axes: x right, y up, z backward) and optional ``depth_file_path`` (uint16 PNG,
millimetres by default as in nerfstudio's ``depth_unit_scale_factor=1e-3``; ``depth_scale=``).

Conversions: poses ``world_T_cam_cv = world_T_cam_gl @ diag(1, -1, -1, 1)``
(:func:`~monoprior.geometry.poses.opengl_to_opencv_pose_np`); nerfstudio puts pixel centres at
+0.5 (its rays go through ``index + 0.5``), so ``cx_ours = cx - 0.5``, ``cy_ours = cy - 0.5``.
Distortion: with ``camera_model`` OPENCV (the default) the coefficients ``k1 k2 k3 p1 p2`` (global or
per frame) are OpenCV's Brown-Conrady model and are removed from colour and depth at load time, K
kept (``undistort=False`` keeps them); a nonzero ``k4`` (nerfstudio's r^8 term, not OpenCV's) or
a fisheye model is not applied (a note says so). Scale is
whatever produced the file (COLMAP via ns-process-data: arbitrary) unless ``scale=`` is given.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ...geometry.distortion import LensDistortion
from ...geometry.poses import opengl_to_opencv_pose_np
from ..errors import InputError
from ..paths import escapes
from ..sequence import FrameRecord, frame_id_from_path
from ._common import K_from, ReaderOptions, Skips, depth_scale, finish, read_text

NAME = "nerfstudio"
DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")


def _json_path(path: Path) -> Path:
    return path if path.is_file() else path / "transforms.json"


def detect(path: Path) -> bool:
    p = _json_path(path)
    if not p.is_file() or p.suffix.lower() != ".json":
        return False
    if p.name == "transforms.json":
        return True
    try:
        head = p.read_text(errors="replace")[:100_000]
    except OSError:
        return False
    return "transform_matrix" in head


def load_json(path: Path):
    try:
        return json.loads(read_text(path))
    except json.JSONDecodeError as e:
        raise InputError(path, f"invalid JSON (line {e.lineno}: {e.msg})") from None
    except RecursionError:
        raise InputError(path, "JSON is nested too deeply") from None


def _number(v, what: str, where) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise InputError(where, f"{what} is not a number: {v!r}"[:200]) from None
    return x


def _K(d: dict, base: dict, where) -> np.ndarray:
    def get(k):
        v = d.get(k, base.get(k))
        if v is None:
            raise InputError(where, f"intrinsics field {k!r} missing (globally and for the frame)")
        try:
            return float(v)
        except (TypeError, ValueError):
            raise InputError(where, f"intrinsics field {k!r} is not a number: {v!r}") from None

    fx = get("fl_x")
    fy = _number(d.get("fl_y", base.get("fl_y", fx)), "intrinsics field 'fl_y'", where)
    return K_from(fx, fy, get("cx") - 0.5, get("cy") - 0.5)


def _distortion(d: dict, base: dict, where) -> tuple[LensDistortion | None, str | None]:
    """(the frame's Brown-Conrady distortion or None, why a nonzero one is not applied or None)."""
    c = {k: _number(d.get(k, base.get(k, 0)) or 0, f"distortion coefficient {k!r}", where) for k in DISTORTION_KEYS}
    if not any(c.values()):
        return None, None
    model = str(d.get("camera_model", base.get("camera_model", "OPENCV")))
    if model != "OPENCV" or c["k4"] != 0:
        return None, f"camera model {model} has distortion coefficients that are not applied (only OPENCV k1 k2 k3 p1 p2 is)"
    try:
        return LensDistortion("nerfstudio OPENCV", (c["k1"], c["k2"], c["p1"], c["p2"], c["k3"])), None
    except ValueError as e:
        raise InputError(where, str(e)) from None


def read(path: Path, opts: ReaderOptions):
    jp = _json_path(Path(path))
    meta = load_json(jp)
    root = jp.parent
    frames = meta.get("frames") if isinstance(meta, dict) else None
    if not isinstance(frames, list):
        raise InputError(jp, "has no 'frames' list")
    K_opt = opts.explicit_K()
    notes = ["poses converted from OpenGL to OpenCV camera axes; cx, cy shifted by -0.5 (nerfstudio pixel centres)"]
    dist_notes: set[str] = set()
    ds = depth_scale(opts, 1000.0)
    skips = Skips(strict=opts.strict)
    recs = []
    for i, f in enumerate(frames):
        where = f"{jp} frame {i}"
        if not isinstance(f, dict) or "file_path" not in f or "transform_matrix" not in f:
            raise InputError(jp, f"frame {i} lacks file_path or transform_matrix")
        try:
            T_gl = np.asarray(f["transform_matrix"], dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(jp, f"frame {i}: transform_matrix is not numeric") from None
        if T_gl.shape == (3, 4):
            T_gl = np.vstack([T_gl, [0, 0, 0, 1]])
        if T_gl.shape != (4, 4):
            raise InputError(jp, f"frame {i}: transform_matrix has shape {T_gl.shape}, expected 4x4")
        T = opengl_to_opencv_pose_np(T_gl)
        K = K_opt if K_opt is not None else _K(f, meta, where)
        dist, why = _distortion(f, meta, where)
        if why:
            dist_notes.add(why)
        elif dist is not None and K_opt is not None:
            dist_notes.add("explicit K given: the distortion coefficients are not applied")
            dist = None
        elif dist is not None:
            dist_notes.add(f"undistorted: {dist.describe()}, K kept" if opts.undistort else
                           "distortion coefficients NOT removed (undistort=False)")
        dp = f.get("depth_file_path")
        if not isinstance(f["file_path"], str) or not f["file_path"] or not (dp is None or isinstance(dp, str)):
            raise InputError(jp, f"frame {i}: file_path / depth_file_path must be non-empty strings")
        if not opts.allow_outside and (escapes(f["file_path"]) or (dp and escapes(dp))):
            skips.add(frame_id_from_path(f["file_path"]), "file path leaves the sequence folder (allow_outside=True permits it)", jp)
            continue
        c = root / f["file_path"]
        size = None
        w, h = f.get("w", meta.get("w")), f.get("h", meta.get("h"))
        if w and h:
            w, h = _number(w, "w", where), _number(h, "h", where)
            if not (np.isfinite(w) and np.isfinite(h) and w >= 1 and h >= 1 and w == int(w) and h == int(h)):
                raise InputError(where, f"image size w={w!r} h={h!r} is not two positive integers")
            size = (int(w), int(h))
        recs.append(FrameRecord(frame_id=frame_id_from_path(c), color_path=c, world_T_cam=T, K_color=K,
                                color_size=None if i == 0 else size, depth_path=root / dp if dp else None, depth_scale=ds,
                                undistort=dist if opts.undistort else None))
    has_depth = any(r.depth_path is not None for r in recs)
    notes += sorted(dist_notes)
    return finish(root.name, root, NAME, recs, opts, skips=skips, notes=notes,
                  scale_known=opts.scale is not None or has_depth)
