"""Phone RGB-D readers (Record3D, Stray Scanner) on small captures the tests write, and on the real
Record3D sample in ../shared/data/record3d_door.

The synthetic captures are rendered with ARKit's own camera model (x right, y up, z backwards: a
pixel's ray is ((u - cx) / fx, -(v - cy) / fy, -1)), independently of the readers' conversion, so a
reader that got the axes, the frame matching or the intrinsics wrong fails here.
"""

from __future__ import annotations

import json
import math
import sys
import zipfile

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from monoprior.geometry.poses import pose_from_tq_np
from monoprior.io.errors import FrameSkippedWarning, InputError
from monoprior.io.inspect import check_poses, pair_disagreement, summarize
from monoprior.io.readers import detect_format, read_sequence

EXR_REASON = "openexr not installed (pip install 'monoprior-fusion[phone]')"
AV_REASON = "PyAV not installed (pip install 'monoprior-fusion[phone]')"
LZFSE_REASON = "lzfse not installed (pip install 'monoprior-fusion[phone]')"

# a phone-scale box around the cameras: the wall they face 0.15-0.2 m away (Record3D's door is at 0.15-0.3 m)
BOX_MIN = np.array([-0.30, -0.28, -0.18])
BOX_MAX = np.array([0.32, 0.26, 0.22])


def arkit_T(euler_deg, t) -> np.ndarray:
    """ARKit camera-to-world (its camera axes) from xyz Euler angles and a translation."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", euler_deg, degrees=True).as_matrix()
    T[:3, 3] = t
    return T


def arkit_row(T: np.ndarray) -> list[float]:
    """``[qx, qy, qz, qw, tx, ty, tz]`` of an ARKit pose (Record3D's metadata order)."""
    return [float(v) for v in Rotation.from_matrix(T[:3, :3]).as_quat()] + [float(v) for v in T[:3, 3]]


def arkit_depth(T: np.ndarray, K: np.ndarray, w: int, h: int) -> np.ndarray:
    """Depth (distance along the viewing axis) of the box seen by an ARKit camera."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], -(v - K[1, 2]) / K[1, 1], -np.ones_like(u)], -1)
    d_w = d_cam @ T[:3, :3].T
    c = T[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d_w > 0, (BOX_MAX - c) / d_w, (BOX_MIN - c) / d_w)
    t = np.where(np.isfinite(t) & (t > 0), t, np.inf)
    return t.min(-1).astype(np.float32)  # |z| of d_cam is 1: the ray parameter is the depth


def arkit_pixel(T: np.ndarray, K: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Pixel of world point X in an ARKit camera (y up, looking down -z)."""
    P = np.linalg.inv(T) @ np.append(X, 1.0)
    return np.array([K[0, 2] + K[0, 0] * P[0] / -P[2], K[1, 2] - K[1, 1] * P[1] / -P[2]])


def opencv_pixel(rec, X: np.ndarray) -> np.ndarray:
    """Pixel of X through a reader's record (OpenCV axes, K_color)."""
    P = np.linalg.inv(rec.world_T_cam) @ np.append(X, 1.0)
    assert P[2] > 0, "the point must be in front of the OpenCV camera"
    return np.array([rec.K_color[0, 0] * P[0] / P[2] + rec.K_color[0, 2], rec.K_color[1, 1] * P[1] / P[2] + rec.K_color[1, 2]])


def half_pixel_scaled(K: np.ndarray, s: float) -> np.ndarray:
    """K of an image resized by s with integer pixel centres, written out: c' = (c + 0.5) s - 0.5."""
    return np.array([[K[0, 0] * s, 0, (K[0, 2] + 0.5) * s - 0.5], [0, K[1, 1] * s, (K[1, 2] + 0.5) * s - 0.5], [0, 0, 1]])


# point X and the poses: frames "4" and "8" see X at the same pixel (8 moved 6 cm along the ray
# through X), the others turn and move
X_WORLD = np.array([0.03, -0.04, -0.15])


def _poses(n_poses: int) -> dict[int, np.ndarray]:
    out = {}
    for k in range(n_poses):
        out[k] = arkit_T([4.0 * math.sin(k), 10.0 - 2.5 * k, 3.0 * k], [0.01 * k, -0.004 * k, 0.02 - 0.003 * k])
    A = arkit_T([3.0, -6.0, 12.0], [0.02, 0.01, 0.0])
    ray = X_WORLD - A[:3, 3]
    B = A.copy()
    B[:3, 3] += 0.06 * ray / np.linalg.norm(ray)
    out[4], out[8] = A, B
    return out


# ---------------------------------------------------------------------------------------------
# Record3D


R3D_W, R3D_H, R3D_DW, R3D_DH = 120, 160, 48, 64  # portrait, depth scale 0.4 as Record3D's 480x640 / 192x256
R3D_K = np.array([[118.0, 0.0, 61.3], [0.0, 121.0, 78.6], [0.0, 0.0, 1.0]])  # fx != fy, cx != cy: order shows
R3D_FRAMES = [0, 2, 4, 8, 10, 12]  # 6 missing, poses for 0..13 (odd ones never used)


def _col_major(K: np.ndarray) -> list[float]:
    return [float(v) for v in K.T.reshape(-1)]  # [fx, 0, 0, 0, fy, 0, cx, cy, 1]


def write_exr(path, depth: np.ndarray) -> None:
    OpenEXR = pytest.importorskip("OpenEXR", reason=EXR_REASON)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {"R": depth.astype(np.float16)}) as f:
        f.write(str(path))


