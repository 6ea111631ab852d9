"""Synthetic posed RGB-D sequences written in each layout (helpers for the reader/inspect tests).

The scene is the inside of an axis-aligned box room, rendered analytically (exact z-depth), so any
correctly read sequence reprojects its own depth with ~zero disagreement.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from monoprior.geometry.poses import GL_TO_CV_44

ROOM_MIN = np.array([-2.0, -1.2, -2.5])
ROOM_MAX = np.array([2.5, 1.3, 3.0])
W, H = 80, 60
K = np.array([[64.0, 0.0, 39.5], [0.0, 62.0, 29.5], [0.0, 0.0, 1.0]])


def rot(axis: str, deg: float) -> np.ndarray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def trajectory(n: int = 12) -> list[np.ndarray]:
    """Camera-to-world poses (OpenCV axes) moving and turning inside the room."""
    out = []
    for k in range(n):
        T = np.eye(4)
        T[:3, :3] = rot("y", 25.0 + 6.0 * k) @ rot("x", -8.0 + 1.5 * k) @ rot("z", 2.0 * math.sin(k))
        T[:3, 3] = [0.4 * math.sin(0.3 * k), 0.1 - 0.02 * k, -0.5 + 0.08 * k]
        out.append(T)
    return out


def render_depth(world_T_cam: np.ndarray, K_33: np.ndarray = K, w: int = W, h: int = H) -> np.ndarray:
    """Exact z-depth (metres) of the box room seen from ``world_T_cam``."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    d_cam = np.stack([(u - K_33[0, 2]) / K_33[0, 0], (v - K_33[1, 2]) / K_33[1, 1], np.ones_like(u)], -1)
    d_w = d_cam @ world_T_cam[:3, :3].T
    c = world_T_cam[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d_w > 0, (ROOM_MAX - c) / d_w, (ROOM_MIN - c) / d_w)
    t = np.where(np.isfinite(t) & (t > 0), t, np.inf)
    return t.min(-1).astype(np.float32)  # z of d_cam is 1, so the ray parameter is the z-depth


def render_color(world_T_cam: np.ndarray, K_33: np.ndarray = K, w: int = W, h: int = H, z: np.ndarray | None = None) -> np.ndarray:
    z = render_depth(world_T_cam, K_33, w, h) if z is None else z
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    P = np.stack([(u - K_33[0, 2]) / K_33[0, 0] * z, (v - K_33[1, 2]) / K_33[1, 1] * z, z], -1) @ world_T_cam[:3, :3].T + world_T_cam[:3, 3]
    checker = ((np.floor(P * 4).sum(-1)) % 2).astype(np.float64)
    img = np.stack([80 + 120 * checker, 60 + 40 * np.abs(np.sin(P[..., 0] * 3)), 90 + 60 * np.abs(np.cos(P[..., 1] * 2))], -1)
    return np.clip(img, 0, 255).astype(np.uint8)


