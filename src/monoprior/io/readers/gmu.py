"""GMU Kitchens (Georgakis et al., 3DV 2016) as released, implemented from what is documented.

Known layout: ``gmu_scene_00N/Images/rgb_K.png`` (1920x1080 Kinect v2 colour),
``gmu_scene_00N/Depths/depth_K.png`` (uint16 mm, 0 invalid, registered to colour), and the poses of
the reconstruction in ``gmu-kitchens_info/scene_pose_info/scene_N_reconstruct_info_frame_sort.mat``
(MATLAB struct array ``frames`` with fields including ``[f, k1, k2]``, ``Rw2c`` (3x3), ``Tw2c`` (1x3)
and ``imgName``; some scenes lack the first, ignored field). Colour intrinsics (``calib_color.yaml``,
an OpenCV calibration, so 0-based integer pixel centres like ours): fx = 1047.76, fy = 1051.17,
cx = 959.26, cy = 529.12 (the authors' MATLAB script applies them to 1-based pixel indices, a
one-pixel shift we do not copy).

The camera axes. The authors' scripts map a pixel to the reconstruction's camera frame as
``(-(u - cx) / fx, (v - cy) / fy, 1) * depth_m * s`` with a per-scene factor ``s`` (and project back
the same way), which fits two readings: ``s > 0``, a camera whose x axis is mirrored (then
``F = diag(-1, 1, 1, 1)`` on both sides gives rigid OpenCV poses of a mirrored world:
``AXES_MIRRORED``), or ``s < 0`` (as third-party loaders write the published factors), a camera with
OpenGL axes, x right, y up, z backward, as Bundler-style ``[f, k1, k2]`` cameras have (then
``inv([Rw2c | Tw2c]) @ diag(1, -1, -1, 1)``: ``AXES_OPENGL``). The two give the same rotations
between frames but opposite translations, so the depth maps tell them apart: where the sequence has
depth, the reader reprojects it between a few wide frame pairs under both
(:func:`monoprior.io.inspect.choose_reading`) and takes the reading whose disagreement is under half
the other's (else the mirrored one); the note says which and the disagreement of each. Reconstruction units are converted to metres with the published per-scene
factors ``|s|`` = 6.238, 2.6919, 6.9887, 6.1620, 6.1817, 7.7468, 5.8562, 6.1502, 5.9528 for scenes 1..9.

Not verified on the real release (no copy here): the field layout and the principal-point
convention; see docs/formats.md. Pass ``trajectory=PATH`` for the .mat file if it lives elsewhere,
``K=`` / ``scale=`` to override.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ...geometry.poses import GL_TO_CV_44, rigidity_error
from ..errors import InputError
from ..inspect import read_as_depth_agrees
from ..sequence import FrameRecord, frame_id_from_path
from ._common import K_from, ReaderOptions, Skips, depth_scale, finish, list_images, resolve_K
from ._matfile import parse_isolated

NAME = "gmu"
GMU_K = K_from(1047.7637710998533, 1051.1749325842486, 959.26120509632392, 529.11546499433564)
SCENE_SCALES = {1: 6.238, 2: 2.6919, 3: 6.9887, 4: 6.1620, 5: 6.1817, 6: 7.7468, 7: 5.8562, 8: 6.1502, 9: 5.9528}
F_X = np.diag([-1.0, 1.0, 1.0, 1.0])
AXES_MIRRORED, AXES_OPENGL = "mirrored x", "OpenGL"
# the readings of a pose read as mirrored (mirrored_world_T_cam): as it is, or with OpenGL camera axes
# (inv([Rw2c | Tw2c]) diag(1, -1, -1, 1)); the first is kept without depth
READINGS = {AXES_MIRRORED: lambda T: T, AXES_OPENGL: lambda T: F_X @ T @ F_X @ GL_TO_CV_44}


def detect(path: Path) -> bool:
    return path.is_dir() and (path / "Images").is_dir() and any((path / "Images").glob("rgb_*"))


def _scene_number(root: Path) -> int | None:
    m = re.search(r"(\d+)$", root.name)
    return int(m.group(1)) if m else None


def _pose_file(root: Path, n: int | None, opts: ReaderOptions) -> Path:
    if opts.trajectory:
        p = Path(opts.trajectory)
        if not p.is_file():
            raise InputError(p, "pose file not found")
        return p
    names = [f"scene_{n}_reconstruct_info_frame_sort.mat", f"{root.name}_reconstruct_info_frame_sort.mat"]
    for base in (root, root / "scene_pose_info", root.parent / "gmu-kitchens_info" / "scene_pose_info",
                 root.parent / "scene_pose_info", root.parent):
        for nm in names:
            if (base / nm).is_file():
                return base / nm
    raise InputError(root, f"no {names[0]} (looked in the scene folder and ../gmu-kitchens_info/scene_pose_info); give trajectory=PATH")


def read_mat_poses(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{image name: (Rw2c 3x3, Tw2c 3)} from a GMU ``*_reconstruct_info_frame_sort.mat``, parsed in
    a child process (SciPy's reader can crash on corrupt files, see io/readers/_matfile.py)."""
    res = parse_isolated(path)
    if "error" in res:
        raise InputError(path, res["error"])
    return {name: (np.asarray(R, dtype=np.float64), np.asarray(T, dtype=np.float64)) for name, R, T in res["frames"]}