def write_record3d(root, conf: dict | None = None, frames=R3D_FRAMES, n_poses: int = 14) -> dict[int, np.ndarray]:
    """An "EXR + JPG" export; returns the ARKit poses by frame number."""
    poses = _poses(n_poses)
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    Kd = half_pixel_scaled(R3D_K, R3D_DW / R3D_W)
    for n in frames:
        img = np.full((R3D_H, R3D_W, 3), 40 + 10 * n, np.uint8)
        Image.fromarray(img).save(root / "rgb" / f"{n}.jpg", quality=90)
        write_exr(root / "depth" / f"{n}.exr", arkit_depth(poses[n], Kd, R3D_DW, R3D_DH))
    if conf is not None:
        (root / "conf").mkdir()
        for n, c in conf.items():
            Image.fromarray(c.astype(np.uint8)).save(root / "conf" / f"{n}.png")
    meta = {"K": _col_major(R3D_K), "w": R3D_W, "h": R3D_H, "dw": R3D_DW, "dh": R3D_DH, "fps": 60,
            "frameTimestamps": [k / 60.0 for k in range(n_poses)], "cameraType": 1, "initPose": [0, 0, 0, 1, 0, 0, 0],
            "poses": [arkit_row(poses[k]) for k in range(n_poses)]}
    (root / "metadata.json").write_text(json.dumps(meta))
    return poses


