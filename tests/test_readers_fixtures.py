"""Readers on small layouts the tests write themselves (TUM, dvmvs, nerfstudio, COLMAP, manifest,
7-Scenes multi-sequence, GMU Kitchens): known OpenCV poses and intrinsics must come back."""

from __future__ import annotations

import json
import re
import warnings

import numpy as np
import pytest

from monoprior.io.errors import FrameSkippedWarning, InputError
from monoprior.io.inspect import check_poses
from monoprior.io.readers import FORMATS, detect_format, read_sequence, sevenscenes
from test_readers_helpers import (K, W, H, render_depth, trajectory, write_7scenes, write_colmap, write_dvmvs,
                                  write_manifest, write_nerfstudio, write_tum)


def _poses_close(seq, poses, atol=1e-6):
    got = seq.poses()
    assert got.shape == (len(poses), 4, 4)
    np.testing.assert_allclose(got, np.stack(poses), atol=atol)


def test_every_format_is_registered():
    assert set(FORMATS) == {"dvmvs", "7scenes", "tum", "icl", "scannet", "replica", "redwood", "nerfstudio", "colmap",
                            "gmu", "manifest", "record3d", "stray"}


def test_dvmvs_round_trip_and_depth(tmp_path):
    poses = write_dvmvs(tmp_path / "s", n=6)
    assert detect_format(tmp_path / "s") == "dvmvs"
    seq = read_sequence(tmp_path / "s")
    assert seq.frame_ids == [f"{i:06d}" for i in range(6)]
    _poses_close(seq, poses, atol=1e-7)
    np.testing.assert_allclose(seq.records[0].K_color, K)
    f = seq[3]
    assert f.image.shape == (H, W, 3) and f.depth.dtype == np.float32
    # uint16 mm round trip: within half a millimetre of the exact render
    assert np.nanmax(np.abs(f.depth - render_depth(poses[3]))) <= 0.0005 + 1e-6
    # stride / start / max_frames
    sub = read_sequence(tmp_path / "s", stride=2, start=1, max_frames=2)
    assert sub.frame_ids == ["000001", "000003"]


def test_tum_association_picks_nearest_stamps(tmp_path):
    from monoprior.io.readers.tum import TUM_CAMERAS

    root = tmp_path / "rgbd_dataset_freiburg3_synthetic"
    poses, stamps = write_tum(root, n=5, K_33=TUM_CAMERAS["fr3"], w=640, h=480)
    assert detect_format(root) == "tum"
    seq = read_sequence(root)
    assert len(seq) == 5
    # true pose is 3 ms away, decoys 12 and 16 ms away: the nearest must win
    _poses_close(seq, poses, atol=1e-6)
    for r, t in zip(seq.records, stamps):
        assert abs(r.extra["pose_time"] - (t + 0.003)) < 2e-6
        assert abs(r.extra["depth_time"] - (t + 0.007)) < 2e-6
        assert r.depth_scale == 5000.0
    np.testing.assert_allclose(seq.records[0].K_color[0, 0], 535.4)  # fr3 from the folder name
    # a tolerance below the 3 ms offset leaves no frame with a pose: empty sequence error
    with pytest.warns(FrameSkippedWarning), pytest.raises(InputError, match="no usable frames"):
        read_sequence(root, tolerance=0.002)
    # the depth reprojects exactly with the name's intrinsics; explicit ones beat the name
    res = check_poses(seq, n_pairs=3)
    assert res.medians_m["as_given"] < 1e-3 and res.best == "as_given"
    seq = read_sequence(root, fx=500.0, fy=500.0, cx=320.0, cy=240.0)
    np.testing.assert_allclose(seq.records[0].K_color[0], [500.0, 0, 320.0])


def test_tum_camera_must_be_known(tmp_path):
    root = tmp_path / "my_tum_like_capture"
    write_tum(root, n=3, K_33=K * [[8, 1, 8], [1, 8, 8], [1, 1, 1]], w=640, h=480)
    with pytest.raises(InputError, match="fr1/fr2/fr3"):
        read_sequence(root, format="tum")
    seq = read_sequence(root, camera="fr1")
    np.testing.assert_allclose(seq.records[0].K_color[:2, :3], [[517.3, 0, 318.6], [0, 516.5, 255.3]])


