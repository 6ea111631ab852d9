"""``monoprior inspect``: report contents, --json, and --check on real and doctored sequences."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from monoprior.cli.main import main
from monoprior.geometry.poses import GL_TO_CV_44
from monoprior.io.inspect import check_poses, choose_pairs
from monoprior.io.readers import read_sequence
from test_readers_helpers import K, trajectory, write_colmap, write_manifest


def _json(capsys, *argv):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc = main(["inspect", *map(str, argv), "--json"])
    out = capsys.readouterr().out
    assert rc == 0
    lines = [l for l in out.splitlines() if l.strip()]
    assert len(lines) == 1  # ONE JSON object
    return json.loads(lines[0])


def test_icl_check_under_5mm(icl_dir, capsys):
    info = _json(capsys, icl_dir, "--check")
    assert info["format"] == "icl" and info["frames"] == 880 and info["skipped"] == 1
    assert (info["width"], info["height"]) == (640, 480)
    np.testing.assert_allclose(info["K"], [[481.2, 0, 319.5], [0, 480.0, 239.5], [0, 0, 1]])
    assert info["depth_units"].startswith("raw / 5000") and info["depth_valid_fraction"] > 0.9
    assert 5.0 < info["trajectory_length_m"] < 20.0 and len(info["trajectory_extent_m"]) == 3
    assert info["reprojection_median_m"] < 0.005
    assert info["reprojection_median_inverted_m"] > 10 * info["reprojection_median_m"]
    assert info["check_ok"] and info["check"]["best"] == "as_given"


def _inverted_icl_copy(icl_dir, dst):
    """ICL-NUIM with every freiburg pose replaced by its inverse (images symlinked)."""
    from scipy.spatial.transform import Rotation

    from monoprior.geometry.poses import pose_from_tq_np

    dst.mkdir()
    for sub in ("rgb", "depth"):
        (dst / sub).symlink_to(icl_dir / sub)
    (dst / "associations.txt").write_text((icl_dir / "associations.txt").read_text())
    out = []
    for line in (icl_dir / "livingRoom2.gt.freiburg").read_text().splitlines():
        v = [float(x) for x in line.split()]
        Ti = np.linalg.inv(pose_from_tq_np(v[1:4], v[4:8]))
        q = Rotation.from_matrix(Ti[:3, :3]).as_quat()
        out.append(" ".join(f"{x:.9g}" for x in [v[0], *Ti[:3, 3], *q]))
    (dst / "livingRoom2.gt.freiburg").write_text("\n".join(out) + "\n")


def test_icl_inverted_copy_is_flagged(icl_dir, tmp_path, capsys):
    _inverted_icl_copy(icl_dir, tmp_path / "inv")
    info = _json(capsys, tmp_path / "inv", "--check")
    assert info["check"]["best"] == "inverted" and not info["check_ok"]
    assert "INVERTED" in info["check_verdict"]
    assert info["reprojection_median_inverted_m"] < 0.005 < 0.02 < info["reprojection_median_m"]
    # the text report says so plainly, too
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["inspect", str(tmp_path / "inv"), "--check", "--pairs", "4"]) == 0
    report = capsys.readouterr().out
    assert "verdict" in report and "INVERTED" in report and "cam_T_world" in report


def test_check_flags_opengl_axes(tmp_path):
    path, poses = write_manifest(tmp_path / "m", n=10)
    meta = json.loads(path.read_text())
    for f, T in zip(meta["frames"], poses):
        f["world_T_cam"] = (T @ GL_TO_CV_44).tolist()  # OpenGL poses declared as OpenCV
    path.write_text(json.dumps(meta))
    res = check_poses(read_sequence(path))
    assert res.best == "opengl" and not res.ok and "OpenGL" in res.verdict


def test_check_flags_negated_translations(tmp_path):
    """Rotations right, translations negated: the relative translations between frames flip sign (a
    camera read with one axis mirrored does this), which no axis flip of each pose undoes."""
    path, poses = write_manifest(tmp_path / "m", n=10)
    meta = json.loads(path.read_text())
    for f, T in zip(meta["frames"], poses):
        T = np.array(T)
        T[:3, 3] *= -1
        f["world_T_cam"] = T.tolist()
    path.write_text(json.dumps(meta))
    res = check_poses(read_sequence(path))
    assert res.best == "negated_translation" and not res.ok and "NEGATED" in res.verdict
    assert res.medians_m["negated_translation"] < 1e-3 < res.medians_m["as_given"]


def test_check_flags_mis_scaled_poses(tmp_path):
    path, _ = write_manifest(tmp_path / "m", n=10)
    res = check_poses(read_sequence(path, scale=3.0))  # translations 3x too long for the depth
    assert not res.ok and "MIS-SCALED" in res.verdict
    assert res.best_scale == pytest.approx(1 / 3.0, rel=0.15)
    assert res.median_at_best_scale_m < 0.2 * res.medians_m["as_given"]


def test_check_passes_on_correct_fixture_and_pairs_have_baseline(tmp_path):
    path, poses = write_manifest(tmp_path / "m", n=10)
    res = check_poses(read_sequence(path))
    assert res.ok and res.best == "as_given" and res.medians_m["as_given"] < 1e-3
    assert all(j > i for i, j in res.pairs) and len(res.pairs) == 9
    # long sequences: pairs spread out, each with a real rotation or translation
    long = [trajectory(1)[0] for _ in range(200)]
    for k, T in enumerate(long):
        T = T.copy()
        T[:3, 3] += [0.0105 * k, 0, 0]
        long[k] = T
    pairs = choose_pairs(np.stack(long), n_pairs=10)
    assert len(pairs) == 10 and all(j - i == 10 for i, j in pairs)  # 0.1 m reached after 10 frames


def test_inspect_text_and_no_depth(tmp_path, capsys):
    write_colmap(tmp_path / "proj", n=4)
    info = _json(capsys, tmp_path / "proj", "--check")
    assert info["format"] == "colmap" and info["frames"] == 4 and not info["scale_known"]
    assert info["check"] is None and "reprojection_median_m" not in info
    np.testing.assert_allclose(info["K"], K)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["inspect", str(tmp_path / "proj"), "--check"]) == 0
    out = capsys.readouterr().out
    assert "format      colmap" in out and "scale ARBITRARY" in out and "not possible (no depth)" in out


def test_inspect_survives_invalid_and_unreadable_depth(tmp_path, capsys):
    from test_readers_helpers import write_dvmvs

    root = tmp_path / "s"
    write_dvmvs(root, n=4)
    from PIL import Image

    for i in range(4):
        Image.fromarray(np.zeros((60, 80), np.uint16)).save(root / "depth" / f"{i:06d}.png")  # all invalid
    (root / "depth" / "000003.png").write_bytes(b"garbage")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["inspect", str(root), "--check"]) == 0
    out = capsys.readouterr().out
    assert "valid 0.0%" in out and "no valid depth" in out and "unreadable depth" in out and "000003.png" in out
    assert "cannot check: no valid depth" in out


def test_inspect_says_the_input_size_run_will_use(sample_dir, capsys):
    """inspect names the network input size of `run --size auto` for the frames' shape: the shipped default
    weights' 256x192 for 4:3 frames, 192x256 for a portrait crop of them."""
    info = _json(capsys, sample_dir)
    assert info["network_input"] == info["network_trained"] == [256, 192]
    info = _json(capsys, sample_dir, "--crop", "35,0,90,120")
    assert info["width"] == 90 and info["network_input"] == [192, 256]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["inspect", str(sample_dir), "--crop", "35,0,90,120"]) == 0
    assert "run's input 192x256 (--size auto" in capsys.readouterr().out