def test_record3d_axes_frame_numbers_and_intrinsics(tmp_path):
    root = tmp_path / "capture"
    poses = write_record3d(root)
    assert detect_format(root) == "record3d"
    seq = read_sequence(root)
    # frames by the number in the file name (6 missing), natural order
    assert seq.frame_ids == ["0", "2", "4", "8", "10", "12"]
    for r in seq.records:
        n = int(r.frame_id)
        np.testing.assert_allclose(r.world_T_cam, poses[n] @ np.diag([1.0, -1, -1, 1]), atol=1e-9)
        assert r.timestamp == pytest.approx(n / 60.0)
    # column-major K read right; depth K scaled with integer pixel centres
    np.testing.assert_allclose(seq.records[0].K_color, R3D_K)
    np.testing.assert_allclose(seq.records[0].K_depth, [[47.2, 0, 24.22], [0, 48.4, 31.14], [0, 0, 1]], atol=1e-9)
    # the known point: same pixel as ARKit's own projection, and the same pixel in frames 4 and 8
    r4, r8 = seq.records[seq.index_of("4")], seq.records[seq.index_of("8")]
    assert not np.allclose(r4.world_T_cam, r8.world_T_cam)
    p4, p8 = opencv_pixel(r4, X_WORLD), opencv_pixel(r8, X_WORLD)
    np.testing.assert_allclose(p4, arkit_pixel(poses[4], R3D_K, X_WORLD), atol=1e-6)
    np.testing.assert_allclose(p4, p8, atol=1e-6)
    assert abs(p4[0] - R3D_K[0, 2]) > 5 and abs(p4[1] - R3D_K[1, 2]) > 5  # off-centre: a flipped axis shows
    for r in seq.records:
        np.testing.assert_allclose(opencv_pixel(r, X_WORLD), arkit_pixel(poses[int(r.frame_id)], R3D_K, X_WORLD), atol=1e-6)
    # depth: metres as rendered (float16), close depth kept, and it reprojects between frames as given
    f = seq[2]
    assert f.image.shape == (R3D_H, R3D_W, 3) and f.depth.shape == (R3D_DH, R3D_DW)
    truth = arkit_depth(poses[4], seq.records[2].K_depth, R3D_DW, R3D_DH)
    np.testing.assert_allclose(f.depth, truth, rtol=1e-3)
    assert np.nanmin(f.depth) < 0.2  # nothing clipped near the camera
    res = check_poses(seq, n_pairs=4)
    assert res.best == "as_given" and res.medians_m["as_given"] < 1e-3, res.medians_m
    assert res.medians_m["opengl"] > 5 * res.medians_m["as_given"] + 1e-3  # ARKit axes not converted: worse


def test_record3d_confidence_masks_low_depth(tmp_path):
    conf = np.full((R3D_DH, R3D_DW), 2, np.uint8)
    conf[:10] = 0
    conf[10:20] = 1
    root = tmp_path / "c"
    write_record3d(root, conf={n: conf for n in R3D_FRAMES})
    d2 = read_sequence(root)[0].depth
    assert np.isnan(d2[:20]).all() and np.isfinite(d2[20:]).all()
    d1 = read_sequence(root, min_confidence=1)[0].depth
    assert np.isnan(d1[:10]).all() and np.isfinite(d1[10:]).all()
    d0 = read_sequence(root, min_confidence=0)[0].depth
    assert np.isfinite(d0).all()
    with pytest.raises(InputError, match="min_confidence"):
        read_sequence(root, min_confidence=3)


def test_record3d_bad_input(tmp_path):
    root = tmp_path / "b"
    write_record3d(root)
    meta_path = root / "metadata.json"
    meta = json.loads(meta_path.read_text())
    # no poses: one-line error naming metadata.json
    meta_path.write_text(json.dumps({k: v for k, v in meta.items() if k != "poses"}))
    with pytest.raises(InputError, match=r"metadata\.json: has no 'poses'") as e:
        read_sequence(root)
    assert "\n" not in str(e.value)
    # a pose row of the wrong length
    bad = dict(meta, poses=[list(p) for p in meta["poses"]])
    bad["poses"][3] = bad["poses"][3][:6]
    meta_path.write_text(json.dumps(bad))
    with pytest.raises(InputError, match=r"metadata\.json: poses\[3\] has 6 values, expected 7"):
        read_sequence(root)
    # K written row-major: named as such
    meta_path.write_text(json.dumps(dict(meta, K=[float(v) for v in R3D_K.reshape(-1)])))
    with pytest.raises(InputError, match="looks row-major"):
        read_sequence(root)
    meta_path.write_text("{not json")
    with pytest.raises(InputError, match=r"metadata\.json: is not valid JSON"):
        read_sequence(root)
    # a missing depth file skips its frame with a warning; a pose number beyond the list too
    meta_path.write_text(json.dumps(dict(meta, poses=meta["poses"][:11])))
    (root / "depth" / "8.exr").unlink()
    with pytest.warns(FrameSkippedWarning, match="depth file missing"):
        seq = read_sequence(root)
    assert seq.frame_ids == ["0", "2", "4", "10"]
    assert ("12", "no pose for frame 12 in metadata.json (11 poses)") in seq.skipped
    # a corrupt EXR: one-line error naming it when the frame is loaded
    (root / "depth" / "2.exr").write_bytes(b"not an exr at all")
    with pytest.raises(InputError, match=r"2\.exr: cannot read EXR"):
        seq[seq.index_of("2")]