def read(path: Path, opts: ReaderOptions):
    root = Path(path)
    n = _scene_number(root)
    poses = read_mat_poses(_pose_file(root, n, opts))
    K = resolve_K(opts, None, root, GMU_K)
    unit = opts.scale if opts.scale is not None else (1.0 / SCENE_SCALES[n] if n in SCENE_SCALES else None)  # metres per unit
    notes = ["GMU Kitchens reader built from the release's documentation, not checked on the real data"]
    if unit is None:
        notes.append("no per-scene scale known for this folder name: poses are in COLMAP units")
    ds = depth_scale(opts, 1000.0)
    skips = Skips(strict=opts.strict)
    recs = []
    for c in list_images(root / "Images", "rgb_*"):
        fid = frame_id_from_path(c)
        if c.name not in poses:
            skips.add(fid, "not registered in the reconstruction", c)
            continue
        R, T = poses[c.name]
        cam_T_world = np.eye(4)
        cam_T_world[:3, :3] = R
        cam_T_world[:3, 3] = T
        why = rigidity_error(cam_T_world)
        if why is not None:  # e.g. a singular Rw2c, which np.linalg.inv cannot invert
            skips.add(fid, f"Rw2c/Tw2c is not a rigid transform: {why}", c)
            continue
        d = root / "Depths" / c.name.replace("rgb_", "depth_")
        recs.append(FrameRecord(frame_id=fid, color_path=c, world_T_cam=mirrored_world_T_cam(cam_T_world, unit),
                                K_color=K, depth_path=d if (root / "Depths").is_dir() else None, depth_scale=ds))
    seq = finish(root.name, root, NAME, recs, opts, skips=skips, notes=notes, scale_known=unit is not None,
                 scale_applied=True)
    return read_as_depth_agrees(seq, READINGS)


def mirrored_world_T_cam(cam_T_world: np.ndarray, metres_per_unit: float | None) -> np.ndarray:
    """The OpenCV ``world_T_cam`` of one frame's ``[Rw2c | Tw2c]`` read with a mirrored camera x axis
    (``F inv([Rw2c | Tw2c]) F``; ``READINGS`` turns it into the OpenGL reading), its translation times
    ``metres_per_unit`` (1 / |s|) where that is known."""
    world_T_cam = F_X @ np.linalg.inv(cam_T_world) @ F_X
    if metres_per_unit is not None:
        world_T_cam[:3, 3] *= metres_per_unit
    return world_T_cam
