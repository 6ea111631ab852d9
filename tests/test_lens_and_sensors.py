"""Lens distortion (geometry.distortion, the readers that remove it) and two-camera sensors
(geometry.registration, the 7-Scenes reader): round trips, analytic answers, real TUM frames and a
synthetic two-camera Kinect sequence."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from monoprior.cli.main import main
from monoprior.geometry.distortion import (LensDistortion, distort_pixels, monotonic_radius, remap_bilinear,
                                           remap_nearest, undistort_pixels, undistortion_map)
from monoprior.geometry.registration import register_depth
from monoprior.io.errors import InputError
from monoprior.io.inspect import check_poses
from monoprior.io.readers import read_sequence, sevenscenes, tum
from monoprior.synthetic.kinect import write_7scenes_two_camera

W, H = 640, 480
K_FR1 = tum.TUM_CAMERAS["fr1"]
FR1 = tum.TUM_DISTORTION["fr1"]
DISTORTIONS = [FR1, tum.TUM_DISTORTION["fr2"],
               LensDistortion("COLMAP OPENCV", (-0.12, 0.03, 0.001, -0.0007)),
               LensDistortion("COLMAP FULL_OPENCV", (0.1, -0.05, 0.0005, 0.0002, 0.01, 0.02, -0.01, 0.005))]


def _pixels(step: int = 8) -> np.ndarray:
    v, u = np.mgrid[0:H:step, 0:W:step].astype(np.float64)
    return np.stack([u.ravel(), v.ravel()], 1)


@pytest.mark.parametrize("dist", DISTORTIONS, ids=lambda d: d.model)
def test_distort_undistort_round_trip(dist):
    p = _pixels()
    und = undistort_pixels(p, K_FR1, dist)
    assert np.isfinite(und).all()  # every pixel of a 640x480 image lies inside these models' valid radius
    np.testing.assert_allclose(distort_pixels(und, K_FR1, dist), p, atol=1e-6)  # distort(undistort(p)) = p
    np.testing.assert_allclose(undistort_pixels(distort_pixels(p, K_FR1, dist), K_FR1, dist), p, atol=1e-6)


def test_distortion_is_brown_conrady_in_integer_pixel_centres():
    # kornia's maths against the formula written out, with our K (integer pixel centres): the
    # principal point is a fixed point and the shift grows with the radius as k1 r^2 + k2 r^4 + ...
    p = _pixels(37)
    k1, k2, p1, p2, k3 = FR1.coeffs
    x, y = (p[:, 0] - K_FR1[0, 2]) / K_FR1[0, 0], (p[:, 1] - K_FR1[1, 2]) / K_FR1[1, 1]
    r2 = x * x + y * y
    rad = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    expected = np.stack([xd * K_FR1[0, 0] + K_FR1[0, 2], yd * K_FR1[1, 1] + K_FR1[1, 2]], 1)
    np.testing.assert_allclose(distort_pixels(p, K_FR1, FR1), expected, atol=1e-9)
    pp = K_FR1[[0, 1], [2, 2]][None]
    np.testing.assert_allclose(distort_pixels(pp, K_FR1, FR1), pp, atol=1e-12)


def test_a_model_that_folds_back_is_cut_at_its_valid_radius():
    strong = LensDistortion("strong barrel", (-0.6, 0.0, 0.0, 0.0))  # r (1 - 0.6 r^2) peaks at r = 1 / sqrt(1.8)
    assert monotonic_radius(strong) == pytest.approx(1 / np.sqrt(1.8), abs=2e-3)
    assert monotonic_radius(FR1) == np.inf or monotonic_radius(FR1) > 1.0  # far beyond a 640x480 Kinect image
    K = np.array([[200.0, 0, 319.5], [0, 200.0, 239.5], [0, 0, 1]])  # wide lens: the corners are past the fold
    m = undistortion_map(K, strong, W, H)
    assert np.isnan(m[0, 0]).all() and np.isfinite(m[H // 2, W // 2]).all()


def _line_centres(img: np.ndarray, x0: int, rows, half: int = 16) -> np.ndarray:
    """Column of the darkness centroid of the vertical line near ``x0`` in each of ``rows``."""
    cols = np.arange(x0 - half, x0 + half + 1)
    wts = 255.0 - img[np.ix_(rows, cols)].astype(np.float64)
    return (wts * cols).sum(1) / wts.sum(1)


def test_undistortion_straightens_a_distorted_grid():
    # the image the fr1 lens makes of a grid of straight lines u, v = 32 + 64 k of the ideal pinhole image
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    ideal = undistort_pixels(np.stack([u.ravel(), v.ravel()], 1), K_FR1, FR1).reshape(H, W, 2)

    def grid(coord):
        d = coord % 64.0 - 32.0  # zero on the lines
        return np.nan_to_num(255.0 - 200.0 * np.exp(-d * d / (2 * 1.5**2)), nan=255.0)

    straightened = undistortion_map(K_FR1, FR1, W, H)
    for axis in (0, 1):  # vertical lines, then horizontal ones (measured on the transposed image)
        distorted = np.clip(np.rint(grid(ideal[..., axis])), 0, 255).astype(np.uint8)
        corrected = remap_bilinear(distorted, straightened)
        if axis == 1:
            distorted, corrected = distorted.T, corrected.T
        n = distorted.shape[1]
        rows = np.arange(40, distorted.shape[0] - 40, 4)
        bend, off, bend_c, off_c = 0.0, 0.0, 0.0, 0.0
        for x0 in range(96, n - 64, 64):
            for img, is_corrected in ((distorted, False), (corrected, True)):
                c = _line_centres(img, x0, rows)
                resid = float(np.abs(c - np.polyval(np.polyfit(rows, c, 1), rows)).max())  # not straight
                place = float(np.abs(c - x0).max())  # not where the pinhole camera puts it
                if is_corrected:
                    bend_c, off_c = max(bend_c, resid), max(off_c, place)
                else:
                    bend, off = max(bend, resid), max(off, place)
        assert bend > 0.5 and off > 4.0, (bend, off)  # the lens bends and displaces the lines
        assert bend_c < 0.15 and off_c < 0.25, (bend_c, off_c)  # straight, and where the pinhole K puts them


def test_depth_remap_is_nearest_and_validity_preserving():
    rng = np.random.default_rng(0)
    depth = rng.choice(np.array([0.8, 1.3, 2.0, 4.5], np.float32), size=(H, W))
    depth[rng.random((H, W)) < 0.2] = np.nan
    m = undistortion_map(K_FR1, FR1, W, H)
    out = remap_nearest(depth, m)
    assert set(np.unique(out[np.isfinite(out)])) <= {np.float32(v) for v in (0.8, 1.3, 2.0, 4.5)}  # never blended
    assert np.isnan(out[np.isnan(m).any(-1)]).all()  # no source pixel: no depth
    ui, vi = np.rint(np.nan_to_num(m[..., 0])).astype(int), np.rint(np.nan_to_num(m[..., 1])).astype(int)
    ok = np.isfinite(m).all(-1)
    src = np.full((H, W), np.nan, np.float32)
    src[ok] = depth[vi[ok].clip(0, H - 1), ui[ok].clip(0, W - 1)]
    np.testing.assert_array_equal(out, src)  # an invalid source pixel stays invalid


def test_register_depth_z_buffer_and_occlusion_shadow():
    # depth camera (f 585) sees a wall 3 m away and a 1 m near square in front; the colour camera
    # (f 525) sits 5 cm to its right. Analytic answer: the square shifts left by f b / Z, and the wall
    # the depth camera could not see behind the square is a hole on the square's right side.
    Kd = np.array([[585.0, 0, 320], [0, 585.0, 240], [0, 0, 1]])
    Kc = np.array([[525.0, 0, 320], [0, 525.0, 240], [0, 0, 1]])
    depth = np.full((H, W), 3.0, np.float32)
    depth[200:281, 280:361] = 1.0
    color_T_depth = np.eye(4)
    color_T_depth[0, 3] = -0.05
    reg = register_depth(depth, Kd, color_T_depth, Kc, (W, H))
    u_right_fg = 525 * ((360 - 320) / 585 - 0.05) + 320  # 329.6
    u_wall = 525 * ((361 - 320) / 585 * 3 - 0.05) / 3 + 320  # 348.0: the first wall pixel right of it
    row = reg[240]
    assert (row[int(u_right_fg) - 20:int(u_right_fg)] == 1.0).all()  # the near square wins the z-buffer
    assert np.isnan(row[int(u_right_fg) + 2:int(u_wall) - 1]).all()  # occlusion shadow, never filled
    assert (row[int(u_wall) + 2:int(u_wall) + 40] == 3.0).all()
    # same camera, identity pose: the depth map comes back unchanged
    np.testing.assert_array_equal(register_depth(depth, Kd, np.eye(4), Kd, (W, H)), depth)


# ------------------------------------------------------------------------------------- TUM, real


@pytest.fixture(scope="module")
def tum_fr1(shared_data):
    p = shared_data / "tum" / "rgbd_dataset_freiburg1_xyz"
    if not p.is_dir():
        pytest.skip(f"real data not available: {p}")
    return p


def test_tum_fr1_undistorted_by_default(tum_fr1):
    seq, raw = read_sequence(tum_fr1), read_sequence(tum_fr1, undistort=False)
    assert seq.records[0].undistort == FR1 and raw.records[0].undistort is None
    assert any(n.startswith("undistorted: TUM fr1") for n in seq.notes)
    np.testing.assert_array_equal(seq.records[0].K_color, raw.records[0].K_color)  # K kept
    f, g = seq[100], raw[100]
    fd, gd = f.depth[np.isfinite(f.depth)], g.depth[np.isfinite(g.depth)]
    assert np.isin(fd, gd).all()  # depth re-sampled by nearest pixel, never blended
    cy, cx = int(round(K_FR1[1, 2])), int(round(K_FR1[0, 2]))
    assert np.array_equal(f.depth[cy, cx], g.depth[cy, cx], equal_nan=True)  # the centre stays
    # the corners, whose rays the distorted image does not hold, are empty
    assert np.isnan(f.depth[:4, :4]).all() and (f.image[:3, :3] == 0).all() and (g.image[:3, :3] > 0).any()
    # the reprojection check passes either way (measured 6.0 mm undistorted vs 6.3 mm raw: this
    # depth-to-depth check is little sensitive to radial distortion, so only "no worse" is asserted)
    a, b = check_poses(seq), check_poses(raw)
    assert a.ok and b.ok and a.medians_m["as_given"] < 0.01
    assert a.medians_m["as_given"] <= 1.05 * b.medians_m["as_given"]


def test_no_undistort_flag_reaches_the_reader(tum_fr1, capsys):
    infos = []
    for extra in ([], ["--no-undistort"]):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            assert main(["inspect", str(tum_fr1), "--json", *extra]) == 0
        infos.append(json.loads(capsys.readouterr().out))
    assert infos[0]["undistortion"] and "TUM fr1" in infos[0]["undistortion"][0] and infos[1]["undistortion"] is None


# --------------------------------------------------------------- two-camera Kinect (synthetic)


@pytest.fixture(scope="module")
def kinect_7scenes(tmp_path_factory):
    seq_dir = tmp_path_factory.mktemp("chess") / "seq-01"
    poses, depths = write_7scenes_two_camera(seq_dir, n=6)
    return seq_dir, poses, depths


def test_7scenes_colour_camera_and_registered_depth(kinect_7scenes):
    seq_dir, color_poses, exact = kinect_7scenes
    seq = read_sequence(seq_dir)
    np.testing.assert_allclose(seq.records[0].K_color, sevenscenes.COLOR_K)  # 525, not the depth camera's 585
    np.testing.assert_allclose(seq.poses(), np.stack(color_poses), atol=1e-9)  # the colour camera's poses
    raw = read_sequence(seq_dir, register_depth=False)
    errs_reg, errs_raw = [], []
    for i in range(len(seq)):
        reg = seq[i].depth
        assert reg.shape == exact[i].shape
        # what the reader gave before: the depth camera's image compared pixel by pixel with colour
        old = raw[i].depth
        ok = np.isfinite(reg) & np.isfinite(exact[i])
        assert ok.mean() > 0.7  # the depth camera's narrower view covers ~(525/585)^2 of the colour image
        errs_reg.append(np.abs(reg - exact[i])[ok])
        errs_raw.append(np.abs(old - exact[i])[np.isfinite(old) & np.isfinite(exact[i])])
    e_reg, e_raw = np.concatenate(errs_reg), np.concatenate(errs_raw)
    # registered depth agrees with the colour camera's exact depth to mm quantisation and
    # nearest-pixel splatting; the unregistered depth is off wherever the scene is not flat
    assert np.median(e_reg) < 0.002 and np.mean(e_reg < 0.01) > 0.97, (np.median(e_reg), np.mean(e_reg < 0.01))
    assert np.median(e_raw) > 10 * np.median(e_reg)
    # inspect --check, registered (colour camera) and not: both consistent across frames
    after, before = check_poses(seq), check_poses(raw)
    assert after.ok and after.medians_m["as_given"] < 0.003, after.medians_m
    assert before.medians_m["as_given"] is not None


def test_7scenes_with_camera_intrinsics_file_is_one_camera(kinect_7scenes, tmp_path):
    # 3DMatch / SUN3D ship camera-intrinsics.txt and registered depth: read as they are
    seq_dir, _, _ = kinect_7scenes
    copy = tmp_path / "seq-01"
    copy.mkdir()
    for p in seq_dir.iterdir():
        (copy / p.name).write_bytes(p.read_bytes())
    np.savetxt(copy / "camera-intrinsics.txt", sevenscenes.DEPTH_K)
    seq = read_sequence(copy)
    r = seq.records[0]
    assert r.depth_sensor is None and r.K_depth is None
    np.testing.assert_allclose(r.K_color, sevenscenes.DEPTH_K)
    np.testing.assert_allclose(r.world_T_cam, np.loadtxt(copy / "frame-000000.pose.txt"))


# ------------------------------------------------------------------- COLMAP, nerfstudio models


@pytest.mark.parametrize("model,params,coeffs", [
    ("SIMPLE_RADIAL", [500, 320, 240, 0.02], (0.02, 0, 0, 0)),
    ("RADIAL", [500, 320, 240, 0.02, -0.01], (0.02, -0.01, 0, 0)),
    ("OPENCV", [500, 505, 320, 240, 0.02, -0.01, 0.001, 0.002], (0.02, -0.01, 0.001, 0.002)),
    ("FULL_OPENCV", [500, 505, 320, 240, 0.02, -0.01, 0.001, 0.002, 0.003, 0.1, 0.01, 0.001],
     (0.02, -0.01, 0.001, 0.002, 0.003, 0.1, 0.01, 0.001)),
])
def test_colmap_models_to_opencv_coefficients(model, params, coeffs):
    from monoprior.io.readers.colmap import distortion_of

    d = distortion_of(model, [float(v) for v in params])
    assert d.model == f"COLMAP {model}" and d.coeffs == tuple(float(c) for c in coeffs)
    assert distortion_of(model, [float(v) for v in params[: len(params) - len(coeffs)]] + [0.0] * len(coeffs)) is None
    assert distortion_of("PINHOLE", [500.0, 500.0, 320.0, 240.0]) is None


def test_nerfstudio_opencv_distortion_removed_and_k4_refused(tmp_path):
    from test_readers_helpers import write_nerfstudio

    write_nerfstudio(tmp_path / "ns", n=3, with_depth=False)
    jp = tmp_path / "ns" / "transforms.json"
    meta = json.loads(jp.read_text())
    meta.update(k1=0.05, p2=0.001)
    jp.write_text(json.dumps(meta))
    seq = read_sequence(tmp_path / "ns")
    assert seq.records[0].undistort.coeffs == (0.05, 0.0, 0.0, 0.001, 0.0)  # k1 k2 p1 p2 k3
    assert seq[0].image.shape == (60, 80, 3) and any(n.startswith("undistorted: nerfstudio OPENCV") for n in seq.notes)
    assert read_sequence(tmp_path / "ns", undistort=False).records[0].undistort is None
    meta.update(k4=0.01)
    jp.write_text(json.dumps(meta))
    seq = read_sequence(tmp_path / "ns")
    assert seq.records[0].undistort is None and any("not applied" in n for n in seq.notes)


def test_manifest_distortion_and_depth_camera(kinect_7scenes, tmp_path):
    # bring-your-own two-camera data: the synthetic Kinect written as a manifest with color_T_depth
    seq_dir, color_poses, exact = kinect_7scenes
    frames = [{"color": str(seq_dir / f"frame-{i:06d}.color.png"), "depth": str(seq_dir / f"frame-{i:06d}.depth.png"),
               "world_T_cam": T.tolist()} for i, T in enumerate(color_poses[:2])]
    meta = {"format": "monoprior-manifest", "K": sevenscenes.COLOR_K.tolist(), "K_depth": sevenscenes.DEPTH_K.tolist(),
            "color_T_depth": sevenscenes.KINECT_COLOR_T_DEPTH.tolist(), "frames": frames}
    path = tmp_path / "monoprior.json"
    path.write_text(json.dumps(meta))
    seq = read_sequence(path, allow_outside=True)
    d = seq[1].depth
    ok = np.isfinite(d) & np.isfinite(exact[1])
    assert seq.records[1].K_depth is None and np.median(np.abs(d - exact[1])[ok]) < 0.002
    meta.update(distortion=list(FR1.coeffs))
    path.write_text(json.dumps(meta))
    seq = read_sequence(path, allow_outside=True)
    assert seq.records[0].undistort.coeffs == FR1.coeffs and any(n.startswith("undistorted: manifest") for n in seq.notes)
    for bad in ("barrel", [0.1, 0.2], [0.1, "x", 0, 0]):
        meta.update(distortion=bad)
        path.write_text(json.dumps(meta))
        with pytest.raises(InputError, match="distortion"):
            read_sequence(path, allow_outside=True)