def test_record3d_needs_openexr_named(tmp_path, monkeypatch):
    root = tmp_path / "x"
    write_record3d(root)
    monkeypatch.setitem(sys.modules, "OpenEXR", None)  # import fails as if not installed
    with pytest.raises(InputError, match=r"\.exr: .*pip install openexr") as e:
        read_sequence(root)
    assert "\n" not in str(e.value)


def write_r3d(path, conf: np.ndarray | None = None) -> dict[int, np.ndarray]:
    """A ``.r3d`` archive: metadata, rgbd/N.jpg, rgbd/N.depth (lzfse float32), rgbd/N.conf (lzfse uint8)."""
    lzfse = pytest.importorskip("lzfse", reason=LZFSE_REASON)
    from io import BytesIO

    poses = _poses(14)
    Kd = half_pixel_scaled(R3D_K, R3D_DW / R3D_W)
    meta = {"K": _col_major(R3D_K), "w": R3D_W, "h": R3D_H, "dw": R3D_DW, "dh": R3D_DH, "fps": 60,
            "poses": [arkit_row(poses[k]) for k in range(14)]}
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("metadata", json.dumps(meta))
        for n in R3D_FRAMES:
            b = BytesIO()
            Image.fromarray(np.full((R3D_H, R3D_W, 3), 40 + 10 * n, np.uint8)).save(b, format="JPEG")
            z.writestr(f"rgbd/{n}.jpg", b.getvalue())
            z.writestr(f"rgbd/{n}.depth", lzfse.compress(arkit_depth(poses[n], Kd, R3D_DW, R3D_DH).astype("<f4").tobytes()))
            if conf is not None:
                z.writestr(f"rgbd/{n}.conf", lzfse.compress(conf.astype(np.uint8).tobytes()))
    return poses


def test_record3d_r3d_archive(tmp_path):
    conf = np.full((R3D_DH, R3D_DW), 2, np.uint8)
    conf[:, :5] = 1
    path = tmp_path / "scan.r3d"
    poses = write_r3d(path, conf)
    assert detect_format(path) == "record3d"
    seq = read_sequence(path)
    assert seq.frame_ids == [str(n) for n in R3D_FRAMES]
    np.testing.assert_allclose(seq.records[0].K_color, R3D_K)
    np.testing.assert_allclose(seq.records[0].K_depth, half_pixel_scaled(R3D_K, 0.4), atol=1e-9)
    for r in seq.records:
        np.testing.assert_allclose(opencv_pixel(r, X_WORLD), arkit_pixel(poses[int(r.frame_id)], R3D_K, X_WORLD), atol=1e-6)
    f = seq[seq.index_of("10")]
    assert f.image.shape == (R3D_H, R3D_W, 3) and abs(int(f.image.mean()) - 140) <= 2
    truth = arkit_depth(poses[10], seq.records[0].K_depth, R3D_DW, R3D_DH)
    assert np.isnan(f.depth[:, :5]).all()
    np.testing.assert_allclose(f.depth[:, 5:], truth[:, 5:], rtol=1e-6)  # float32: exact
    assert np.isfinite(read_sequence(path, min_confidence=1)[0].depth).all()
    res = check_poses(seq, n_pairs=4)
    assert res.best == "as_given" and res.medians_m["as_given"] < 1e-4, res.medians_m
    # a damaged depth member: one-line error naming the archive and the member
    bad = tmp_path / "bad.r3d"
    with zipfile.ZipFile(path) as zi, zipfile.ZipFile(bad, "w") as zo:
        for name in zi.namelist():
            zo.writestr(name, b"garbage" if name == "rgbd/2.depth" else zi.read(name))
    seq = read_sequence(bad)
    with pytest.raises(InputError, match=r"bad\.r3d:rgbd/2\.depth: ") as e:
        seq[seq.index_of("2")]
    assert "\n" not in str(e.value)
    # a frame without its depth member is skipped with a warning
    with zipfile.ZipFile(path) as zi, zipfile.ZipFile(bad, "w") as zo:
        for name in zi.namelist():
            if name != "rgbd/4.depth":
                zo.writestr(name, zi.read(name))
    with pytest.warns(FrameSkippedWarning, match="depth member missing"):
        assert "4" not in read_sequence(bad).frame_ids


