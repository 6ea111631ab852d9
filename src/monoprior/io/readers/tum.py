"""TUM RGB-D: ``rgb.txt`` / ``depth.txt`` (``timestamp path``), ``groundtruth.txt``
(``timestamp tx ty tz qx qy qz qw``, camera-to-world of the colour camera's optical frame, OpenCV
axes). Colour, depth and pose are associated by nearest timestamp within ``tolerance`` seconds
(default 0.02). Depth PNGs are uint16 with metres = value / 5000, registered to the colour camera.

Intrinsics: the published calibration of the Freiburg 1/2/3 Kinects, chosen from the sequence name
(``freiburg1`` / ``fr1`` ...) or ``camera=fr1``, or explicit ``K=``. fr1 and fr2 images are
distorted: their published OpenCV coefficients (d0..d4 = k1 k2 p1 p2 k3) are removed at load time,
from colour and, with the same model (the released depth is registered to the distorted colour
image), from depth by nearest-pixel sampling; K is kept (``undistort=False`` / ``--no-undistort``
turns it off). fr3 is already undistorted. With an explicit ``K=`` the images are taken as they are
unless ``camera=`` names the Kinect whose distortion to remove.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ...geometry.distortion import LensDistortion
from ...geometry.poses import pose_from_tq_np
from ..errors import InputError
from ..paths import escapes
from ..sequence import FrameRecord, frame_id_from_path
from ._common import content_lines, K_from, ReaderOptions, Skips, depth_scale, finish, numeric_rows

NAME = "tum"
TUM_DEPTH_SCALE = 5000.0
# Published TUM RGB-D colour intrinsics (640x480) per Kinect.
TUM_CAMERAS = {
    "fr1": K_from(517.3, 516.5, 318.6, 255.3),
    "fr2": K_from(520.9, 521.0, 325.1, 249.7),
    "fr3": K_from(535.4, 539.2, 320.1, 247.6),
}
# Their published distortion (OpenCV order k1 k2 p1 p2 k3); fr3's images are already undistorted.
TUM_DISTORTION = {
    "fr1": LensDistortion("TUM fr1", (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "fr2": LensDistortion("TUM fr2", (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
}


def detect(path: Path) -> bool:
    return path.is_dir() and (path / "rgb.txt").is_file() and (path / "groundtruth.txt").is_file()


def read_file_list(path: Path) -> list[tuple[float, str]]:
    """``timestamp path`` lines (comments ``#`` skipped), in file order."""
    out = []
    for lineno, s in content_lines(path):
        parts = s.split()
        try:
            out.append((float(parts[0]), parts[1]))
        except (ValueError, IndexError):
            raise InputError(path, f"line {lineno} is not 'timestamp filename': {s[:60]!r}") from None
    return out


def read_trajectory(path: Path) -> tuple[np.ndarray, list[np.ndarray | None]]:
    """``t tx ty tz qx qy qz qw`` lines -> (stamps, poses); a pose with a bad quaternion is None."""
    stamps, poses = [], []
    for i, row in enumerate(numeric_rows(path)):
        if len(row) != 8:
            raise InputError(path, f"pose line {i + 1} has {len(row)} values, expected 8 (t tx ty tz qx qy qz qw)")
        stamps.append(row[0])
        try:
            poses.append(pose_from_tq_np(row[1:4], row[4:8]))
        except ValueError:
            poses.append(None)
    return np.asarray(stamps, dtype=np.float64), poses


def nearest(stamps_sorted: np.ndarray, t: float) -> tuple[int, float]:
    """Index of the nearest stamp (in a sorted array) and its absolute difference."""
    if stamps_sorted.size == 0:
        return -1, float("inf")
    j = int(np.searchsorted(stamps_sorted, t))
    best = -1
    bd = float("inf")
    for k in (j - 1, j):
        if 0 <= k < stamps_sorted.size:
            d = abs(float(stamps_sorted[k]) - t)
            if d < bd:
                best, bd = k, d
    return best, bd


def associate(query: np.ndarray, stamps: np.ndarray, tolerance: float) -> list[int]:
    """For each query stamp the index into ``stamps`` of the nearest within ``tolerance``, else -1."""
    order = np.argsort(stamps, kind="stable")
    s = stamps[order]
    out = []
    for t in query:
        k, d = nearest(s, float(t))
        out.append(int(order[k]) if k >= 0 and d <= tolerance else -1)
    return out


def camera_from_name(name: str) -> str | None:
    m = re.search(r"(?:freiburg|fr)([123])", name.lower())
    return f"fr{m.group(1)}" if m else None


def read(path: Path, opts: ReaderOptions):
    root = Path(path)
    K = opts.explicit_K()
    notes = []
    cam = (opts.camera or (camera_from_name(root.name) if K is None else None) or "").lower()
    if K is None:
        if cam not in TUM_CAMERAS:
            raise InputError(root, "cannot tell the TUM camera (fr1/fr2/fr3) from the folder name; "
                             "give camera='fr1'|'fr2'|'fr3' (--camera) or K=... (--K)")
        K = TUM_CAMERAS[cam]
        notes.append(f"TUM {cam} intrinsics")
    elif opts.camera is not None and cam not in TUM_CAMERAS:
        raise InputError(root, f"unknown TUM camera {opts.camera!r}; give fr1, fr2 or fr3")
    dist = TUM_DISTORTION.get(cam)
    if dist is not None:
        notes.append(f"undistorted: {dist.describe()}, colour and depth, K kept" if opts.undistort else
                     f"NOT undistorted (undistort=False): the {cam} images keep their lens distortion")
    dist = dist if opts.undistort else None
    rgb = read_file_list(root / "rgb.txt")
    depth = read_file_list(root / "depth.txt") if (root / "depth.txt").is_file() else []
    gt_stamps, gt_poses = read_trajectory(root / "groundtruth.txt")
    rgb_t = np.asarray([t for t, _ in rgb])
    pose_idx = associate(rgb_t, gt_stamps, opts.tolerance)
    depth_idx = associate(rgb_t, np.asarray([t for t, _ in depth]), opts.tolerance) if depth else [-1] * len(rgb)
    scale = depth_scale(opts, TUM_DEPTH_SCALE)
    skips = Skips(strict=opts.strict)
    recs = []
    seen: set[str] = set()
    for (t, rel), pi, di in zip(rgb, pose_idx, depth_idx):
        fid = frame_id_from_path(rel)
        if fid in seen:  # a repeated rgb.txt line (or two stamps naming one file) would duplicate a frame id
            skips.add(fid, "listed more than once in rgb.txt", root / "rgb.txt")
            continue
        seen.add(fid)
        if escapes(rel) and not opts.allow_outside or (depth and di >= 0 and escapes(depth[di][1]) and not opts.allow_outside):
            skips.add(fid, "file path leaves the sequence folder (allow_outside=True permits it)", root / "rgb.txt")
            continue
        if pi < 0:
            skips.add(fid, f"no ground-truth pose within {opts.tolerance:g} s", root / "groundtruth.txt")
            continue
        if gt_poses[pi] is None:
            skips.add(fid, "pose has a zero or non-finite quaternion", root / "groundtruth.txt")
            continue
        if depth and di < 0:
            skips.add(fid, f"no depth image within {opts.tolerance:g} s", root / "depth.txt")
            continue
        recs.append(FrameRecord(frame_id=fid, color_path=root / rel, world_T_cam=gt_poses[pi], K_color=K,
                                depth_path=(root / depth[di][1]) if depth else None, depth_scale=scale, timestamp=t,
                                extra={"pose_time": float(gt_stamps[pi]), "depth_time": float(depth[di][0]) if depth else None},
                                undistort=dist))
    return finish(root.name, root, NAME, recs, opts, skips=skips, notes=notes)
