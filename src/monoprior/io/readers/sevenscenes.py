"""7-Scenes / 3DMatch layout: ``frame-XXXXXX.color.{png,jpg}``, ``frame-XXXXXX.depth.png`` (uint16 mm;
0 and 65535 invalid), ``frame-XXXXXX.pose.txt`` (4x4 camera-to-world).

Intrinsics: ``camera-intrinsics.txt`` (3x3) in the sequence folder or its parent (3DMatch / SUN3D,
whose depth is registered to colour: one camera, read as it is). Without it, the real 7-Scenes
two-camera Kinect: colour comes from the RGB camera (fx = fy = 525, cx = 320, cy = 240 at 640x480,
the values DeepVideoMVS's export uses), depth and the released poses from the depth camera
(fx = fy = 585, cx = 320, cy = 240), about 2.6 cm beside it. The reader then gives each frame the
colour camera's pose (``world_T_depth @ depth_T_color``, with the published Kinect depth-to-RGB
calibration :data:`KINECT_COLOR_T_DEPTH`) and the loaders re-project depth into the colour camera
with a z-buffer (:mod:`monoprior.io.sensors`), so depth and colour compare pixel by pixel.
``register_depth=False`` keeps the raw depth with its own intrinsics as ``K_depth`` (still at the
colour camera's pose: off by the baseline). ``K=`` overrides the colour intrinsics, ``K_depth=`` the
depth camera's. A scene root holding ``seq-NN/`` folders is read through ``sequence=``
(or alone when it holds a single sequence); :func:`list_sequences` lists them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..images import image_size
from ..sensors import DepthSensor
from ..sequence import FrameRecord, frame_id_from_path
from ._common import (K_from, ReaderOptions, Skips, choose_subsequence, depth_scale, finish, natural_key,
                      read_K_file, read_pose_file, resolve_K, subfolders_matching)

NAME = "7scenes"
# The 7-Scenes Kinect (640x480): colour camera and depth camera.
COLOR_K = K_from(525.0, 525.0, 320.0, 240.0)
DEPTH_K = K_from(585.0, 585.0, 320.0, 240.0)
# Depth camera -> RGB camera (p_rgb = R p_depth + t, metres) of the Kinect v1, the LIRIS calibration
# (projet.liris.cnrs.fr/voir/activities-dataset/kinect-calibration.html) that Brachmann et al.'s
# 7-Scenes pseudo-GT work (visloc_pseudo_gt_limitations) uses to register 7-Scenes depth to colour:
# a 0.67 degree rotation and the RGB camera 2.56 cm to the depth camera's right.
KINECT_COLOR_T_DEPTH = np.array([
    [9.9996518012567637e-01, 2.6765126468950343e-03, -7.9041012313000904e-03, -2.5558943178152542e-02],
    [-2.7409311281316700e-03, 9.9996302803027592e-01, -8.1504520778013286e-03, 1.0109636268061706e-04],
    [7.8819942130445332e-03, 8.1718328771890631e-03, 9.9993554558014031e-01, 2.0318321729487039e-03],
    [0.0, 0.0, 0.0, 1.0],
])


def _colour_files(folder: Path) -> list[Path]:
    out = [p for p in folder.glob("frame-*.color.*") if p.suffix.lower() in (".png", ".jpg", ".jpeg")]
    return sorted(out, key=lambda p: natural_key(p.name))


def _is_seq(p: Path) -> bool:
    return any(p.glob("frame-*.pose.txt"))


def list_sequences(root: Path) -> list[Path]:
    """Sequence folders at ``root``: itself, its ``seq-NN/`` children, or ``<scene>/seq-NN/`` below it."""
    if _is_seq(root):
        return [root]
    direct = subfolders_matching(root, _is_seq)
    if direct:
        return direct
    return [s for scene in subfolders_matching(root, lambda p: True) for s in subfolders_matching(scene, _is_seq)]


def detect(path: Path) -> bool:
    return path.is_dir() and bool(list_sequences(path))


def read(path: Path, opts: ReaderOptions):
    root = Path(path)
    seq_dir = root if _is_seq(root) else choose_subsequence(root, list_sequences(root), opts, "sequence")
    # (a dataset root's sequences are named "<scene>/seq-NN", see choose_subsequence)
    found = None
    for cand in (seq_dir / "camera-intrinsics.txt", seq_dir.parent / "camera-intrinsics.txt"):
        if cand.is_file():
            found = read_K_file(cand)
            break
    colours = _colour_files(seq_dir)
    if not colours:
        raise InputError(seq_dir, "no frame-XXXXXX.color.png/jpg files")
    size = image_size(colours[0])
    if found is None and opts.explicit_K() is None and size != (640, 480):
        raise InputError(seq_dir, f"no camera-intrinsics.txt, and the images are {'x'.join(map(str, size))}, "
                         f"not the 640x480 of the 7-Scenes default intrinsics; give K=... (--K)")
    K = resolve_K(opts, found, seq_dir, COLOR_K)
    has_depth = any(seq_dir.glob("frame-*.depth.png"))  # then a missing depth file skips its frame
    two_cameras = found is None  # the real 7-Scenes Kinect: depth and poses from the depth camera
    K_raw_depth = opts.explicit_K_depth()
    sensor, K_depth, depth_T_color = None, K_raw_depth, np.eye(4)
    notes = []
    if two_cameras:
        K_raw_depth = DEPTH_K if K_raw_depth is None else K_raw_depth
        depth_T_color = np.linalg.inv(KINECT_COLOR_T_DEPTH)
        if opts.explicit_K() is None:
            notes.append("no camera-intrinsics.txt: the 7-Scenes Kinect, colour fx=fy=525 cx=320 cy=240 (RGB camera)")
        if has_depth and opts.register_depth:
            sensor = DepthSensor(K_raw_depth, KINECT_COLOR_T_DEPTH, size, "Kinect v1 depth-to-RGB (LIRIS calibration)")
            K_depth = None
            notes.append(f"depth registered to the colour camera (z-buffered): {sensor.describe()}")
        elif has_depth:
            K_depth = K_raw_depth
            notes.append("depth NOT registered (register_depth=False): depth keeps the depth camera's intrinsics "
                         "and is off by the 2.6 cm depth-to-RGB baseline")
        notes.append("poses moved from the depth camera to the colour camera (published Kinect depth-to-RGB offset)")
    scale = depth_scale(opts, 1000.0)
    skips = Skips(strict=opts.strict)
    recs = []
    for c in colours:
        fid = frame_id_from_path(c)
        pose_path = seq_dir / f"{fid}.pose.txt"
        if not pose_path.is_file():
            skips.add(fid, "pose file missing", pose_path)
            continue
        T = read_pose_file(pose_path) @ depth_T_color if two_cameras else read_pose_file(pose_path)
        d = seq_dir / f"{fid}.depth.png"
        recs.append(FrameRecord(frame_id=fid, color_path=c, world_T_cam=T, K_color=K, color_size=size,
                                depth_path=d if has_depth else None, depth_scale=scale, depth_invalid=(0.0, 65535.0),
                                K_depth=K_depth, depth_sensor=sensor))
    # name: "<scene>/seq-NN" (the scene folder is the sequence folder's parent)
    return finish(f"{seq_dir.parent.name}/{seq_dir.name}", seq_dir, NAME, recs, opts, skips=skips, notes=notes)