def test_r3d_depth_through_pyliblzfse_or_a_one_line_error(tmp_path, monkeypatch):
    """The public .r3d loaders use pyliblzfse (``import liblzfse``): without ``lzfse`` it reads the same
    depth through it; with neither, one line names both packages and the member that needs them."""
    import types

    lzfse = pytest.importorskip("lzfse", reason=LZFSE_REASON)
    path = tmp_path / "scan.r3d"
    write_r3d(path)
    want = read_sequence(path)[0].depth
    stand_in = types.ModuleType("liblzfse")
    stand_in.decompress = lzfse.decompress
    monkeypatch.setitem(sys.modules, "lzfse", None)  # import fails as if not installed
    monkeypatch.setitem(sys.modules, "liblzfse", stand_in)
    np.testing.assert_array_equal(read_sequence(path)[0].depth, want)
    monkeypatch.setitem(sys.modules, "liblzfse", None)
    with pytest.raises(InputError, match=r"scan\.r3d:rgbd/\d+\.depth: .*'lzfse' or 'pyliblzfse'.*pip install lzfse") as e:
        read_sequence(path)[0]
    assert "\n" not in str(e.value)


# ---------------------------------------------------------------------------------------------
# Stray Scanner


SW, SH, SDW, SDH = 128, 96, 64, 48  # landscape, depth at half the video's size (1920x1440 -> 256x192 in the app)
S_K = np.array([[100.0, 0.0, 63.2], [0.0, 103.0, 47.9], [0.0, 0.0, 1.0]])
S_FRAMES = [0, 1, 2, 4, 5, 8]  # odometry rows; the video holds 9 frames (3, 6 and 7 have no row)


def code_image(i: int) -> np.ndarray:
    """A frame whose top row of 16x16 blocks spells i in binary (survives lossy video coding)."""
    img = np.full((SH, SW, 3), 128, np.uint8)
    for b in range(8):
        img[:16, 16 * b : 16 * (b + 1)] = 255 if (i >> b) & 1 else 0
    return img


def read_code(img: np.ndarray) -> int:
    return sum(1 << b for b in range(8) if img[2:14, 16 * b + 2 : 16 * b + 14].mean() > 128)


def write_mp4(path, n: int) -> None:
    av = pytest.importorskip("av", reason=AV_REASON)
    out = av.open(str(path), "w")
    s = out.add_stream("libx264" if "libx264" in av.codecs_available else "mpeg4", rate=30)
    s.width, s.height, s.pix_fmt = SW, SH, "yuv420p"
    s.codec_context.gop_size = 3  # several key frames: seeking is exercised
    for i in range(n):
        for p in s.encode(av.VideoFrame.from_ndarray(code_image(i), format="rgb24")):
            out.mux(p)
    for p in s.encode():
        out.mux(p)
    out.close()