def test_inspect_measures_pose_jitter_and_suggests_smoothing(sample_dir, capsys):
    """The trajectory's residual against a 7-frame quadratic fit: the built-in sample's smooth path leaves
    well under a millimetre; 5 mm of independent noise about 0.8x of it (and the hint); the same noise
    correlated over 3 frames (drift) is invisible to it."""
    exact = _json(capsys, sample_dir)
    jit = _json(capsys, sample_dir, "--pose-noise", "0.005,0")
    drift = _json(capsys, sample_dir, "--pose-noise", "0.005,0,3")
    assert exact["jitter_centre_m"] < 0.0005 and drift["jitter_centre_m"] < 0.001
    assert 0.003 < jit["jitter_centre_m"] < 0.0055
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["inspect", str(sample_dir), "--pose-noise", "0.005,0"]) == 0
        out = capsys.readouterr().out
        assert "pose jitter 4." in out and "monoprior run refines them against the images and smooths what remains by default" in out
        assert main(["inspect", str(sample_dir)]) == 0
        assert "try --smooth-poses" not in capsys.readouterr().out


def test_inspect_counts_a_close_ups_jitter_at_the_scale_run_counts_it_at(sample_dir, capsys):
    """The sample read at an eighth of its size (a close-up that run's --depth-range auto scales up by
    several times) with 1 mm of jitter: under the 2 mm hint in metres, above it at the scale that run's
    default trigger counts it at (--scaled-jitter-trigger), which inspect gives and hints on; at room
    scale the same jitter gets neither."""
    near = _json(capsys, sample_dir, "--scale", "0.125", "--pose-noise", "0.001,0")
    room = _json(capsys, sample_dir, "--pose-noise", "0.001,0")
    assert near["jitter_centre_m"] < 0.002 and 4.0 < near["jitter_trigger_scale"] < 16.0
    assert "jitter_trigger_scale" not in room
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["inspect", str(sample_dir), "--scale", "0.125", "--pose-noise", "0.001,0"]) == 0
        out = capsys.readouterr().out
        assert "at the depth-range scale" in out and "monoprior run refines them against the images" in out
        assert main(["inspect", str(sample_dir), "--pose-noise", "0.001,0"]) == 0
        out = capsys.readouterr().out
        assert "at the depth-range scale" not in out and "monoprior run refines them" not in out


