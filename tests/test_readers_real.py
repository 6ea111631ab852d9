"""Readers on the real data in ../shared/data (skipped when absent)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from monoprior.geometry.poses import GL_TO_CV_44, pose_from_tq_np
from monoprior.io.errors import FrameSkippedWarning
from monoprior.io.inspect import check_poses, pair_disagreement
from monoprior.io.readers import detect_format, read_sequence


def _pair(seq, i, j):
    fi, fj = seq[i], seq[j]
    return pair_disagreement(fi.depth, fi.depth_K, fi.world_T_cam, fj.depth, fj.depth_K, fj.world_T_cam, step=2)


def test_icl_nuim(icl_dir, monkeypatch):
    import monoprior.io.readers._common as common
    import monoprior.io.images as images

    calls = []
    real_read_depth = common.read_depth
    monkeypatch.setattr(common, "read_depth", lambda *a, **k: calls.append(a[0]) or real_read_depth(*a, **k))
    monkeypatch.setattr(images, "read_color", lambda p: (_ for _ in ()).throw(AssertionError("decoded colour")))
    assert detect_format(icl_dir) == "icl"
    with pytest.warns(FrameSkippedWarning, match="skipped 1 frame"):
        seq = read_sequence(icl_dir)
    assert len(calls) == 1  # lazy: one depth map for the scale check, no colour decoded
    monkeypatch.undo()
    seq.load_color = lambda r: images.read_color(r.color_path)  # the sequence bound the patched loader
    assert len(seq) == 880 and seq.skipped == [("0", "no ground-truth pose")]
    assert seq.frame_ids[:3] == ["1", "2", "3"] and seq.frame_ids[-1] == "880"
    np.testing.assert_allclose(seq.records[0].K_color, [[481.2, 0, 319.5], [0, 480.0, 239.5], [0, 0, 1]])
    # line 2 of the freiburg file belongs to image 2, with the F T F left-handed fix
    F = np.diag([1.0, -1, 1, 1])
    T2 = pose_from_tq_np([-0.00473952, -0.00107861, -2.25009], [0.000447757, -4.2262e-05, 0.000114325, 1])
    np.testing.assert_allclose(seq.records[1].world_T_cam, F @ T2 @ F, atol=1e-12)
    # frames 30-40 apart reproject to a few millimetres
    for i, j in [(100, 135), (500, 540)]:
        d, overlap = _pair(seq, seq.index_of(str(i)), seq.index_of(str(j)))
        assert overlap > 0.5 and np.median(d) < 0.003, (i, j, np.median(d))
    f = seq[0]
    assert f.image.shape == (480, 640, 3) and f.depth.dtype == np.float32 and 0.5 < np.nanmedian(f.depth) < 6


def test_3dmatch_as_7scenes(shared_data):
    root = shared_data / "3dmatch"
    assert detect_format(root) == "7scenes"
    seq = read_sequence(root)  # dataset root with one seq-01: picked automatically
    assert seq.frame_ids == ["frame-000000", "frame-000001", "frame-000002", "frame-000116", "frame-000422"]
    K = np.loadtxt(root / "camera-intrinsics.txt")
    np.testing.assert_allclose(seq.records[0].K_color, K)  # from one level up
    raw = np.asarray(__import__("PIL.Image", fromlist=["Image"]).open(root / "seq-01" / "frame-000000.depth.png"))
    d = seq[0].depth
    assert np.array_equal(np.isnan(d), (raw == 0) | (raw == 65535))
    np.testing.assert_allclose(d[raw == raw[raw > 0].min()], raw[raw > 0].min() / 1000.0)
    dd, overlap = _pair(seq, 0, 1)
    assert overlap > 0.5 and np.median(dd) < 0.02


def test_scannet_sensreader_export(shared_data):
    scan = shared_data / "scannet_sample" / "scans_test" / "scene0707_00"
    assert detect_format(scan) == "scannet" and detect_format(scan.parent) == "scannet"
    seq = read_sequence(scan)
    assert seq.frame_ids == ["0", "1", "2"]
    r = seq.records[0]
    # colour 1296x968 vs depth 640x480: K_color is K_depth scaled by the size ratio (within 1%)
    assert r.K_depth is not None
    np.testing.assert_allclose(r.K_color[0, 0] / r.K_depth[0, 0], 1296 / 640, rtol=0.01)
    np.testing.assert_allclose(r.K_color[1, 1] / r.K_depth[1, 1], 968 / 480, rtol=0.01)
    np.testing.assert_allclose(r.K_color[:2, 2] / r.K_depth[:2, 2], [1296 / 640, 968 / 480], rtol=0.01)
    f = seq[0]
    assert f.image.shape == (968, 1296, 3) and f.depth.shape == (480, 640)
    np.testing.assert_allclose(f.world_T_cam, np.loadtxt(scan / "pose" / "0.txt"))
    d, overlap = _pair(seq, 0, 1)
    assert overlap > 0.8 and np.median(d) < 0.015


def test_scannet_simplerecon_layout_skips_invalid_poses(shared_data, tmp_path):
    src = shared_data / "scannet_sample" / "scans_test" / "scene0707_00"
    scan = tmp_path / "scans" / "scene0707_00"
    (scan / "sensor_data").mkdir(parents=True)
    (scan / "intrinsic").symlink_to(src / "intrinsic")
    for i in range(3):
        (scan / "sensor_data" / f"frame-{i:06d}.color.jpg").symlink_to(src / "color" / f"{i}.jpg")
        (scan / "sensor_data" / f"frame-{i:06d}.color.512.png").symlink_to(src / "color" / f"{i}.jpg")  # a cache, ignored
        (scan / "sensor_data" / f"frame-{i:06d}.depth.png").symlink_to(src / "depth" / f"{i}.png")
        pose = np.loadtxt(src / "pose" / f"{i}.txt")
        if i == 1:
            pose[:] = -np.inf  # ScanNet marks lost tracking this way
        np.savetxt(scan / "sensor_data" / f"frame-{i:06d}.pose.txt", pose)
    with pytest.warns(FrameSkippedWarning, match="1 x pose contains inf or NaN"):
        seq = read_sequence(tmp_path / "scans")
    assert seq.format == "scannet" and seq.frame_ids == ["frame-000000", "frame-000002"]
    assert len(seq.skipped) == 1 and seq.skipped[0][0] == "frame-000001"
    assert seq.records[0].K_depth[0, 0] == pytest.approx(575.66571)


def test_replica_nice_slam(shared_data):
    import trimesh

    root = shared_data / "replica" / "office0"
    assert detect_format(root) == "replica"
    seq = read_sequence(root)
    assert seq.frame_ids == ["frame000000", "frame000001", "frame000002", "frame000003"]
    # NICE-SLAM's cx, cy (599.5, 339.5) use +0.5 pixel centres: converted to integer centres
    np.testing.assert_allclose(seq.records[0].K_color, [[600, 0, 599.0], [0, 600, 339.0], [0, 0, 1]])
    assert seq.records[0].depth_scale == 6553.5
    traj = np.loadtxt(root / "traj.txt")
    np.testing.assert_allclose(seq.records[3].world_T_cam, traj[3].reshape(4, 4))
    d, overlap = _pair(seq, 0, 1)
    assert overlap > 0.9 and np.median(d) < 0.001  # exact renders
    # independent geometry: the scene mesh projected with the pose lands on the rendered depth,
    # and does not with the OpenGL reading of the same pose
    V = np.asarray(trimesh.load(shared_data / "replica" / "office0_mesh.ply").vertices)
    f = seq[0]

    def agreement(T):
        c_T_w = np.linalg.inv(T)
        P = V @ c_T_w[:3, :3].T + c_T_w[:3, 3]
        z = P[:, 2]
        ok = z > 0.1
        u = np.round(600 * P[:, 0] / np.where(ok, z, 1) + 599.0)
        v = np.round(600 * P[:, 1] / np.where(ok, z, 1) + 339.0)
        ok &= (u >= 0) & (v >= 0) & (u < 1200) & (v < 680)
        dz = np.abs(z[ok] - f.depth[v[ok].astype(int), u[ok].astype(int)])
        return ok.sum(), np.nanmean(dz < 0.05)

    n_cv, frac_cv = agreement(f.world_T_cam)
    n_gl, frac_gl = agreement(f.world_T_cam @ GL_TO_CV_44)
    assert n_cv > 3000 and frac_cv > 0.4, (n_cv, frac_cv)
    assert frac_gl < 0.25 * frac_cv or n_gl < 0.3 * n_cv


def test_redwood_log(shared_data):
    root = shared_data / "redwood_rgbd"
    assert detect_format(root) == "redwood"
    seq = read_sequence(root)
    assert seq.frame_ids == ["00000", "00001", "00002", "00003", "00004"]
    first_block = np.loadtxt(root / "trajectory.log", max_rows=4, skiprows=1)  # header "i j n" then a 4x4
    np.testing.assert_allclose(seq.records[0].world_T_cam, first_block)
    res = check_poses(seq)
    assert res.best == "as_given" and res.medians_m["as_given"] < 0.01
    assert res.medians_m["inverted"] > 2 * res.medians_m["as_given"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        odo = read_sequence(root, trajectory="odometry.log")
    assert not np.allclose(odo.poses(), seq.poses())


def test_scannet_sensor_data_folder_and_7scenes_default_guard(shared_data, tmp_path):
    src = shared_data / "scannet_sample" / "scans_test" / "scene0707_00"
    sd = tmp_path / "scene0707_00" / "sensor_data"
    sd.mkdir(parents=True)
    (sd.parent / "intrinsic").symlink_to(src / "intrinsic")
    (sd / "frame-000000.color.jpg").symlink_to(src / "color" / "0.jpg")
    np.savetxt(sd / "frame-000000.pose.txt", np.loadtxt(src / "pose" / "0.txt"))
    # the sensor_data folder itself is recognised as ScanNet (with its colour intrinsics) ...
    assert detect_format(sd) == "scannet"
    assert read_sequence(sd).records[0].K_color[0, 0] == pytest.approx(1165.723022)
    # ... and read as 7-Scenes it refuses the 640x480 default intrinsics for 1296x968 images
    from monoprior.io.errors import InputError

    with pytest.raises(InputError, match="not the 640x480 of the 7-Scenes default"):
        read_sequence(sd, format="7scenes")
