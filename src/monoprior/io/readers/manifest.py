"""The monoprior JSON manifest: bring any posed RGB(-D) data without writing a reader.

Schema (docs/formats.md has the full description)::

    {
      "format": "monoprior-manifest", "version": 1,
      "name": "my_scan",                      # optional
      "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],   # colour intrinsics, integer pixel centres
      "K_depth": [[...]],                     # optional, when depth has other intrinsics
      "distortion": [k1, k2, p1, p2, k3],     # optional, OpenCV lens distortion of the colour images
      "color_T_depth": [[...4x4...]],         # optional: depth from its own camera (K_depth), registered
      "depth_scale": 1000.0,                  # raw PNG value / depth_scale = metres (default 1000)
      "depth_invalid": [0],                   # raw values meaning no depth (default [0])
      "pose_convention": "world_T_cam",       # or "cam_T_world" (default world_T_cam)
      "camera_axes": "opencv",                # or "opengl" (default opencv)
      "frames": [
        {"id": "000000", "color": "rgb/000000.png", "depth": "depth/000000.png",
         "world_T_cam": [[...4x4...]], "K": [[...]], "timestamp": 0.0}
      ]
    }

``distortion`` (4, 5 or 8 OpenCV coefficients) is removed from colour at load time, and from depth
registered to the distorted colour image; ``color_T_depth`` (points of the depth camera into the
colour camera) says depth comes from its own camera with intrinsics ``K_depth``: the loaders
register it into the colour camera (``undistort=False`` / ``register_depth=False`` turn them off).
Per-frame ``K``/``K_depth`` override the global ones; ``id`` defaults to the colour file's frame id;
``pose`` is accepted as a synonym of ``world_T_cam``. Paths are relative to the manifest's folder and
must stay inside it unless ``allow_outside=True``. ``.npy`` depth is read as metres.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ...geometry.distortion import LensDistortion
from ...geometry.poses import GL_TO_CV_44, rigidity_error
from ..errors import InputError
from ..sensors import DepthSensor
from ..sequence import FrameRecord, frame_id_from_path
from ._common import ReaderOptions, Skips, as_K, finish, read_text

NAME = "manifest"
FORMAT_TAG = "monoprior-manifest"
DEFAULT_NAMES = ("monoprior.json", "manifest.json")


def _json_path(path: Path) -> Path | None:
    if path.is_file():
        return path
    for n in DEFAULT_NAMES:
        if (path / n).is_file():
            return path / n
    return None


def detect(path: Path) -> bool:
    p = _json_path(path)
    if p is None or p.suffix.lower() != ".json":
        return False
    try:
        head = p.read_text(errors="replace")[:4096]
    except OSError:
        return False
    return FORMAT_TAG in head


def _resolve(root: Path, rel, where: str, allow_outside: bool) -> Path:
    if not isinstance(rel, str) or not rel:
        raise InputError(where, f"path is not a non-empty string: {rel!r}")
    if "\x00" in rel:
        raise InputError(where, f"path {rel[:60]!r} contains a NUL byte")
    p = Path(rel)
    try:
        full = (p if p.is_absolute() else root / p).resolve()
    except (OSError, RuntimeError) as e:  # symlink loops, names the OS refuses
        raise InputError(where, f"path {rel[:60]!r} cannot be resolved ({type(e).__name__}: {e})") from None
    if not allow_outside:
        try:
            full.relative_to(root.resolve())
        except ValueError:
            raise InputError(where, f"path {rel!r} leaves the manifest's folder (pass allow_outside=True to permit it)") from None
    return full


def _matrix(v, shape, where: str) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(where, "is not a numeric matrix") from None
    if a.shape == (shape[0] * shape[1],):
        a = a.reshape(shape)
    if a.shape != shape:
        raise InputError(where, f"has shape {a.shape}, expected {shape[0]}x{shape[1]}")
    return a


def read(path: Path, opts: ReaderOptions):
    jp = _json_path(Path(path))
    if jp is None:
        raise InputError(path, f"no manifest ({' or '.join(DEFAULT_NAMES)})")
    try:
        meta = json.loads(read_text(jp))
    except json.JSONDecodeError as e:
        raise InputError(jp, f"invalid JSON (line {e.lineno}: {e.msg})") from None
    except RecursionError:
        raise InputError(jp, "JSON is nested too deeply") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list):
        raise InputError(jp, "manifest must be a JSON object with a 'frames' list")
    if meta.get("format", FORMAT_TAG) != FORMAT_TAG:
        raise InputError(jp, f"format is {meta.get('format')!r}, expected {FORMAT_TAG!r}")
    root = jp.parent
    conv = meta.get("pose_convention", "world_T_cam")
    axes = meta.get("camera_axes", "opencv")
    if conv not in ("world_T_cam", "cam_T_world"):
        raise InputError(jp, f"pose_convention {conv!r} must be 'world_T_cam' or 'cam_T_world'")
    if axes not in ("opencv", "opengl"):
        raise InputError(jp, f"camera_axes {axes!r} must be 'opencv' or 'opengl'")
    K_opt = opts.explicit_K()
    K_glob = as_K(meta["K"], f"{jp} K") if meta.get("K") is not None else None
    Kd_glob = as_K(meta["K_depth"], f"{jp} K_depth") if meta.get("K_depth") is not None else None
    try:
        ds = float(opts.depth_scale if opts.depth_scale is not None else meta.get("depth_scale", 1000.0))
        invalid = tuple(float(v) for v in meta.get("depth_invalid", [0]))
    except (TypeError, ValueError):
        raise InputError(jp, "depth_scale / depth_invalid must be numbers") from None
    if not (np.isfinite(ds) and ds > 0):
        raise InputError(jp, f"depth_scale must be positive, got {ds}")
    dist, sensor_T, notes = None, None, []
    if meta.get("distortion") is not None:
        raw = meta["distortion"]
        try:
            if not isinstance(raw, list):
                raise ValueError(f"expected a list of 4, 5 or 8 numbers, got {type(raw).__name__}")
            dist = LensDistortion("manifest", tuple(float(v) for v in raw))
        except (TypeError, ValueError) as e:
            raise InputError(jp, f"distortion: {e}"[:200]) from None
        if dist.is_identity or K_opt is not None:
            dist = None
        elif opts.undistort:
            notes.append(f"undistorted: {dist.describe()}, K kept")
        else:
            notes.append("distortion NOT removed (undistort=False)")
            dist = None
    if meta.get("color_T_depth") is not None:
        sensor_T = _matrix(meta["color_T_depth"], (4, 4), f"{jp} color_T_depth")
        why = rigidity_error(sensor_T)
        if why is not None:
            raise InputError(jp, f"color_T_depth is not a rigid transform: {why}")
        if Kd_glob is None:
            raise InputError(jp, "color_T_depth needs K_depth, the intrinsics of the depth camera")
    skips = Skips(strict=opts.strict)
    recs = []
    for i, f in enumerate(meta["frames"]):
        where = f"{jp} frame {i}"
        if not isinstance(f, dict) or "color" not in f:
            raise InputError(jp, f"frame {i} has no 'color' path")
        c = _resolve(root, f["color"], where, opts.allow_outside)
        d = _resolve(root, f["depth"], where, opts.allow_outside) if f.get("depth") else None
        pose = f.get("world_T_cam", f.get("pose"))
        if pose is None:
            raise InputError(jp, f"frame {i} has no 'world_T_cam'")
        T = _matrix(pose, (4, 4), f"{where} world_T_cam")
        if conv == "cam_T_world" and np.all(np.isfinite(T)):
            try:
                T = np.linalg.inv(T)
            except np.linalg.LinAlgError:
                T = np.full((4, 4), np.nan)
        if axes == "opengl":
            T = T @ GL_TO_CV_44
        K = K_opt if K_opt is not None else (as_K(f["K"], f"{where} K") if f.get("K") is not None else K_glob)
        if K is None:
            raise InputError(jp, f"frame {i} has no K and the manifest has no global K")
        Kd = as_K(f["K_depth"], f"{where} K_depth") if f.get("K_depth") is not None else Kd_glob
        fid = str(f["id"]) if f.get("id") is not None else frame_id_from_path(c)
        ts = f.get("timestamp")
        if ts is not None:
            try:
                ts = float(ts)
            except (TypeError, ValueError):
                raise InputError(jp, f"frame {i}: timestamp {ts!r} is not a number") from None
        sensor = None
        if sensor_T is not None and d is not None and opts.register_depth:
            sensor, Kd = DepthSensor(Kd, sensor_T, None, "manifest color_T_depth"), None
        recs.append(FrameRecord(frame_id=fid, color_path=c, world_T_cam=T, K_color=K, depth_path=d, K_depth=Kd,
                                depth_size=None, depth_scale=ds, depth_invalid=invalid,
                                timestamp=ts, undistort=dist, depth_sensor=sensor))
    ids = [r.frame_id for r in recs]
    if len(set(ids)) != len(ids):
        dup = next(x for x in ids if ids.count(x) > 1)
        raise InputError(jp, f"frame id {dup!r} appears more than once")
    if sensor_T is not None:
        notes.append("depth registered to the colour camera (z-buffered, manifest color_T_depth)" if opts.register_depth
                     else "depth NOT registered (register_depth=False): it stays in the depth camera")
    return finish(str(meta.get("name", root.name)), root, NAME, recs, opts, skips=skips, notes=notes,
                  scale_known=bool(meta.get("metric", True)))