def test_check_tells_focal_lengths_that_are_off(sample_dir, capsys):
    """--check reprojects the depth with the focal lengths scaled too (half to twice, then finer): the
    built-in sample as rendered reports no better factor; given 5 % too long it names about x0.95, too
    short about x1.05, twice too long x0.5 (README "Focal length error"); the JSON holds each factor's median."""
    import re

    exact = _json(capsys, sample_dir, "--check")["check"]
    assert exact["focal_verdict"].startswith("no other focal length fits the depth clearly better") and exact["focal_factor"] is None
    assert min(exact["focal_medians_m"].values()) == exact["focal_medians_m"]["1.0"]
    for f, want, word in (("1.05", 1 / 1.05, "too long"), ("0.95", 1 / 0.95, "too short"), ("2", 0.5, "too long")):
        chk = _json(capsys, sample_dir, "--check", "--focal-error", f)["check"]
        told = float(re.search(r"agrees best with them times ([\d.]+)", chk["focal_verdict"]).group(1))
        assert abs(told / want - 1) < 0.03 and word in chk["focal_verdict"], chk["focal_verdict"]
        assert abs(chk["focal_factor"] - told) < 0.005
        assert chk["ok"] and not chk["verdict"].startswith("FOCAL")  # the poses themselves agree on the sample


def test_a_failed_check_that_a_wrong_focal_length_explains_says_so_first(icl_dir, capsys):
    """ICL-NUIM kt2 given a K twice too long: under every pose convention the depth disagrees, and the
    focal search finds x0.5 agreeing far better, so the verdict begins with the focal lengths (README
    "Focal length error")."""
    chk = _json(capsys, icl_dir, "--check", "--focal-error", "2")["check"]
    assert not chk["ok"] and chk["verdict"].startswith("FOCAL LENGTHS look wrong rather than the poses")
    assert "times 0.50" in chk["focal_verdict"]