def write_stray(root, row_K: dict | None = None, conf: np.ndarray | None = None, camera_matrix: bool = True,
                frames=S_FRAMES, n_video: int = 9, raw_arkit: bool = False) -> dict[int, np.ndarray]:
    """A Stray Scanner folder with the ARKit poses of ``_poses`` (returned), written as the app writes
    them (the rotation times a half turn about x: OpenCV camera axes), or as ARKit's own axes with
    ``raw_arkit``; ``row_K``: {frame: K} written as fx, fy, cx, cy columns. Depth is rendered with the
    intrinsics the reader should use (row K, else camera_matrix.csv)."""
    poses = _poses(n_video)
    root.mkdir(parents=True)
    write_mp4(root / "rgb.mp4", n_video)
    (root / "depth").mkdir()
    (root / "confidence").mkdir()
    head = "timestamp, frame, x, y, z, qx, qy, qz, qw" + (", fx, fy, cx, cy" if row_K else "")
    lines = [head]
    for n in frames:
        T = poses[n]
        q = Rotation.from_matrix(T[:3, :3] if raw_arkit else T[:3, :3] @ np.diag([1.0, -1, -1])).as_quat()
        vals = [n / 30.0, n, *T[:3, 3], *q] + (list(row_K[n][[0, 1, 0, 1], [0, 1, 2, 2]]) if row_K else [])
        lines.append(", ".join(f"{v:.17g}" if not isinstance(v, int) else str(v) for v in vals))
        K = row_K[n] if row_K else S_K
        z = arkit_depth(T, half_pixel_scaled(K, SDW / SW), SDW, SDH)
        Image.fromarray(np.round(z * 1000).astype(np.uint16)).save(root / "depth" / f"{n:06d}.png")
        c = np.full((SDH, SDW), 2, np.uint8) if conf is None else conf
        Image.fromarray(c).save(root / "confidence" / f"{n:06d}.png")
    (root / "odometry.csv").write_text("\n".join(lines) + "\n")
    if camera_matrix:
        (root / "camera_matrix.csv").write_text("\n".join(",".join(f"{v:.10g}" for v in row) for row in S_K) + "\n")
    return poses


@pytest.mark.parametrize("raw_arkit", [False, True])
def test_stray_axes_read_as_the_app_writes_them_checked_by_the_depth(tmp_path, raw_arkit):
    """The app writes OpenCV camera axes (ARKit's rotation times a half turn about x); a capture in
    ARKit's own axes is told apart by its depth: either way the same OpenCV poses come back."""
    from monoprior.io.readers.stray import AXES_ARKIT, AXES_OPENCV

    root = tmp_path / "stray"
    poses = write_stray(root, raw_arkit=raw_arkit)
    seq = read_sequence(root)
    for r in seq.records:
        np.testing.assert_allclose(r.world_T_cam, poses[int(r.frame_id)] @ np.diag([1.0, -1, -1, 1]), atol=1e-9)
    note = next(n for n in seq.notes if n.startswith("camera axes: "))
    assert note.startswith(f"camera axes: {AXES_ARKIT if raw_arkit else AXES_OPENCV} (") and "neither" not in note, note


def test_stray_npy_depth_of_earlier_app_versions(tmp_path):
    """Earlier app versions wrote depth/NNNNNN.npy (uint16 millimetres, as its NPYArrayWrapper): read
    as the PNGs are, with the same size, units and poses."""
    root = tmp_path / "stray"
    write_stray(root)
    png = read_sequence(root)
    png_depth = png[1].depth
    for f in sorted((root / "depth").glob("*.png")):
        np.save(f.with_suffix(".npy"), np.asarray(Image.open(f), dtype=np.uint16))
        f.unlink()
    seq = read_sequence(root)
    assert seq.frame_ids == png.frame_ids and seq.records[0].depth_path.suffix == ".npy"
    assert seq.records[0].depth_size == png.records[0].depth_size
    np.testing.assert_allclose(seq.records[0].K_depth, png.records[0].K_depth)
    np.testing.assert_allclose(seq.poses(), png.poses())
    np.testing.assert_array_equal(seq[1].depth, png_depth)
    assert "millimetres" in summarize(seq)["depth_units"]


