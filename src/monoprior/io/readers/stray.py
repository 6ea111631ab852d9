"""Stray Scanner (iPhone / iPad LiDAR app) capture folder, implemented from the app's documented
format (not checked on a real capture here):

* ``rgb.mp4``: the colour video (full resolution, e.g. 1920x1440 landscape), decoded lazily with
  PyAV (the ``phone`` extra; :mod:`monoprior.io.video`): frame ``k`` of the video is row ``frame = k``;
* ``depth/NNNNNN.png``: uint16 millimetres at the LiDAR resolution (256x192), NNNNNN the frame number
  zero-padded to 6 digits (earlier app versions: ``NNNNNN.npy``, the same uint16 millimetres);
* ``confidence/NNNNNN.png``: uint8 ARKit confidence 0 (low) / 1 (medium) / 2 (high) at the depth size;
* ``odometry.csv``: a header ``timestamp, frame, x, y, z, qx, qy, qz, qw`` (spaces after commas
  allowed, columns found by name) and one row per frame: camera-to-world, translation ``x y z`` and
  quaternion ``qx qy qz qw``. The app writes ARKit's camera transform already turned to OpenCV
  camera axes (its OdometryEncoder multiplies the ARKit rotation by a half turn about x: x right,
  y down, z forward), so the poses are read as they are; where a capture has depth, the reader checks
  that against the raw ARKit reading (``world_T_cam @ diag(1, -1, -1, 1)``) by reprojecting the depth
  between frames (:func:`monoprior.io.inspect.choose_reading`) and takes the one that agrees, saying
  which in a note. Newer app versions may add ``fx, fy, cx, cy`` columns: the colour intrinsics of
  that frame;
* ``camera_matrix.csv``: the 3x3 colour intrinsics for the full-resolution video (rows
  comma-separated), used where ``odometry.csv`` has no intrinsics columns.

Intrinsics precedence: ``K=`` (explicit) > the row's ``fx, fy, cx, cy`` > ``camera_matrix.csv``. Both
are taken to describe the video's frames with integer pixel centres (the app reports ARKit's
``camera.intrinsics``, whose principal point is ~(W/2, H/2)); the depth intrinsics are K scaled to the
depth image's size (``c_depth = (c + 0.5) * s - 0.5``). Frames are matched to depth, confidence and
video by the ``frame`` number, never by row position. Depth below ``min_confidence`` (default 2) is
NaN; ``min_confidence=0`` keeps all. Close depth (from about 0.1 m) is kept as it is.
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np

from ...geometry.camera import scale_intrinsics
from ...geometry.poses import pose_from_tq_np
from ..errors import InputError
from ..images import image_size
from ..inspect import read_as_depth_agrees
from ..phone import arkit_to_opencv, load_depth_confident
from ..sequence import FrameRecord
from ..video import load_video_color, probe_video_color, video_header
from ._common import K_from, ReaderOptions, Skips, as_K, depth_scale, finish, read_matrix, read_text

NAME = "stray"
POSE_COLUMNS = ("frame", "x", "y", "z", "qx", "qy", "qz", "qw")
K_COLUMNS = ("fx", "fy", "cx", "cy")
AXES_OPENCV, AXES_ARKIT = "OpenCV (as the app writes them)", "ARKit (converted)"
READINGS = {AXES_OPENCV: lambda T: T, AXES_ARKIT: arkit_to_opencv}  # the first is kept without depth


def detect(path: Path) -> bool:
    return path.is_dir() and (path / "odometry.csv").is_file() and ((path / "rgb.mp4").is_file() or (path / "depth").is_dir())


def read_odometry(path: Path) -> tuple[list[str], list[dict]]:
    """(column names, rows as {column: float}) of ``odometry.csv``; InputError for a bad header or row."""
    text = read_text(path)
    lines = [(i, s) for i, s in enumerate(text.splitlines(), 1) if s.strip()]
    if not lines:
        raise InputError(path, "is empty (expected a header 'timestamp, frame, x, y, z, qx, qy, qz, qw' and rows)")
    head = [h.strip().lower() for h in lines[0][1].split(",")]
    missing = [c for c in POSE_COLUMNS if c not in head]
    if missing:
        raise InputError(path, f"header has no column(s) {', '.join(missing)} (found: {', '.join(head)[:120]}); "
                         f"expected 'timestamp, frame, x, y, z, qx, qy, qz, qw'")
    has_k = [c in head for c in K_COLUMNS]
    if any(has_k) and not all(has_k):
        raise InputError(path, f"header has only some of the intrinsics columns fx, fy, cx, cy: {', '.join(head)[:120]}")
    rows = []
    for lineno, s in lines[1:]:
        fields = next(csv.reader(io.StringIO(s), skipinitialspace=True))
        if len(fields) != len(head):
            raise InputError(path, f"line {lineno} has {len(fields)} fields, the header {len(head)}")
        try:
            row = {h: float(v) for h, v in zip(head, fields) if h}
        except ValueError:
            raise InputError(path, f"line {lineno} is not numeric: {s[:60]!r}") from None
        row["_line"] = lineno
        rows.append(row)
    if not rows:
        raise InputError(path, "has a header but no rows")
    return head, rows


def _row_K(row: dict) -> np.ndarray | None:
    v = [row[c] for c in K_COLUMNS]
    if not all(math.isfinite(x) for x in v) or v[0] <= 0 or v[1] <= 0:
        return None
    return K_from(*v)


def read(path: Path, opts: ReaderOptions):
    root = Path(path)
    odo = root / "odometry.csv"
    head, rows = read_odometry(odo)
    video = root / "rgb.mp4"
    if not video.is_file():
        raise InputError(video, "file not found (the Stray Scanner colour video)")
    vh = video_header(video)
    W, H = vh["width"], vh["height"]
    notes = [f"Stray Scanner capture, colour from rgb.mp4 ({W}x{H})"]
    explicit = opts.explicit_K()
    per_row = all(c in head for c in K_COLUMNS)
    cm_path = root / "camera_matrix.csv"
    K_file = as_K(read_matrix(cm_path, (3, 3)), cm_path) if cm_path.is_file() else None
    if explicit is not None:
        notes.append("intrinsics: K given")
    elif per_row:
        notes.append("intrinsics: per frame, from odometry.csv's fx, fy, cx, cy")
    elif K_file is not None:
        notes.append("intrinsics: camera_matrix.csv")
    else:
        raise InputError(cm_path, "file not found and odometry.csv has no fx, fy, cx, cy columns: no intrinsics; give K=...")
    depth_dir, conf_dir = root / "depth", root / "confidence"
    has_depth = depth_dir.is_dir()
    if not has_depth:
        notes.append("no depth/ folder: colour only")
    elif conf_dir.is_dir():
        notes.append(f"depth with ARKit confidence below {opts.min_confidence} masked" if opts.min_confidence > 0
                     else "confidence maps ignored (min_confidence=0)")
    else:
        notes.append("no confidence/ folder: all depth kept")
    scale = depth_scale(opts, 1000.0)
    depth_wh = None
    skips = Skips(strict=opts.strict)
    cands, seen = [], set()
    for row in rows:
        f = row["frame"]
        if not (math.isfinite(f) and f == int(f) and f >= 0):
            raise InputError(odo, f"line {row['_line']}: frame {f:g} is not a frame number (a whole number >= 0)")
    for row in sorted(rows, key=lambda r: r["frame"]):  # frame order (the app writes rows in it)
        n = int(row["frame"])
        fid = f"{n:06d}"
        if n in seen:
            skips.add(fid, "frame listed more than once in odometry.csv", odo)
            continue
        seen.add(n)
        if vh["frames"] and n >= vh["frames"]:
            skips.add(fid, f"no video frame {n} (rgb.mp4 has {vh['frames']})", video)
            continue
        try:
            T = pose_from_tq_np([row["x"], row["y"], row["z"]], [row["qx"], row["qy"], row["qz"], row["qw"]])
        except ValueError:
            skips.add(fid, "pose has a zero or non-finite quaternion", odo)
            continue
        K = explicit if explicit is not None else (_row_K(row) if per_row else None)
        if K is None:
            K = K_file
        if K is None:
            skips.add(fid, "intrinsics fx, fy, cx, cy in odometry.csv are not finite and positive", odo)
            continue
        d = None
        extra = {"video_frame": n, "frame_number": n, "min_confidence": opts.min_confidence}
        if has_depth:
            d = depth_dir / f"{fid}.png"
            if not d.is_file() and (depth_dir / f"{fid}.npy").is_file():  # the app's versions before PNG depth
                d = depth_dir / f"{fid}.npy"
            if depth_wh is None and d.is_file():
                depth_wh = image_size(d)
            c = conf_dir / f"{fid}.png"
            if c.is_file():
                extra["confidence_path"] = str(c)
        cands.append(FrameRecord(frame_id=fid, color_path=video, world_T_cam=T, K_color=K, color_size=(W, H),
                                 depth_path=d, depth_scale=scale, timestamp=row.get("timestamp"), extra=extra))
    if depth_wh is not None:
        Kd_opt = opts.explicit_K_depth()
        cache: dict[bytes, np.ndarray] = {}
        for r in cands:
            if r.depth_path is not None:
                key = r.K_color.tobytes()
                if key not in cache:
                    cache[key] = Kd_opt if Kd_opt is not None else scale_intrinsics(r.K_color, depth_wh[0] / W, depth_wh[1] / H)
                r.K_depth = cache[key]
                r.depth_size = depth_wh
    seq = finish(root.name, root, NAME, cands, opts, skips=skips, notes=notes, load_color=load_video_color,
                 load_depth=load_depth_confident, probe_color=probe_video_color)
    return read_as_depth_agrees(seq, READINGS)
