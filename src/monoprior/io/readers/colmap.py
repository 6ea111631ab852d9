"""COLMAP text models: ``cameras.txt`` (``CAMERA_ID MODEL WIDTH HEIGHT PARAMS...``) and
``images.txt`` (two lines per image: ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`` then the
2-D points, possibly empty). The quaternion and translation give ``cam_T_world`` (world to
camera, OpenCV axes); we store its inverse.

Cameras: SIMPLE_PINHOLE (f cx cy), PINHOLE (fx fy cx cy), SIMPLE_RADIAL (f cx cy k), RADIAL
(f cx cy k1 k2), OPENCV (fx fy cx cy k1 k2 p1 p2) and FULL_OPENCV (fx fy cx cy k1 k2 p1 p2 k3 k4
k5 k6, OpenCV's rational model): the distortion of the last four is removed from the images at
load time, keeping the pinhole part as K (``undistort=False`` / ``--no-undistort`` keeps it, with a
warning). COLMAP puts pixel centres at +0.5, so ``cx_ours = cx - 0.5`` (distortion acts on
normalised coordinates, which the shift leaves unchanged). The model folder may be ``sparse/0``,
``sparse`` or the project root; images are looked up in ``images=``, ``<model>/images``, or the
``images/`` folder of the model's parents. Scale is arbitrary unless ``scale=`` is given
(translations are multiplied by it).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from ...geometry.distortion import LensDistortion
from ...geometry.poses import pose_from_tq_np
from ..errors import InputError
from ..paths import escapes
from ..sequence import FrameRecord, frame_id_from_path
from ._common import content_lines, K_from, ReaderOptions, Skips, finish, natural_key, read_text

NAME = "colmap"
# model -> (index of fx, index of fy or None, index of cx, index of cy, number of params)
MODELS = {
    "SIMPLE_PINHOLE": (0, None, 1, 2, 3),
    "PINHOLE": (0, 1, 2, 3, 4),
    "SIMPLE_RADIAL": (0, None, 1, 2, 4),
    "RADIAL": (0, None, 1, 2, 5),
    "OPENCV": (0, 1, 2, 3, 8),
    "FULL_OPENCV": (0, 1, 2, 3, 12),
}


def distortion_of(model: str, params: list[float]) -> LensDistortion | None:
    """OpenCV coefficients (k1 k2 p1 p2 [k3 k4 k5 k6]) of a COLMAP camera's distortion, or None."""
    name = f"COLMAP {model}"
    if model == "SIMPLE_RADIAL":
        d = LensDistortion(name, (params[3], 0.0, 0.0, 0.0))
    elif model == "RADIAL":
        d = LensDistortion(name, (params[3], params[4], 0.0, 0.0))
    elif model == "OPENCV":
        d = LensDistortion(name, tuple(params[4:8]))
    elif model == "FULL_OPENCV":
        d = LensDistortion(name, tuple(params[4:12]))
    else:
        return None
    return None if d.is_identity else d


def model_dir(path: Path) -> Path | None:
    for c in (path, path / "sparse" / "0", path / "sparse"):
        if (c / "cameras.txt").is_file() and (c / "images.txt").is_file():
            return c
    return None


def detect(path: Path) -> bool:
    return path.is_dir() and model_dir(path) is not None


def read_cameras(path: Path) -> dict[int, tuple[str, int, int, np.ndarray]]:
    cams = {}
    for lineno, s in content_lines(path):
        parts = s.split()
        try:
            cid, model, w, h = int(parts[0]), parts[1], int(parts[2]), int(parts[3])
            params = [float(v) for v in parts[4:]]
        except (ValueError, IndexError):
            raise InputError(path, f"line {lineno} is not 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...'") from None
        if model not in MODELS:
            raise InputError(path, f"camera {cid}: model {model} is not supported (use {', '.join(MODELS)}; "
                             f"undistort fisheye models with colmap image_undistorter)")
        ifx, ify, icx, icy, n = MODELS[model]
        if len(params) != n:
            raise InputError(path, f"camera {cid}: {model} needs {n} parameters, got {len(params)}")
        fx = params[ifx]
        fy = params[ify] if ify is not None else fx
        try:
            dist = distortion_of(model, params)
        except ValueError as e:
            raise InputError(path, f"camera {cid}: {e}") from None
        cams[cid] = (model, w, h, K_from(fx, fy, params[icx] - 0.5, params[icy] - 0.5), dist)
    if not cams:
        raise InputError(path, "no cameras")
    return cams