def test_stray_axes_frame_numbers_and_video(tmp_path):
    root = tmp_path / "stray"
    poses = write_stray(root)
    assert detect_format(root) == "stray"
    seq = read_sequence(root)
    assert seq.frame_ids == [f"{n:06d}" for n in S_FRAMES]
    r = seq.records[0]
    np.testing.assert_allclose(r.K_color, S_K)
    np.testing.assert_allclose(r.K_depth, half_pixel_scaled(S_K, 0.5), atol=1e-12)
    for r in seq.records:
        n = int(r.frame_id)
        np.testing.assert_allclose(r.world_T_cam, poses[n] @ np.diag([1.0, -1, -1, 1]), atol=1e-9)
        np.testing.assert_allclose(opencv_pixel(r, X_WORLD), arkit_pixel(poses[n], S_K, X_WORLD), atol=1e-6)
        assert r.timestamp == pytest.approx(n / 30.0)
    # frames 4 and 8 see X at the same pixel
    np.testing.assert_allclose(opencv_pixel(seq.records[3], X_WORLD), opencv_pixel(seq.records[5], X_WORLD), atol=1e-6)
    # video frames matched by the frame number, in any access order (seeks back and forth)
    for i in [5, 0, 3, 4, 1, 2, 5, 0]:
        f = seq[i]
        assert f.image.shape == (SH, SW, 3)
        assert read_code(f.image) == S_FRAMES[i], (i, read_code(f.image))
    # depth in mm, confidence all high: it reprojects as given; unconverted ARKit axes do worse
    res = check_poses(seq, n_pairs=4)
    assert res.best == "as_given" and res.medians_m["as_given"] < 2e-3, res.medians_m
    assert np.nanmin(seq[2].depth) < 0.2  # close depth kept


def test_stray_intrinsics_columns_take_precedence(tmp_path):
    row_K = {n: np.array([[96.0 + n, 0, 64.1], [0, 97.0 + n, 48.2], [0, 0, 1]]) for n in S_FRAMES}
    root = tmp_path / "s"
    poses = write_stray(root, row_K=row_K)  # camera_matrix.csv (S_K) is there too
    seq = read_sequence(root)
    for r in seq.records:
        n = int(r.frame_id)
        np.testing.assert_allclose(r.K_color, row_K[n])
        np.testing.assert_allclose(r.K_depth, half_pixel_scaled(row_K[n], 0.5), atol=1e-12)
        np.testing.assert_allclose(opencv_pixel(r, X_WORLD), arkit_pixel(poses[n], row_K[n], X_WORLD), atol=1e-6)
    res = check_poses(seq, n_pairs=4)
    assert res.best == "as_given" and res.medians_m["as_given"] < 2e-3
    # explicit K beats both
    seq = read_sequence(root, fx=90.0, fy=91.0, cx=63.5, cy=47.5)
    np.testing.assert_allclose(seq.records[0].K_color, [[90, 0, 63.5], [0, 91, 47.5], [0, 0, 1]])
    # without camera_matrix.csv the columns alone suffice; without both it is an error
    (root / "camera_matrix.csv").unlink()
    assert len(read_sequence(root)) == len(S_FRAMES)
    root2 = tmp_path / "s2"
    write_stray(root2, camera_matrix=False)
    with pytest.raises(InputError, match=r"camera_matrix\.csv: file not found"):
        read_sequence(root2)


