"""Bad input: one-line InputError naming the file and the fault (CLI exit 2, no traceback);
per-frame faults skip the frame with FrameSkippedWarning and a count."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings

import numpy as np
import pytest
from PIL import Image

from monoprior.cli.main import main
from monoprior.io.errors import FrameSkippedWarning, InputError
from monoprior.io.readers import read_sequence
from test_readers_helpers import K, write_dvmvs, write_manifest


def _cli(capsys, *argv) -> tuple[int, str]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc = main(["inspect", *map(str, argv)])
    err = capsys.readouterr().err
    return rc, err


def _one_line(e: InputError, *needles):
    msg = str(e)
    assert "\n" not in msg
    for n in needles:
        assert str(n) in msg, (n, msg)


@pytest.fixture
def dvmvs(tmp_path):
    root = tmp_path / "seq"
    write_dvmvs(root, n=5)
    return root


def _set_pose(root, k, T):
    lines = (root / "poses.txt").read_text().splitlines()
    lines[k] = " ".join(f"{v:.9g}" for v in np.asarray(T).reshape(-1))
    (root / "poses.txt").write_text("\n".join(lines) + "\n")


def test_missing_path_cli_exit_2(tmp_path, capsys):
    rc, err = _cli(capsys, tmp_path / "nope")
    assert rc == 2 and err.count("\n") == 1 and err.startswith("error: ") and "nope: file or folder not found" in err


def test_cli_subprocess_no_traceback(tmp_path):
    (tmp_path / "seq").mkdir()
    p = subprocess.run([sys.executable, "-m", "monoprior", "inspect", str(tmp_path / "seq")], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.strip().startswith("error: ") and "cannot tell the sequence layout" in p.stderr and len(p.stderr.strip().splitlines()) == 1


def test_a_folder_above_sequences_names_them(tmp_path, capsys):
    """Pointed one or two levels above a sequence, the error names the folders below that read (nearest first), and
    nothing else is listed: the empty folder beside them and a plain folder stay out."""
    write_dvmvs(tmp_path / "captures" / "b_desk", n=3)
    write_dvmvs(tmp_path / "captures" / "a_office" / "seq", n=3)
    (tmp_path / "captures" / "empty").mkdir()
    rc, err = _cli(capsys, tmp_path / "captures")
    assert rc == 2 and err.count("\n") == 1
    assert "below it: b_desk (dvmvs), a_office/seq (dvmvs); pass that folder" in err and "empty" not in err
    rc, err = _cli(capsys, tmp_path / "captures" / "empty")
    assert rc == 2 and "cannot tell the sequence layout" in err and "below it" not in err


def test_missing_required_file(dvmvs):
    (dvmvs / "K.txt").unlink()
    with pytest.raises(InputError) as e:
        read_sequence(dvmvs)
    _one_line(e.value, "K.txt", "no intrinsics found")


def test_missing_frame_file_skips_frame(dvmvs):
    (dvmvs / "images" / "000002.png").unlink()
    (dvmvs / "poses.txt").write_text("\n".join((dvmvs / "poses.txt").read_text().splitlines()[:4]) + "\n")
    (dvmvs / "depth" / "000001.png").unlink()
    with pytest.warns(FrameSkippedWarning, match="depth file missing"):
        seq = read_sequence(dvmvs)
    assert seq.frame_ids == ["000000", "000003", "000004"] and seq.skipped == [("000001", "depth file missing")]


def test_unreadable_image_is_one_line_error_and_skipped_when_iterating(dvmvs):
    (dvmvs / "images" / "000003.png").write_bytes(b"\x89PNG\r\n\x1a\n not really a png")
    seq = read_sequence(dvmvs)
    with pytest.raises(InputError) as e:
        seq[3]
    _one_line(e.value, "000003.png", "cannot")
    with pytest.warns(FrameSkippedWarning, match="skipping frame 000003"):
        ids = [f.frame_id for f in seq.iter_frames()]
    assert ids == ["000000", "000001", "000002", "000004"] and len(seq.skipped) == 1


def test_unreadable_text_files(dvmvs, tmp_path):
    (dvmvs / "K.txt").write_text("64 0 39.5\n0 62 oops\n0 0 1\n")
    with pytest.raises(InputError) as e:
        read_sequence(dvmvs)
    _one_line(e.value, "K.txt", "line 2 is not numeric")
    (dvmvs / "K.txt").write_text("64 0 39.5 0 62 29.5 0 0\n")  # K of the wrong size
    with pytest.raises(InputError, match="8 numbers, expected a 3x3 or 4x4"):
        read_sequence(dvmvs)
    np.savetxt(dvmvs / "K.txt", K)
    lines = (dvmvs / "poses.txt").read_text().splitlines()
    lines[2] = " ".join(lines[2].split()[:15])
    (dvmvs / "poses.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match="pose 3 has 15 values"):
        read_sequence(dvmvs)
    path, _ = write_manifest(tmp_path / "m", n=2)
    path.write_text(path.read_text()[:-10])
    with pytest.raises(InputError, match="invalid JSON"):
        read_sequence(path)


@pytest.mark.parametrize("fault,needle", [
    ("scaled", "not orthonormal"),
    ("reflection", "det"),
    ("nan", "inf or NaN"),
    ("bottom", "bottom row"),
])
def test_non_rigid_pose_skips_frame(dvmvs, fault, needle):
    T = np.loadtxt(dvmvs / "poses.txt")[1].reshape(4, 4)
    if fault == "scaled":
        T[:3, :3] *= 1.1
    elif fault == "reflection":
        T[:3, 0] *= -1
    elif fault == "nan":
        T[0, 3] = np.nan
    else:
        T[3, 0] = 0.5
    _set_pose(dvmvs, 1, T)
    with pytest.warns(FrameSkippedWarning, match=needle):
        seq = read_sequence(dvmvs)
    assert "000001" not in seq.frame_ids and len(seq) == 4
    assert len(seq.skipped) == 1 and needle in seq.skipped[0][1]
    with pytest.raises(InputError) as e:
        read_sequence(dvmvs, strict=True)
    _one_line(e.value, "frame 000001", needle)


def test_all_poses_bad_is_empty_sequence_error(dvmvs, capsys):
    (dvmvs / "poses.txt").write_text("\n".join(" ".join(["nan"] * 16) for _ in range(5)) + "\n")
    with pytest.warns(FrameSkippedWarning), pytest.raises(InputError) as e:
        read_sequence(dvmvs)
    _one_line(e.value, str(dvmvs), "no usable frames", "inf or NaN")
    rc, err = _cli(capsys, dvmvs)
    assert rc == 2 and "no usable frames" in err


def test_empty_sequences(tmp_path):
    (tmp_path / "d" / "images").mkdir(parents=True)
    (tmp_path / "d" / "poses.txt").write_text("")
    with pytest.raises(InputError, match="no .png/.jpg images"):
        read_sequence(tmp_path / "d")
    path, _ = write_manifest(tmp_path / "m", n=1)
    meta = json.loads(path.read_text())
    meta["frames"] = []
    path.write_text(json.dumps(meta))
    with pytest.raises(InputError, match="no usable frames"):
        read_sequence(path)


@pytest.mark.parametrize("K_bad,needle", [
    ([[64, 0, 300.0], [0, 62, 29.5], [0, 0, 1]], "principal point (300, 29.5) lies outside the 80x60 image"),
    ([[0.5, 0, 39.5], [0, 0.5, 29.5], [0, 0, 1]], "focal length fx=0.5 is implausible"),
    ([[1e7, 0, 39.5], [0, 1e7, 29.5], [0, 0, 1]], "focal length fx=1e+07 is implausible"),
    ([[-64, 0, 39.5], [0, 62, 29.5], [0, 0, 1]], "focal lengths must be positive"),
    ([[64, 0], [0, 62]], "shape (2, 2), expected 3x3"),
    ([[64, 0, 39.5], [0, 62, 29.5], [0, 1, 1]], "last row [0, 0, 1]"),
])
def test_intrinsics_that_cannot_belong_to_the_image(tmp_path, capsys, K_bad, needle):
    path, _ = write_manifest(tmp_path / "m", n=2)
    meta = json.loads(path.read_text())
    meta["K"] = K_bad
    path.write_text(json.dumps(meta))
    with pytest.raises(InputError) as e:
        read_sequence(path)
    _one_line(e.value, needle)
    rc, err = _cli(capsys, path)
    assert rc == 2 and needle in err and err.count("\n") == 1


def test_explicit_intrinsics_option_checked_too(dvmvs):
    with pytest.raises(InputError, match="principal point"):
        read_sequence(dvmvs, fx=500.0, fy=500.0, cx=320.0, cy=240.0)  # a 640x480 K for 80x60 images
    with pytest.raises(InputError, match="fx, fy, cx and cy must be given together"):
        read_sequence(dvmvs, fx=500.0)


def test_depth_in_wrong_units_names_the_factor(tmp_path, capsys):
    path, _ = write_manifest(tmp_path / "m", n=3)  # depth PNGs hold metres x 4000
    meta = json.loads(path.read_text())
    meta["depth_scale"] = 1.0  # raw values read as metres: thousands of metres
    path.write_text(json.dumps(meta))
    with pytest.raises(InputError) as e:
        read_sequence(path)
    _one_line(e.value, ".png", "median depth", "implausible", "try depth_scale=")
    import re

    suggested = float(re.search(r"try depth_scale=([0-9.e+]+)$", str(e.value)).group(1))
    assert 2000 <= suggested <= 8000  # a common unit factor near the true 4000 ...
    assert len(read_sequence(path, depth_scale=suggested)) == 3  # ... and the suggestion reads
    rc, err = _cli(capsys, path)
    assert rc == 2 and "depth scale looks wrong" in err
    # too small: raw / 4e6 gives millimetre-sized depth
    with pytest.raises(InputError, match=r"factor of about 0\.001 \(metres read as millimetres\?\)"):
        read_sequence(path, depth_scale=4e6)
    # millimetres read as metres, the classic: factor 1000 named
    meta["depth_scale"] = 4.0
    path.write_text(json.dumps(meta))
    with pytest.raises(InputError, match=r"factor of about 1000 \(millimetres read as metres\?\); raw/4 was used, try depth_scale=4000$"):
        read_sequence(path)
    assert len(read_sequence(path, depth_scale=4000.0)) == 3  # the suggested fix works
    assert len(read_sequence(path, check_depth_scale=False)) == 3


def test_bad_options_and_formats(dvmvs):
    with pytest.raises(InputError, match="unknown reader option"):
        read_sequence(dvmvs, strde=2)
    with pytest.raises(InputError, match="unknown format 'kitti'"):
        read_sequence(dvmvs, format="kitti")
    with pytest.raises(InputError, match="stride must be >= 1"):
        read_sequence(dvmvs, stride=0)
    with pytest.raises(InputError, match="depth_scale must be a positive number"):
        read_sequence(dvmvs, depth_scale=-1.0)
    with pytest.raises(InputError):  # wrong layout forced: no rgb.txt
        read_sequence(dvmvs, format="tum", camera="fr1")


def test_depth_8bit_is_refused(dvmvs):
    Image.fromarray(np.full((60, 80), 7, np.uint8)).save(dvmvs / "depth" / "000002.png")
    with pytest.raises(InputError, match="8-bit"):
        read_sequence(dvmvs)  # the middle frame is read for the scale check


def test_per_frame_intrinsics_each_checked(tmp_path):
    path, _ = write_manifest(tmp_path / "m", n=3)
    meta = json.loads(path.read_text())
    meta["frames"][2]["K"] = [[64, 0, 39.5], [0, 62, 95.0], [0, 0, 1]]  # only the last frame's K is wrong
    path.write_text(json.dumps(meta))
    with pytest.raises(InputError) as e:
        read_sequence(path)
    _one_line(e.value, "0002.color.png", "principal point (39.5, 95)")