def read_images(path: Path) -> list[tuple[int, np.ndarray, int, str]]:
    """(image id, cam_T_world, camera id, name) per image."""
    lines = [l for l in read_text(path).splitlines() if not l.startswith("#")]
    out = []
    i = 0
    while i < len(lines):
        s = lines[i].strip()
        if not s:
            i += 1
            continue
        parts = s.split(maxsplit=9)
        try:
            iid = int(parts[0])
            qw, qx, qy, qz, tx, ty, tz = (float(v) for v in parts[1:8])
            cid, name = int(parts[8]), parts[9]
        except (ValueError, IndexError):
            raise InputError(path, f"image line {s[:60]!r} is not 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME'") from None
        try:
            cam_T_world = pose_from_tq_np([tx, ty, tz], [qx, qy, qz, qw])
        except ValueError:
            cam_T_world = np.full((4, 4), np.nan)
        out.append((iid, cam_T_world, cid, name))
        i += 2  # the next line holds the image's 2-D points (possibly empty)
    return out


def _image_root(model: Path, opts: ReaderOptions) -> Path:
    if opts.images:
        p = Path(opts.images)
        if not p.is_dir():
            raise InputError(p, "image folder not found")
        return p
    for c in (model / "images", model.parent / "images", model.parent.parent / "images", model.parent.parent.parent / "images"):
        if c.is_dir():
            return c
    raise InputError(model, "cannot find the image folder (looked for images/ beside and above the model); give images=PATH")


def read(path: Path, opts: ReaderOptions):
    root = Path(path)
    model = model_dir(root)
    if model is None:
        raise InputError(root, "no cameras.txt + images.txt (COLMAP text model); convert a binary model with "
                         "'colmap model_converter --output_type TXT'")
    cams = read_cameras(model / "cameras.txt")
    images = sorted(read_images(model / "images.txt"), key=lambda x: natural_key(x[3]))
    img_root = _image_root(model, opts)
    K_opt = opts.explicit_K()
    notes = []
    used = sorted({c for _, _, c, _ in images if c in cams and cams[c][4] is not None})
    if used and K_opt is not None:
        msg = "explicit K given: the COLMAP cameras' lens distortion is not applied (images taken as undistorted)"
        notes.append(msg)
        warnings.warn(f"{model}: {msg}", UserWarning, stacklevel=3)
    elif used and opts.undistort:
        notes.append("undistorted: " + "; ".join(f"camera {c}: {cams[c][4].describe()}" for c in used) + " (K kept)")
    elif used:
        msg = (f"COLMAP camera model(s) {', '.join(sorted({cams[c][0] for c in used}))} have lens distortion that is "
               f"NOT removed (undistort=False); depth from these images is inaccurate away from the centre")
        notes.append(msg)
        warnings.warn(f"{model}: {msg}", UserWarning, stacklevel=3)
    if opts.scale is None:
        msg = "COLMAP poses have an arbitrary scale: depth and meshes will not be metric unless scale=... (--scale) is given"
        notes.append(msg)
        warnings.warn(f"{model}: {msg}", UserWarning, stacklevel=3)
    skips = Skips(strict=opts.strict)
    recs = []
    for iid, cTw, cid, name in images:
        if cid not in cams:
            raise InputError(model / "images.txt", f"image {iid} ({name}) uses camera {cid}, which cameras.txt lacks")
        _, w, h, K, dist = cams[cid]
        if not np.all(np.isfinite(cTw)):
            skips.add(frame_id_from_path(name), "pose has a zero or non-finite quaternion", model / "images.txt")
            continue
        if not opts.allow_outside and escapes(name):
            skips.add(frame_id_from_path(name), "file path leaves the sequence folder (allow_outside=True permits it)", model / "images.txt")
            continue
        T = np.linalg.inv(cTw)
        c = img_root / name
        recs.append(FrameRecord(frame_id=frame_id_from_path(name), color_path=c, world_T_cam=T,
                                K_color=K_opt if K_opt is not None else K, color_size=None if not recs else (w, h),
                                extra={"colmap_image_id": iid, "colmap_camera_id": cid},
                                undistort=dist if (opts.undistort and K_opt is None) else None))
    return finish(model.name, model, NAME, recs, opts, skips=skips, notes=notes, scale_known=opts.scale is not None)
