"""COLMAP text models: ``cameras.txt`` (``CAMERA_ID MODEL WIDTH HEIGHT PARAMS...``) and
``images.txt`` (two lines per image: ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`` then the
2-D points, possibly empty). The quaternion and translation give ``cam_T_world`` (world to
camera, OpenCV axes); we store its inverse.

Cameras: SIMPLE_PINHOLE (f cx cy), PINHOLE (fx fy cx cy), SIMPLE_RADIAL / RADIAL (f cx cy k...),
OPENCV / FULL_OPENCV (fx fy cx cy k1 k2 p1 p2 ...): the pinhole part is used and a warning says
that distortion is ignored (undistort with ``colmap image_undistorter`` first). COLMAP puts
pixel centres at +0.5, so ``cx_ours = cx - 0.5``. The model folder may be ``sparse/0``,
``sparse`` or the project root; images are looked up in ``images=``, ``<model>/images``, or the
``images/`` folder of the model's parents. Scale is arbitrary unless ``scale=`` is given
(translations are multiplied by it).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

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
DISTORTION_FREE = ("SIMPLE_PINHOLE", "PINHOLE")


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
        cams[cid] = (model, w, h, K_from(fx, fy, params[icx] - 0.5, params[icy] - 0.5), params)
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
    distorted = sorted({cams[c][0] for _, _, c, _ in images if c in cams and cams[c][0] not in DISTORTION_FREE})
    if distorted and K_opt is None:
        msg = f"COLMAP camera model(s) {', '.join(distorted)} have lens distortion that is ignored (pinhole part used); undistort the images for accurate depth"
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
        _, w, h, K, _ = cams[cid]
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
                                extra={"colmap_image_id": iid, "colmap_camera_id": cid}))
    return finish(model.name, model, NAME, recs, opts, skips=skips, notes=notes, scale_known=opts.scale is not None)