def save_png(path: Path, arr: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(arr).save(path, compress_level=1)


def depth_u16(depth_m: np.ndarray, scale: float) -> np.ndarray:
    return np.clip(np.round(np.nan_to_num(depth_m) * scale), 0, 65535).astype(np.uint16)


def write_dvmvs(root: Path, n: int = 12) -> list[np.ndarray]:
    from monoprior.io.writers import write_dvmvs_frame, write_dvmvs_poses

    poses = trajectory(n)
    ids = [f"{i:06d}" for i in range(n)]
    for fid, T in zip(ids, poses):
        write_dvmvs_frame(root, fid, render_color(T), render_depth(T))
    write_dvmvs_poses(root, ids, poses, K)
    return poses


def quat_xyzw(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat()  # x, y, z, w


def write_tum(root: Path, n: int = 12, K_33: np.ndarray = K, w: int = W, h: int = H) -> tuple[list[np.ndarray], list[float]]:
    """TUM layout: colour at 30 Hz, depth 7 ms later; the true pose 3 ms after the colour stamp and
    decoy poses 12 and 16 ms away."""
    root.mkdir(parents=True, exist_ok=True)
    poses = trajectory(n)
    stamps = [1000.0 + i / 30.0 for i in range(n)]
    rgb, dep = ["# color images"], ["# depth maps"]
    for t, T in zip(stamps, poses):
        z = render_depth(T, K_33, w, h)
        save_png(root / "rgb" / f"{t:.6f}.png", render_color(T, K_33, w, h, z))
        save_png(root / "depth" / f"{t + 0.007:.6f}.png", depth_u16(z, 5000.0))
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        dep.append(f"{t + 0.007:.6f} depth/{t + 0.007:.6f}.png")
    (root / "rgb.txt").write_text("\n".join(rgb) + "\n")
    (root / "depth.txt").write_text("\n".join(dep) + "\n")
    gt = ["# timestamp tx ty tz qx qy qz qw"]
    for i, T in enumerate(poses):
        # the true pose at stamps[i] + 0.003, plus decoys 0.012 s away with a displaced pose
        for dt, off in ((0.003, 0.0), (-0.012, 0.5), (0.016, -0.5)):
            t = stamps[i] + dt
            q = quat_xyzw(T[:3, :3])
            p = T[:3, 3] + off
            gt.append(f"{t:.6f} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}")
    (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    return poses, stamps


def write_nerfstudio(root: Path, n: int = 12, with_depth: bool = True) -> list[np.ndarray]:
    """transforms.json with OpenGL camera-to-world and nerfstudio's +0.5 pixel-centre cx, cy."""
    poses = trajectory(n)
    frames = []
    for i, T in enumerate(poses):
        save_png(root / "images" / f"frame_{i:05d}.png", render_color(T))
        f = {"file_path": f"images/frame_{i:05d}.png", "transform_matrix": (T @ GL_TO_CV_44).tolist()}
        if with_depth:
            save_png(root / "depth" / f"frame_{i:05d}.png", depth_u16(render_depth(T), 1000.0))
            f["depth_file_path"] = f"depth/frame_{i:05d}.png"
        frames.append(f)
    meta = {"camera_model": "OPENCV", "fl_x": K[0, 0], "fl_y": K[1, 1], "cx": K[0, 2] + 0.5, "cy": K[1, 2] + 0.5,
            "w": W, "h": H, "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "frames": frames}
    (root / "transforms.json").write_text(json.dumps(meta, indent=1))
    return poses


def write_colmap(root: Path, n: int = 8, camera: str = "PINHOLE", world_scale: float = 1.0) -> list[np.ndarray]:
    """COLMAP project: images/ + sparse/0/{cameras,images,points3D}.txt from known poses.

    ``world_scale`` multiplies the translations written (an SfM model in other units).
    """
    poses = trajectory(n)
    model = root / "sparse" / "0"
    model.mkdir(parents=True, exist_ok=True)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5
    params = {"PINHOLE": f"{fx} {fy} {cx} {cy}", "SIMPLE_PINHOLE": f"{fx} {cx} {cy}",
              "OPENCV": f"{fx} {fy} {cx} {cy} 0.01 0 0 0", "SIMPLE_RADIAL": f"{fx} {cx} {cy} 0.01"}[camera]
    (model / "cameras.txt").write_text(f"# Camera list\n1 {camera} {W} {H} {params}\n")
    lines = ["# Image list with two lines of data per image:", "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME"]
    order = list(range(n))[::-1]  # images.txt order is not the frame order
    for i in order:
        T = poses[i]
        cTw = np.linalg.inv(T)
        q = quat_xyzw(cTw[:3, :3])
        t = cTw[:3, 3] * world_scale
        name = f"img_{i:03d}.png"
        save_png(root / "images" / name, render_color(T))
        lines.append(f"{i + 1} {q[3]:.12f} {q[0]:.12f} {q[1]:.12f} {q[2]:.12f} {t[0]:.12f} {t[1]:.12f} {t[2]:.12f} 1 {name}")
        lines.append("" if i % 2 else "10.5 20.5 -1 30.5 40.5 7")  # empty POINTS2D lines happen
    (model / "images.txt").write_text("\n".join(lines) + "\n")
    (model / "points3D.txt").write_text("# empty\n")
    return poses


def write_manifest(root: Path, n: int = 10, **extra) -> tuple[Path, list[np.ndarray]]:
    poses = trajectory(n)
    frames = []
    for i, T in enumerate(poses):
        save_png(root / "rgb" / f"{i:04d}.color.png", render_color(T))
        save_png(root / "d" / f"{i:04d}.png", depth_u16(render_depth(T), 4000.0))
        frames.append({"color": f"rgb/{i:04d}.color.png", "depth": f"d/{i:04d}.png", "world_T_cam": T.tolist()})
    meta = {"format": "monoprior-manifest", "version": 1, "name": "synthetic_room", "K": K.tolist(),
            "depth_scale": 4000.0, "frames": frames}
    meta.update(extra)
    path = root / "monoprior.json"
    path.write_text(json.dumps(meta))
    return path, poses


def write_7scenes(seq_dir: Path, n: int = 6, intrinsics_in_parent: bool = True, colour_ext: str = "png") -> list[np.ndarray]:
    poses = trajectory(n)
    seq_dir.mkdir(parents=True, exist_ok=True)
    for i, T in enumerate(poses):
        save_png(seq_dir / f"frame-{i:06d}.color.{colour_ext}", render_color(T))
        d = depth_u16(render_depth(T), 1000.0)
        d[0, :5] = 65535  # 7-Scenes' other invalid value
        save_png(seq_dir / f"frame-{i:06d}.depth.png", d)
        np.savetxt(seq_dir / f"frame-{i:06d}.pose.txt", T)
    kdir = seq_dir.parent if intrinsics_in_parent else seq_dir
    np.savetxt(kdir / "camera-intrinsics.txt", K)
    return poses


def test_crop_moves_K_with_the_pixels_and_keeps_depth_whole(tmp_path):
    """--crop: the cropped image is the slice of the original, a world point projects to the same
    place minus the crop's corner, and the depth map (GT, a sensor prior) is the whole map seen through
    the uncropped camera; a crop outside the image is a one-line error naming the file."""
    import pytest

    from monoprior.io.errors import InputError
    from monoprior.io.readers import read_sequence
    from monoprior.io.sensors import depth_intrinsics
    from monoprior.synthetic import sample

    sample(tmp_path / "s")
    whole = read_sequence(tmp_path / "s")
    crop = read_sequence(tmp_path / "s", crop="10,20,90,100")
    assert len(crop) == len(whole) and crop.records[0].color_size == (90, 100)
    a, b = whole[3], crop[3]
    assert np.array_equal(b.image, a.image[20:120, 10:100])
    X = np.array([0.3, -0.2, 2.0])
    pa, pb = a.K_color @ X, b.K_color @ X
    assert np.allclose(pb[:2] / pb[2], pa[:2] / pa[2] - [10, 20])
    assert np.array_equal(b.depth, a.depth, equal_nan=True)
    assert np.allclose(b.K_depth, depth_intrinsics(whole.records[3], a.depth.shape))
    with pytest.raises(InputError, match="leaves the 160x120 colour image"):
        read_sequence(tmp_path / "s", crop="100,0,90,100")
    with pytest.raises(InputError, match="crop must be"):
        read_sequence(tmp_path / "s", crop="1,2,3")


def test_focal_error_scales_the_focal_lengths_and_leaves_the_pixels_as_read(tmp_path, shared_data):
    """--focal-error F: fx and fy of the colour (and a depth camera's) K times F about the same principal
    point; the images and depth load exactly as read, undistorted through the true K (TUM fr1's lens);
    a layout that registers depth from a separate sensor, and a factor <= 0, are one-line errors."""
    import dataclasses

    import pytest

    from monoprior.io.errors import InputError
    from monoprior.io.readers import read_sequence
    from monoprior.io.sequence import misstate_focal
    from monoprior.synthetic import sample

    sample(tmp_path / "s")
    whole, wrong = read_sequence(tmp_path / "s"), read_sequence(tmp_path / "s", focal_error=1.05)
    for a, b in zip(whole.records, wrong.records):
        assert np.allclose(np.diag(b.K_color)[:2], 1.05 * np.diag(a.K_color)[:2]) and np.array_equal(b.K_color[:, 2], a.K_color[:, 2])
        assert b.K_depth is None and np.array_equal(b.world_T_cam, a.world_T_cam)
    assert np.array_equal(wrong[2].image, whole[2].image) and np.array_equal(wrong[2].depth, whole[2].depth, equal_nan=True)
    assert "--focal-error" in wrong.notes[-1]
    tum = shared_data / "tum" / "rgbd_dataset_freiburg1_xyz"
    if tum.is_dir():  # undistortion needs the true K: the loaded image is the one read without the error
        a, b = read_sequence(tum, max_frames=2), read_sequence(tum, max_frames=2, focal_error=0.95)
        assert a.records[0].undistort is not None and np.array_equal(b[1].image, a[1].image)
        assert np.isclose(b.records[1].K_color[0, 0], 0.95 * a.records[1].K_color[0, 0])
    depth_cam = dataclasses.replace(whole, records=[dataclasses.replace(r, K_depth=r.K_color / 2 + np.diag([0, 0, 0.5]))
                                                    for r in whole.records])
    assert np.allclose(misstate_focal(depth_cam, 0.9).records[0].K_depth[0, 0], 0.9 * depth_cam.records[0].K_depth[0, 0])
    sensor = dataclasses.replace(whole, records=[dataclasses.replace(whole.records[0], depth_sensor=object())])
    with pytest.raises(InputError, match="focal_error needs depth in the colour camera"):
        misstate_focal(sensor, 1.05)
    with pytest.raises(InputError, match="focal_error must be a positive number"):
        read_sequence(tmp_path / "s", focal_error=0)


def test_pose_noise_is_seeded_rigid_and_of_the_given_size(tmp_path):
    """--pose-noise T,R: every pose stays a rigid transform, the centre offsets and rotation angles have the
    given per-axis spread, the same seed gives the same poses, pixels and depth are untouched."""
    import pytest

    from monoprior.io.errors import InputError
    from monoprior.io.readers import read_sequence
    from monoprior.io.sequence import perturb_poses
    from monoprior.synthetic import sample

    sample(tmp_path / "s")
    whole = read_sequence(tmp_path / "s")
    noisy = read_sequence(tmp_path / "s", pose_noise="0.01,0.5")
    again = read_sequence(tmp_path / "s", pose_noise="0.01,0.5")
    assert all(np.array_equal(a.world_T_cam, b.world_T_cam) for a, b in zip(noisy.records, again.records))
    big = perturb_poses(whole.subset(list(range(len(whole))) * 25), 0.01, 0.5, seed=1)
    base = whole.subset(list(range(len(whole))) * 25)
    dt = np.stack([b.world_T_cam[:3, 3] - a.world_T_cam[:3, 3] for a, b in zip(base.records, big.records)])
    R = np.stack([a.world_T_cam[:3, :3].T @ b.world_T_cam[:3, :3] for a, b in zip(base.records, big.records)])
    assert np.allclose(np.linalg.det(R), 1.0) and np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-5)
    angle = np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert dt.std() == pytest.approx(0.01, rel=0.1)
    assert np.sqrt(np.mean(angle ** 2)) == pytest.approx(0.5 * np.sqrt(3), rel=0.1)  # |w| of 3 axes
    assert np.array_equal(noisy[2].image, whole[2].image) and np.array_equal(noisy[2].depth, whole[2].depth, equal_nan=True)
    with pytest.raises(InputError, match="pose_noise must be"):
        read_sequence(tmp_path / "s", pose_noise="0.01")


def test_correlated_pose_noise_drifts_has_the_given_size_and_survives_smoothing():
    """--pose-noise T,R,L: per-frame spread T as for independent noise, but neighbouring frames share most
    of it (lag-1 correlation exp(-1 / (4 L^2)) of a Gaussian filter of L frames), so the error between
    frames a few apart is far below the independent noise's; a 7-frame quadratic smoother removes two
    thirds of independent noise and a third of the correlated (over 3 frames)."""
    import pytest

    from monoprior.geometry.poses import smooth_trajectory_np
    from monoprior.io.sequence import correlated_noise, parse_pose_noise

    rng = np.random.default_rng(0)
    iid, cor = correlated_noise(rng, 20000, 0.0), correlated_noise(rng, 20000, 3.0)
    assert iid.std() == pytest.approx(1.0, rel=0.03) and cor.std() == pytest.approx(1.0, rel=0.05)
    lag1 = np.mean([np.corrcoef(cor[:-1, a], cor[1:, a])[0, 1] for a in range(3)])
    assert lag1 == pytest.approx(np.exp(-1 / (4 * 9.0)), abs=0.02) and abs(np.corrcoef(iid[:-1, 0], iid[1:, 0])[0, 1]) < 0.03
    T = np.tile(np.eye(4), (400, 1, 1))
    left = {}
    for name, x in (("iid", iid[:400]), ("correlated", cor[:400])):
        Tn = T.copy()
        Tn[:, :3, 3] = 0.005 * x
        left[name] = np.abs(smooth_trajectory_np(Tn, 3)[:, :3, 3]).std() / 0.005
    assert left["iid"] < 0.4 and left["correlated"] > 0.6
    assert parse_pose_noise("0.005,0.2") == (0.005, 0.2, 0.0) and parse_pose_noise("0.005,0.2,3") == (0.005, 0.2, 3.0)


def test_smooth_poses_undoes_most_of_the_pose_noise(tmp_path):
    """--smooth-poses K after --pose-noise brings the centres of a smooth hand-held path back towards the
    exact ones; a bad half-window is one line."""
    import pytest

    from monoprior.io.errors import InputError
    from monoprior.io.readers import read_sequence
    from monoprior.synthetic import sample

    sample(tmp_path / "s")
    exact = read_sequence(tmp_path / "s")
    noisy = read_sequence(tmp_path / "s", pose_noise="0.005,0")
    fixed = read_sequence(tmp_path / "s", pose_noise="0.005,0", smooth_poses=3)
    err = lambda s: np.sqrt(np.mean([np.sum((a.world_T_cam[:3, 3] - b.world_T_cam[:3, 3]) ** 2)
                                     for a, b in zip(exact.records[3:-3], s.records[3:-3])]))
    assert err(fixed) < 0.7 * err(noisy)
    assert "smoothed over 7 frames" in fixed.notes[-1]
    with pytest.raises(InputError, match="smooth_poses must be"):
        read_sequence(tmp_path / "s", smooth_poses=-1)


def test_confidence_png_round_trips_to_8_bits_and_refuses_a_depth_png(tmp_path):
    """A view confidence in [0, 1] (NaN and out-of-range values clipped) is written as round(255 c) and read
    back within half a level; a 16-bit depth PNG is not a confidence (one line naming the file)."""
    from monoprior.io.errors import InputError
    from monoprior.io.images import read_confidence_png, write_confidence_png, write_mm_png

    rng = np.random.default_rng(0)
    c = rng.random((7, 9)).astype(np.float32)
    c[0, 0], c[0, 1], c[0, 2] = np.nan, -0.5, 2.0
    write_confidence_png(tmp_path / "c.png", c)
    back = read_confidence_png(tmp_path / "c.png")
    assert back.shape == c.shape and back[0, 0] == 0 and back[0, 1] == 0 and back[0, 2] == 1
    assert np.abs(back - c)[1:].max() <= 0.5 / 255 + 1e-7
    write_mm_png(tmp_path / "d.png", np.full((4, 4), 1500, np.uint16))
    with pytest.raises(InputError, match="d.png.*8-bit"):
        read_confidence_png(tmp_path / "d.png")