def test_nerfstudio_round_trip_from_opencv_poses(tmp_path):
    poses = write_nerfstudio(tmp_path / "ns", n=10)
    assert detect_format(tmp_path / "ns") == "nerfstudio"
    seq = read_sequence(tmp_path / "ns" / "transforms.json")
    _poses_close(seq, poses, atol=1e-9)
    np.testing.assert_allclose(seq.records[0].K_color, K)  # +0.5 pixel-centre shift undone
    assert seq.scale_known
    res = check_poses(seq)
    assert res.best == "as_given" and res.medians_m["as_given"] < 1e-3
    assert res.medians_m["opengl"] > 20 * max(res.medians_m["as_given"], 1e-4)


def test_nerfstudio_per_frame_intrinsics(tmp_path):
    write_nerfstudio(tmp_path / "ns", n=3, with_depth=False)
    meta = json.loads((tmp_path / "ns" / "transforms.json").read_text())
    meta["frames"][1].update({"fl_x": 70.0, "fl_y": 71.0, "cx": 41.0, "cy": 31.0})
    (tmp_path / "ns" / "transforms.json").write_text(json.dumps(meta))
    seq = read_sequence(tmp_path / "ns")
    np.testing.assert_allclose(seq.records[1].K_color, [[70, 0, 40.5], [0, 71, 30.5], [0, 0, 1]])
    np.testing.assert_allclose(seq.records[0].K_color, K)
    assert not seq.scale_known  # no depth, no scale given


@pytest.mark.parametrize("camera", ["PINHOLE", "SIMPLE_PINHOLE", "OPENCV", "SIMPLE_RADIAL"])
def test_colmap_round_trip(tmp_path, camera):
    poses = write_colmap(tmp_path / "proj", n=5, camera=camera, world_scale=3.0)
    assert detect_format(tmp_path / "proj") == "colmap"
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        seq = read_sequence(tmp_path / "proj")
    msgs = " ".join(str(x.message) for x in w)
    assert "arbitrary scale" in msgs and not seq.scale_known
    distorted = camera in ("OPENCV", "SIMPLE_RADIAL")
    assert "distortion" not in msgs  # removed by default, so nothing to warn about
    assert any(n.startswith("undistorted: ") for n in seq.notes) == distorted
    assert (seq.records[0].undistort is not None) == distorted
    if distorted:
        assert seq.records[0].undistort.coeffs[0] == 0.01  # k1 as written
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            raw = read_sequence(tmp_path / "proj", undistort=False)
        assert "NOT removed" in " ".join(str(x.message) for x in w) and raw.records[0].undistort is None
    assert seq.frame_ids == [f"img_{i:03d}" for i in range(5)]  # sorted by name, not file order
    expected_K = K.copy()
    if camera.startswith("SIMPLE"):
        expected_K[1, 1] = K[0, 0]
    np.testing.assert_allclose(seq.records[0].K_color, expected_K)
    scaled = [T.copy() for T in poses]
    for T in scaled:
        T[:3, 3] *= 3.0
    _poses_close(seq, scaled, atol=1e-8)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        metric = read_sequence(tmp_path / "proj" / "sparse" / "0", scale=1 / 3.0)
    _poses_close(metric, poses, atol=1e-8)
    assert metric.scale_known


def test_manifest_round_trip_and_conventions(tmp_path):
    path, poses = write_manifest(tmp_path / "m", n=6)
    assert detect_format(tmp_path / "m") == "manifest" and detect_format(path) == "manifest"
    seq = read_sequence(path)
    assert seq.name == "synthetic_room" and seq.frame_ids == [f"{i:04d}" for i in range(6)]  # '.color' stripped
    _poses_close(seq, poses)
    f = seq[2]
    assert np.nanmax(np.abs(f.depth - render_depth(poses[2]))) <= 0.5 / 4000 + 1e-6  # depth_scale 4000 honoured
    res = check_poses(seq)
    assert res.ok and res.medians_m["as_given"] < 1e-3
    # the same poses written as cam_T_world with OpenGL axes read back identical
    meta = json.loads(path.read_text())
    for fr, T in zip(meta["frames"], poses):
        fr["world_T_cam"] = np.linalg.inv(T @ np.diag([1.0, -1, -1, 1])).tolist()
    meta.update(pose_convention="cam_T_world", camera_axes="opengl")
    path.write_text(json.dumps(meta))
    _poses_close(read_sequence(path), poses, atol=1e-9)