def test_stray_confidence_masking(tmp_path):
    conf = np.full((SDH, SDW), 2, np.uint8)
    conf[:, :8] = 0
    conf[:, 8:16] = 1
    root = tmp_path / "c"
    write_stray(root, conf=conf)
    d = read_sequence(root)[1].depth
    assert np.isnan(d[:, :16]).all() and np.isfinite(d[:, 16:]).all()
    d = read_sequence(root, min_confidence=1)[1].depth
    assert np.isnan(d[:, :8]).all() and np.isfinite(d[:, 8:]).all()
    assert np.isfinite(read_sequence(root, min_confidence=0)[1].depth).all()


def test_stray_bad_input(tmp_path):
    root = tmp_path / "b"
    write_stray(root)
    odo = root / "odometry.csv"
    text = odo.read_text()
    odo.write_text(text.replace(", qw", ", qq"))
    with pytest.raises(InputError, match=r"odometry\.csv: header has no column\(s\) qw"):
        read_sequence(root, format="stray")
    lines = text.splitlines()
    lines[2] = lines[2].rsplit(",", 1)[0]
    odo.write_text("\n".join(lines))
    with pytest.raises(InputError, match=r"odometry\.csv: line 3 has 8 fields, the header 9"):
        read_sequence(root)
    odo.write_text(text)
    (root / "depth" / "000004.png").unlink()
    with pytest.warns(FrameSkippedWarning, match="depth file missing"):
        seq = read_sequence(root)
    assert "000004" not in seq.frame_ids and len(seq) == len(S_FRAMES) - 1


def test_stray_needs_av_named(tmp_path, monkeypatch):
    root = tmp_path / "x"
    write_stray(root)
    monkeypatch.setitem(sys.modules, "av", None)
    with pytest.raises(InputError, match=r"rgb\.mp4: .*pip install av") as e:
        read_sequence(root)
    assert "\n" not in str(e.value)


# ---------------------------------------------------------------------------------------------
# the real Record3D sample


@pytest.mark.realdata
def test_record3d_real_door(shared_data):
    pytest.importorskip("OpenEXR", reason=EXR_REASON)
    root = shared_data / "record3d_door"
    if not root.exists():
        pytest.skip(f"real data not available: {root}")
    assert detect_format(root) == "record3d"
    seq = read_sequence(root)
    assert len(seq) == 169 and not seq.skipped
    ids = set(seq.frame_ids)
    assert {"0", "2", "120", "344"} <= ids and not ids & {"1", "60", "234", "262", "302"}
    meta = json.loads((root / "metadata.json").read_text())
    K = seq.records[0].K_color
    fx, _, _, _, fy, _, cx, cy, _ = meta["K"]
    np.testing.assert_allclose(K, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    assert 400 < K[0, 0] < 550 and abs(K[0, 2] - 239.5) < 10 and abs(K[1, 2] - 319.5) < 10  # 480x640 portrait
    np.testing.assert_allclose(seq.records[0].K_depth, half_pixel_scaled(K, 0.4), atol=1e-9)
    # frame 120 has poses[120] (by number, not position), ARKit axes converted
    q = meta["poses"][120]
    T = pose_from_tq_np(q[4:], q[:4]) @ np.diag([1.0, -1, -1, 1])
    np.testing.assert_allclose(seq.records[seq.index_of("120")].world_T_cam, T, atol=1e-12)
    # GT reprojection: a frame's sensor depth agrees with a frame a few apart to < 2 cm median
    for a, b in [("100", "110"), ("200", "212"), ("300", "310")]:
        fi, fj = seq[seq.index_of(a)], seq[seq.index_of(b)]
        d, overlap = pair_disagreement(fi.depth, fi.depth_K, fi.world_T_cam, fj.depth, fj.depth_K, fj.world_T_cam, step=2)
        assert overlap > 0.5 and np.median(d) < 0.02, (a, b, np.median(d), overlap)
    assert np.nanmin(fi.depth) < 0.2 and np.nanmedian(fi.depth) < 0.5  # close depth, not clipped
    res = check_poses(seq)
    assert res.ok and res.best == "as_given" and res.medians_m["as_given"] < 0.02, res.verdict
