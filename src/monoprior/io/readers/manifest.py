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
must stay inside it unless ``allow_outside=True``. ``.npy`` depth is read as metres when it holds floats, as raw units / ``depth_scale`` when it holds integers.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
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


def _load_meta(jp: Path) -> dict:
    """The manifest's JSON object, its header checked (InputError naming the file)."""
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
    if meta.get("pose_convention", "world_T_cam") not in ("world_T_cam", "cam_T_world"):
        raise InputError(jp, f"pose_convention {meta.get('pose_convention')!r} must be 'world_T_cam' or 'cam_T_world'")
    if meta.get("camera_axes", "opencv") not in ("opencv", "opengl"):
        raise InputError(jp, f"camera_axes {meta.get('camera_axes')!r} must be 'opencv' or 'opengl'")
    return meta


def _depth_units(meta: dict, jp: Path, opts: ReaderOptions) -> tuple[float, tuple[float, ...]]:
    """``(raw value / metre, invalid raw values)``."""
    try:
        ds = float(opts.depth_scale if opts.depth_scale is not None else meta.get("depth_scale", 1000.0))
        invalid = tuple(float(v) for v in meta.get("depth_invalid", [0]))
    except (TypeError, ValueError):
        raise InputError(jp, "depth_scale / depth_invalid must be numbers") from None
    if not (np.isfinite(ds) and ds > 0):
        raise InputError(jp, f"depth_scale must be positive, got {ds}")
    return ds, invalid


def _distortion(meta: dict, jp: Path, opts: ReaderOptions, K_given: bool, notes: list[str]) -> LensDistortion | None:
    """The lens model to undo (None: none, an identity, an explicit K, or undistort=False)."""
    if meta.get("distortion") is None:
        return None
    raw = meta["distortion"]
    try:
        if not isinstance(raw, list):
            raise ValueError(f"expected a list of 4, 5 or 8 numbers, got {type(raw).__name__}")
        dist = LensDistortion("manifest", tuple(float(v) for v in raw))
    except (TypeError, ValueError) as e:
        raise InputError(jp, f"distortion: {e}"[:200]) from None
    if dist.is_identity or K_given:
        return None
    if not opts.undistort:
        notes.append("distortion NOT removed (undistort=False)")
        return None
    notes.append(f"undistorted: {dist.describe()}, K kept")
    return dist


def _color_T_depth(meta: dict, jp: Path, Kd_glob) -> np.ndarray | None:
    """The rigid depth-to-colour transform of a two-camera sensor (it needs K_depth)."""
    if meta.get("color_T_depth") is None:
        return None
    sensor_T = _matrix(meta["color_T_depth"], (4, 4), f"{jp} color_T_depth")
    why = rigidity_error(sensor_T)
    if why is not None:
        raise InputError(jp, f"color_T_depth is not a rigid transform: {why}")
    if Kd_glob is None:
        raise InputError(jp, "color_T_depth needs K_depth, the intrinsics of the depth camera")
    return sensor_T


@dataclass
class _Common:
    """What every frame of a manifest shares."""

    jp: Path
    opts: ReaderOptions
    cam_T_world: bool
    opengl: bool
    K_opt: np.ndarray | None
    K_glob: np.ndarray | None
    Kd_glob: np.ndarray | None
    depth_scale: float
    invalid: tuple[float, ...]
    dist: LensDistortion | None
    sensor_T: np.ndarray | None


def _frame_record(i: int, f, c: _Common) -> FrameRecord:
    jp, where = c.jp, f"{c.jp} frame {i}"
    if not isinstance(f, dict) or "color" not in f:
        raise InputError(jp, f"frame {i} has no 'color' path")
    color = _resolve(jp.parent, f["color"], where, c.opts.allow_outside)
    depth = _resolve(jp.parent, f["depth"], where, c.opts.allow_outside) if f.get("depth") else None
    pose = f.get("world_T_cam", f.get("pose"))
    if pose is None:
        raise InputError(jp, f"frame {i} has no 'world_T_cam'")
    T = _matrix(pose, (4, 4), f"{where} world_T_cam")
    if c.cam_T_world and np.all(np.isfinite(T)):
        try:
            T = np.linalg.inv(T)
        except np.linalg.LinAlgError:
            T = np.full((4, 4), np.nan)
    if c.opengl:
        T = T @ GL_TO_CV_44
    K = c.K_opt if c.K_opt is not None else (as_K(f["K"], f"{where} K") if f.get("K") is not None else c.K_glob)
    if K is None:
        raise InputError(jp, f"frame {i} has no K and the manifest has no global K")
    Kd = as_K(f["K_depth"], f"{where} K_depth") if f.get("K_depth") is not None else c.Kd_glob
    ts = f.get("timestamp")
    if ts is not None:
        try:
            ts = float(ts)
        except (TypeError, ValueError):
            raise InputError(jp, f"frame {i}: timestamp {ts!r} is not a number") from None
    sensor = None
    if c.sensor_T is not None and depth is not None and c.opts.register_depth:
        sensor, Kd = DepthSensor(Kd, c.sensor_T, None, "manifest color_T_depth"), None
    fid = str(f["id"]) if f.get("id") is not None else frame_id_from_path(color)
    return FrameRecord(frame_id=fid, color_path=color, world_T_cam=T, K_color=K, depth_path=depth, K_depth=Kd,
                       depth_size=None, depth_scale=c.depth_scale, depth_invalid=c.invalid, timestamp=ts,
                       undistort=c.dist, depth_sensor=sensor)


def read(path: Path, opts: ReaderOptions):
    jp = _json_path(Path(path))
    if jp is None:
        raise InputError(path, f"no manifest ({' or '.join(DEFAULT_NAMES)})")
    meta = _load_meta(jp)
    root = jp.parent
    K_opt = opts.explicit_K()
    Kd_glob = as_K(meta["K_depth"], f"{jp} K_depth") if meta.get("K_depth") is not None else None
    notes: list[str] = []
    ds, invalid = _depth_units(meta, jp, opts)
    common = _Common(jp, opts, meta.get("pose_convention", "world_T_cam") == "cam_T_world",
                     meta.get("camera_axes", "opencv") == "opengl", K_opt,
                     as_K(meta["K"], f"{jp} K") if meta.get("K") is not None else None, Kd_glob, ds, invalid,
                     _distortion(meta, jp, opts, K_opt is not None, notes), _color_T_depth(meta, jp, Kd_glob))
    recs = [_frame_record(i, f, common) for i, f in enumerate(meta["frames"])]
    ids = [r.frame_id for r in recs]
    if len(set(ids)) != len(ids):
        dup = next(x for x in ids if ids.count(x) > 1)
        raise InputError(jp, f"frame id {dup!r} appears more than once")
    if common.sensor_T is not None:
        notes.append("depth registered to the colour camera (z-buffered, manifest color_T_depth)" if opts.register_depth
                     else "depth NOT registered (register_depth=False): it stays in the depth camera")
    return finish(str(meta.get("name", root.name)), root, NAME, recs, opts, skips=Skips(strict=opts.strict), notes=notes,
                  scale_known=bool(meta.get("metric", True)))