def test_manifest_paths_confined_to_its_folder(tmp_path):
    path, _ = write_manifest(tmp_path / "m", n=2)
    meta = json.loads(path.read_text())
    outside = tmp_path / "outside.png"
    outside.write_bytes((tmp_path / "m" / "rgb" / "0000.color.png").read_bytes())
    meta["frames"][0]["color"] = "../outside.png"
    path.write_text(json.dumps(meta))
    with pytest.raises(InputError, match="leaves the manifest's folder"):
        read_sequence(path)
    seq = read_sequence(path, allow_outside=True)
    assert seq.records[0].color_path == outside.resolve()


def test_7scenes_single_and_multi_sequence(tmp_path):
    scene = tmp_path / "chess"
    p1 = write_7scenes(scene / "seq-01", n=4)
    write_7scenes(scene / "seq-02", n=3, colour_ext="jpg")
    assert detect_format(scene) == "7scenes" and detect_format(scene / "seq-01") == "7scenes"
    with pytest.raises(InputError, match="holds 2 sequences"):
        read_sequence(scene)
    s2 = read_sequence(scene, sequence="seq-02")
    assert len(s2) == 3 and s2.frame_ids[0] == "frame-000000"
    s1 = read_sequence(scene / "seq-01")
    _poses_close(s1, p1, atol=1e-9)
    np.testing.assert_allclose(s1.records[0].K_color, K)  # camera-intrinsics.txt one level up
    d = s1[0].depth
    assert np.isnan(d[0, :5]).all() and np.isfinite(d[1:, :]).all()  # 65535 is invalid


def test_7scenes_default_intrinsics(tmp_path):
    from test_readers_helpers import save_png

    seq_dir = tmp_path / "seq-01"
    for i in range(2):
        save_png(seq_dir / f"frame-{i:06d}.color.png", np.zeros((480, 640, 3), np.uint8))
        save_png(seq_dir / f"frame-{i:06d}.depth.png", np.full((480, 640), 2000, np.uint16))
        np.savetxt(seq_dir / f"frame-{i:06d}.pose.txt", np.eye(4))
    seq = read_sequence(seq_dir)
    # colour: the Kinect's RGB camera; depth: the depth camera's 585, registered into the colour camera
    np.testing.assert_allclose(seq.records[0].K_color, [[525, 0, 320], [0, 525, 240], [0, 0, 1]])
    np.testing.assert_allclose(seq.records[0].depth_sensor.K_33, [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
    assert seq.records[0].K_depth is None and any("7-Scenes Kinect" in n for n in seq.notes)
    # the pose is the colour camera's: the depth camera's (identity here) moved by the Kinect offset
    np.testing.assert_allclose(seq.records[0].world_T_cam, np.linalg.inv(sevenscenes.KINECT_COLOR_T_DEPTH), atol=1e-12)
    d = seq[0].depth
    # a wall 2 m away: the wider colour camera (f 525) sees depth only inside the depth camera's (f 585) view
    assert d.shape == (480, 640) and abs(np.isfinite(d).mean() - (525 / 585) ** 2) < 0.01
    assert np.nanmax(np.abs(d - 2.0)) < 0.04


def _write_gmu(tmp_path, poses, axes: str, depth_mm) -> Path:
    """A GMU scene 2 whose .mat holds ``poses`` (OpenCV, metres) as the reconstruction would under
    ``axes`` (the reader's two readings, gmu.READINGS, inverted), ``depth_mm(T)`` its depth PNGs."""
    from scipy.io import savemat

    from monoprior.geometry.poses import GL_TO_CV_44
    from monoprior.io.readers.gmu import AXES_MIRRORED, F_X, SCENE_SCALES
    from test_readers_helpers import save_png

    root = tmp_path / "gmu_scene_002"
    frames = []
    for i, T in enumerate(poses):
        save_png(root / "Images" / f"rgb_{i + 1}.png", np.zeros((1080, 1920, 3), np.uint8))
        save_png(root / "Depths" / f"depth_{i + 1}.png", depth_mm(T))
        Tm = F_X @ T @ F_X if axes == AXES_MIRRORED else T @ GL_TO_CV_44
        Tm[:3, 3] *= SCENE_SCALES[2]
        c = np.linalg.inv(Tm)
        frames.append((np.array([1048.0, 0.0, 0.0]), c[:3, :3], c[:3, 3][None], f"rgb_{i + 1}.png"))
    info = tmp_path / "gmu-kitchens_info" / "scene_pose_info"
    info.mkdir(parents=True)
    arr = np.empty((1, len(frames)), dtype=[("intr", object), ("Rw2c", object), ("Tw2c", object), ("imgName", object)])
    for k, fr in enumerate(frames):
        arr[0, k] = fr
    savemat(info / "scene_2_reconstruct_info_frame_sort.mat", {"frames": arr})
    return root


def test_gmu_kitchens_layout(tmp_path):
    """GMU's Rw2c/Tw2c (reconstruction units) -> rigid OpenCV poses in metres; a flat depth map cannot
    tell the two camera-axes readings apart, so the mirrored one is kept and the note says why."""
    from monoprior.io.readers.gmu import AXES_MIRRORED, GMU_K

    poses = trajectory(4)
    root = _write_gmu(tmp_path, poses, AXES_MIRRORED, lambda T: np.full((1080, 1920), 1500, np.uint16))
    assert detect_format(root) == "gmu"
    seq = read_sequence(root)
    assert seq.frame_ids == ["rgb_1", "rgb_2", "rgb_3", "rgb_4"]
    _poses_close(seq, poses, atol=1e-9)
    np.testing.assert_allclose(seq.records[0].K_color, GMU_K)
    assert abs(float(np.nanmedian(seq[0].depth)) - 1.5) < 1e-6
    assert any(n.startswith("camera axes: mirrored x") and "neither clearly agrees" in n for n in seq.notes)


def test_gmu_without_usable_depth_keeps_the_mirrored_reading(tmp_path):
    """No valid depth (all zero): no pair overlaps under either reading, and the mirrored one is kept."""
    from monoprior.io.readers.gmu import AXES_MIRRORED

    poses = trajectory(4)
    root = _write_gmu(tmp_path, poses, AXES_MIRRORED, lambda T: np.zeros((1080, 1920), np.uint16))
    seq = read_sequence(root, check_depth_scale=False)
    _poses_close(seq, poses, atol=1e-9)
    assert any(n.startswith("camera axes: mirrored x") and "no overlap mirrored x, no overlap OpenGL" in n
               and "neither clearly agrees" in n for n in seq.notes)


@pytest.mark.parametrize("axes", ["mirrored x", "OpenGL"])
def test_gmu_camera_axes_from_the_depth(tmp_path, axes):
    """Both readings of GMU's cameras (mirrored x with a positive scale, OpenGL axes with a negative one)
    give the same rotations between frames and opposite translations; with the box room's depth the
    reader takes the one that wrote the file, and the other reprojects the depth far worse."""
    from monoprior.io.readers.gmu import GMU_K

    poses = trajectory(4)
    root = _write_gmu(tmp_path, poses, axes, lambda T: np.round(render_depth(T, GMU_K, 1920, 1080) * 1000).astype(np.uint16))
    seq = read_sequence(root)
    _poses_close(seq, poses, atol=1e-9)
    note = next(n for n in seq.notes if n.startswith("camera axes: "))
    assert note.startswith(f"camera axes: {axes} (") and "neither" not in note
    mm = {name: float(v) for v, name in re.findall(r"([\d.]+) mm (mirrored x|OpenGL)", note)}
    right, wrong = mm[axes], mm["mirrored x" if axes == "OpenGL" else "OpenGL"]
    assert right <= 2 and wrong >= 20, note


def test_scale_option_applies_to_every_layout(tmp_path):
    poses = write_dvmvs(tmp_path / "s", n=3)
    seq = read_sequence(tmp_path / "s", scale=2.0, check_depth_scale=False)
    got = seq.poses()
    np.testing.assert_allclose(got[:, :3, :3], np.stack(poses)[:, :3, :3])
    np.testing.assert_allclose(got[:, :3, 3], 2.0 * np.stack(poses)[:, :3, 3])


def test_7scenes_dataset_root(tmp_path):
    write_7scenes(tmp_path / "chess" / "seq-01", n=2)
    write_7scenes(tmp_path / "fire" / "seq-01", n=3)
    assert detect_format(tmp_path) == "7scenes"
    with pytest.raises(InputError, match=r"chess/seq-01, fire/seq-01"):
        read_sequence(tmp_path)
    with pytest.raises(InputError, match="has no sequence 'seq-01'"):  # ambiguous short name
        read_sequence(tmp_path, sequence="seq-01")
    seq = read_sequence(tmp_path, sequence="fire/seq-01")
    assert len(seq) == 3 and seq.name == "fire/seq-01"
