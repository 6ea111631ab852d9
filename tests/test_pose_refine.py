"""Pose refinement (monoprior.geometry.bundle, monoprior.io.pose_refine): triangulation and bundle
adjustment against analytic scenes (exact points recovered, analytic Jacobians against finite
differences, jittered rotations made to agree, points seen once left finite, the
given frame and scale kept, an unseen camera left alone), the interpolation of thinned corrections,
and the whole refinement on a rendered room with jittered poses (its relative rotations closer to the
truth, reused from its record, left as given where nothing matches); the focal lengths (``refine_focal``:
the factor's Jacobian, a wrong focal length found per camera group and a right one kept, a rendered room's
found and carried by the sequence, ``--refine-focal`` needing ``--refine-poses``)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from monoprior.geometry.bundle import (bundle_adjust_np, interpolate_corrections_np, project_np, projection_jacobians_np,
                                      triangulate_tracks_np)
from monoprior.geometry.poses import relative_pose_errors_np, so3_exp_np, so3_log_np

K = np.array([[300.0, 0.0, 159.5], [0.0, 300.0, 119.5], [0.0, 0.0, 1.0]])


def _walk(n=12):
    T = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        T[i, :3, :3] = so3_exp_np(np.array([0.01 * np.sin(i), 0.012 * i, 0.004 * i]))
        T[i, :3, 3] = [0.025 * i, 0.01 * np.sin(0.7 * i), 0.005 * i]
    return T


def _observe(T, X, noise_px=0.0, seed=0):
    rng = np.random.default_rng(seed)
    Ks = np.tile(K, (len(T), 1, 1))
    cams, pts, uvs = [], [], []
    for i in range(len(T)):
        uv, z = project_np(T, Ks, np.full(len(X), i), X, np.arange(len(X)))
        m = (z > 0) & (uv[:, 0] > -0.5) & (uv[:, 0] < 319.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < 239.5)
        cams.append(np.full(m.sum(), i))
        pts.append(np.where(m)[0])
        uvs.append(uv[m] + rng.normal(0.0, noise_px, (m.sum(), 2)))
    return Ks, np.concatenate(cams), np.concatenate(pts), np.concatenate(uvs)


def _jitter(T, rot_deg, centre, seed=1):
    rng = np.random.default_rng(seed)
    J = T.copy()
    for i in range(len(T)):
        J[i, :3, :3] = T[i, :3, :3] @ so3_exp_np(rng.normal(0.0, np.radians(rot_deg), 3))
        J[i, :3, 3] += rng.normal(0.0, centre, 3)
    return J


def _relative_rotation_error_deg(A, T, gap=1):
    return float(np.median(relative_pose_errors_np(A, T, gap)[0]))


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(0)
    X = rng.uniform([-1.5, -1.0, 2.0], [1.8, 1.0, 4.0], (600, 3))
    return _walk(), X


def test_triangulation_recovers_exact_points_and_refuses_points_behind_or_without_parallax(scene):
    T, X = scene
    Ks, cam, pt, uv = _observe(T, X)
    Xt, ok = triangulate_tracks_np(T, Ks, cam, pt, uv, len(X))
    seen = np.bincount(pt, minlength=len(X)) >= 2
    assert ok[seen].mean() > 0.95 and not ok[~seen].any()
    assert np.abs(Xt[ok] - X[ok]).max() < 1e-6
    # a point observed from one centre only (twice by the same camera): no parallax, refused
    T2 = np.stack([T[0], T[0]])
    Ks2, cam2, pt2, uv2 = _observe(T2, X[:5])
    _, ok2 = triangulate_tracks_np(T2, Ks2, cam2, pt2, uv2, 5)
    assert not ok2.any()
    # pixels that no point in front of the cameras explains: the two rays cross behind them
    cam3, pt3 = np.array([0, 1]), np.array([0, 0])
    uv3 = np.array([[10.0, 119.5], [310.0, 119.5]])  # a ray to the left from camera 0, to the right from camera 1
    _, ok3 = triangulate_tracks_np(T[:2], Ks[:2], cam3, pt3, uv3, 1)
    assert not ok3.any()


def test_projection_jacobians_match_finite_differences_of_the_projection(scene):
    T, X = scene
    Ks = np.tile(K, (len(T), 1, 1))
    Ks[:, 0, 1] = 0.7  # a skewed K too
    cam, pt = np.array([0, 3, 7, 11]), np.array([5, 40, 200, 599])
    uv, z, Jc, Jp = projection_jacobians_np(T, Ks, cam, X, pt)
    assert np.allclose(uv, project_np(T, Ks, cam, X, pt)[0]) and (z > 0).all()
    eps = 1e-6
    for k in range(6):  # the camera's local correction: R exp(w), C + dC
        d = np.zeros(6)
        d[k] = eps
        Tp, Tm = T.copy(), T.copy()
        Tp[:, :3, :3], Tm[:, :3, :3] = T[:, :3, :3] @ so3_exp_np(d[:3]), T[:, :3, :3] @ so3_exp_np(-d[:3])
        Tp[:, :3, 3] += d[3:]
        Tm[:, :3, 3] -= d[3:]
        fd = (project_np(Tp, Ks, cam, X, pt)[0] - project_np(Tm, Ks, cam, X, pt)[0]) / (2 * eps)
        assert np.allclose(Jc[:, :, k], fd, rtol=1e-5, atol=1e-4)
    for k in range(3):
        Xp, Xm = X.copy(), X.copy()
        Xp[:, k] += eps
        Xm[:, k] -= eps
        fd = (project_np(T, Ks, cam, Xp, pt)[0] - project_np(T, Ks, cam, Xm, pt)[0]) / (2 * eps)
        assert np.allclose(Jp[:, :, k], fd, rtol=1e-5, atol=1e-4)


def _jittered_problem(T, X):
    """Observations with 0.3 px noise of the exact scene, poses jittered by 0.3 deg / 2 mm, and the points
    triangulated from them: ``(J, Ks, cam, pt, uv, X0)``, the observations of triangulated points only."""
    Ks, cam, pt, uv = _observe(T, X, noise_px=0.3)
    J = _jitter(T, rot_deg=0.3, centre=0.002)
    X0, ok = triangulate_tracks_np(J, Ks, cam, pt, uv, len(X))
    keep = ok[pt]
    return J, Ks, cam[keep], (np.cumsum(ok) - 1)[pt[keep]], uv[keep], X0[ok]


def test_bundle_adjustment_makes_jittered_rotations_agree_and_keeps_the_given_frame(scene):
    T, X = scene
    J, Ks, cam, pt, uv, X0 = _jittered_problem(T, X)
    r = bundle_adjust_np(J, Ks, cam, pt, uv, X0, np.radians(0.5), 0.004)
    before, after = _relative_rotation_error_deg(J, T), _relative_rotation_error_deg(r.world_T_cam_n44, T)
    assert before > 0.3 and after < before / 5
    assert r.reproj_after_px < r.reproj_before_px / 2 and r.reproj_after_px < 0.5
    # the prior holds the gauge: the centroid and the spread of the centres stay the given ones
    C0, C1 = J[:, :3, 3], r.world_T_cam_n44[:, :3, 3]
    assert np.linalg.norm(C1.mean(0) - C0.mean(0)) < 0.002
    spread = lambda C: np.linalg.norm(C - C.mean(0), axis=1).mean()  # noqa: E731
    assert spread(C1) == pytest.approx(spread(C0), rel=0.02)


def test_exact_poses_stay_and_an_unseen_camera_keeps_its_pose(scene):
    T, X = scene
    Ks, cam, pt, uv = _observe(T, X)
    X0, ok = triangulate_tracks_np(T, Ks, cam, pt, uv, len(X))
    remap = np.cumsum(ok) - 1
    keep = ok[pt] & (cam != 5)  # camera 5 sees nothing
    r = bundle_adjust_np(T, Ks, cam[keep], remap[pt[keep]], uv[keep], X0[ok], np.radians(0.5), 0.004)
    assert r.rotation_deg_n.max() < 1e-3 and r.centre_shift_n.max() < 1e-5
    assert np.allclose(r.world_T_cam_n44[5], T[5], atol=1e-9)


def test_points_seen_once_leave_the_adjustment_finite_and_accurate(scene):
    """A point left with one observation (after the outlier round) has no depth: the damped point block
    keeps the step finite, and the other points still bring the jittered rotations back."""
    T, X = scene
    J, Ks, cam, pt, uv, X0 = _jittered_problem(T, X)
    lonely = np.arange(len(X0)) < 40  # the first 40 points keep only their first observation
    order = np.lexsort((cam, pt))
    cam, pt, uv = cam[order], pt[order], uv[order]
    use = ~lonely[pt] | np.r_[True, pt[1:] != pt[:-1]]
    r = bundle_adjust_np(J, Ks, cam[use], pt[use], uv[use], X0, np.radians(0.5), 0.004)
    assert np.isfinite(r.X_m3).all() and np.isfinite(r.world_T_cam_n44).all()
    assert _relative_rotation_error_deg(r.world_T_cam_n44, T) < _relative_rotation_error_deg(J, T) / 5


def test_interpolated_corrections_are_linear_between_adjusted_frames_and_constant_beyond():
    T = _walk(7)
    adjusted = {1: T[1].copy(), 5: T[5].copy()}
    adjusted[1][:3, :3] = T[1, :3, :3] @ so3_exp_np(np.array([0.0, 0.0, 0.004]))
    adjusted[1][:3, 3] += [0.004, 0.0, 0.0]
    adjusted[5][:3, 3] += [0.0, 0.008, 0.0]
    out = interpolate_corrections_np(T, adjusted)
    assert np.allclose(out[1], adjusted[1]) and np.allclose(out[5], adjusted[5])
    assert np.allclose(out[3, :3, 3] - T[3, :3, 3], [0.002, 0.004, 0.0])  # halfway
    assert np.allclose(so3_log_np(T[3, :3, :3].T @ out[3, :3, :3]), [0.0, 0.0, 0.002])
    assert np.allclose(out[0, :3, 3] - T[0, :3, 3], [0.004, 0.0, 0.0])  # before the first: its correction
    assert np.allclose(out[6, :3, 3] - T[6, :3, 3], [0.0, 0.008, 0.0])
    assert np.allclose(interpolate_corrections_np(T, {}), T)


# -- the whole refinement on a rendered room ----------------------------------------------------------


def _poses(seq):
    return np.stack([r.world_T_cam for r in seq.records])


@pytest.mark.slow
def test_refinement_brings_jittered_relative_rotations_closer_to_the_truth_and_is_reused(photo_room, tmp_path):
    pytest.importorskip("pycolmap", reason="the sfm extra: pip install 'monoprior-fusion[sfm]'")
    from monoprior.io.pose_refine import PoseRefineOptions, refine_poses
    from monoprior.io.readers import read_sequence

    true = read_sequence(photo_room)
    noisy = read_sequence(photo_room, pose_noise="0.002,0.3")
    opts = PoseRefineOptions()
    refined, res = refine_poses(noisy, tmp_path / "work", opts)
    assert res.refined and res.points >= 50 and res.reprojection_px[1] < res.reprojection_px[0]
    assert res.converged and 0 < res.steps <= 2 * opts.max_iterations and "converged" not in res.line()
    before = _relative_rotation_error_deg(_poses(noisy), _poses(true))
    after = _relative_rotation_error_deg(_poses(refined), _poses(true))
    assert after < before / 2, (before, after)
    assert "poses refined by bundle adjustment" in refined.notes[-1]
    assert (tmp_path / "work" / "refined.json").is_file() and not (tmp_path / "work" / "images").exists()
    again, res2 = refine_poses(noisy, tmp_path / "work", opts)
    assert res2.reused and np.array_equal(_poses(again), _poses(refined))
    # more threads: pycolmap's matching is not deterministic across threads, but the poses move by
    # hundredths of a millimetre (so the record's fingerprint leaves the threads out)
    two, _ = refine_poses(noisy, tmp_path / "work2", dataclasses.replace(opts, threads=2))
    assert np.allclose(_poses(two), _poses(refined), atol=5e-4)
    assert _relative_rotation_error_deg(_poses(two), _poses(true)) < before / 2
    # other given poses: not reused
    other, res3 = refine_poses(true, tmp_path / "work", opts)
    assert not res3.reused


def test_colmaps_per_image_log_stays_off_the_console_unless_asked_for(tmp_path, sample_dir, capfd, monkeypatch):
    """COLMAP logs a line per image it extracts and matches (glog INFO, written to the process's stderr by
    its C++ side): the refinement (and SfM, through the same import) turns that off, so run's own progress
    stays readable; MONOPRIOR_COLMAP_LOG keeps it. Without pycolmap: one line naming the extra."""
    import re
    import sys

    pycolmap = pytest.importorskip("pycolmap", reason="the sfm extra: pip install 'monoprior-fusion[sfm]'")
    from monoprior.io.errors import InputError
    from monoprior.io.optional import COLMAP_LOG_ENV, import_pycolmap
    from monoprior.io.pose_refine import PoseRefineOptions, refine_poses
    from monoprior.io.readers import read_sequence

    info = re.compile(r"^I\d{8} ", re.M)  # glog's INFO prefix: I + yyyymmdd
    seq = read_sequence(sample_dir, pose_noise="0.005,0.2")
    level = pycolmap.logging.minloglevel
    try:
        refine_poses(seq, tmp_path / "quiet", PoseRefineOptions())
        assert not info.search(capfd.readouterr().err)
        monkeypatch.setenv(COLMAP_LOG_ENV, "1")
        pycolmap.logging.minloglevel = 0
        refine_poses(seq, tmp_path / "loud", PoseRefineOptions())
        assert info.search(capfd.readouterr().err)
    finally:
        pycolmap.logging.minloglevel = level
    monkeypatch.setitem(sys.modules, "pycolmap", None)  # not installed
    with pytest.raises(InputError, match=r"--refine-poses needs pycolmap \(the sfm extra\): pip install 'monoprior-fusion\[sfm\]'"):
        import_pycolmap(None, "--refine-poses")


def test_refinement_leaves_poses_as_given_where_nothing_matches(tmp_path, sample_dir):
    pytest.importorskip("pycolmap", reason="the sfm extra: pip install 'monoprior-fusion[sfm]'")
    from monoprior.io.pose_refine import PoseRefineOptions, refine_poses
    from monoprior.io.readers import read_sequence

    seq = read_sequence(sample_dir)
    first = dataclasses.replace(seq, records=seq.records[:2])  # two frames: no track spans three
    out, res = refine_poses(first, tmp_path / "w", PoseRefineOptions())
    assert not res.refined and "fewer than" in res.why
    assert np.array_equal(_poses(out), _poses(first)) and "poses as given" in out.notes[-1]


def test_refinement_without_pycolmap_names_the_extra(monkeypatch, sample_dir, tmp_path):
    import builtins

    from monoprior.io.errors import InputError
    from monoprior.io.pose_refine import refine_poses
    from monoprior.io.readers import read_sequence

    real = builtins.__import__

    def no_pycolmap(name, *a, **k):
        if name == "pycolmap":
            raise ImportError(name)
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_pycolmap)
    with pytest.raises(InputError, match=r"sfm\]"):
        refine_poses(read_sequence(sample_dir), tmp_path / "w")


@pytest.mark.slow
def test_run_refine_poses_records_what_it_did_and_a_resumed_run_reuses_it(photo_room, tmp_path):
    pytest.importorskip("pycolmap", reason="the sfm extra: pip install 'monoprior-fusion[sfm]'")
    import html
    import json

    from monoprior.cli.main import main as cli

    out = tmp_path / "out"
    args = ["run", str(photo_room), "--out", str(out), "--model", "geometric", "--refine-poses", "--pose-noise", "0.002,0.3",
            "--threads", "1", "--no-progress", "--max-frames", "30"]
    assert cli(args) == 0
    rec = json.loads((out / "run.json").read_text())["pose_refine"]
    assert rec["refined"] and rec["frames"] >= 25 and rec["reprojection_px"][1] < rec["reprojection_px"][0]
    assert json.loads((out / "run.json").read_text())["fingerprint"]["config"]["poses.refine"] is True
    assert "poses refined by bundle adjustment" in (out / "report.html").read_text()  # the report's pose refinement line
    stamp = (out / "pose_refine" / "refined.json").stat().st_mtime_ns
    assert cli([*args, "--resume"]) == 0
    assert (out / "pose_refine" / "refined.json").stat().st_mtime_ns == stamp  # reused, not matched again
    # the default (--refine-poses-auto): 5 mm of centre jitter fires its trigger, and the run refines and says why
    auto = tmp_path / "auto"
    common = ["--model", "geometric", "--pose-noise", "0.005,0.3", "--threads", "1", "--no-progress", "--max-frames", "30"]
    assert cli(["run", str(photo_room), "--out", str(auto), *common]) == 0
    run_json = json.loads((auto / "run.json").read_text())
    assert run_json["pose_refine"]["refined"] and run_json["fingerprint"]["config"]["poses.refine"] is True
    assert "poses matched against the images by --refine-poses-auto" in html.unescape((auto / "report.html").read_text())
    assert run_json["pose_refine"]["why"].startswith("poses matched against the images by --refine-poses-auto")
    assert run_json["config"]["poses"]["refine"] is False  # --config OUT/run.json repeats the automatic choice
    # --no-refine-poses-auto: the poses as given (smoothed by --smooth-poses auto)
    off = tmp_path / "off"
    assert cli(["run", str(photo_room), "--out", str(off), *common, "--no-refine-poses-auto"]) == 0
    assert "pose_refine" not in json.loads((off / "run.json").read_text()) and not (off / "pose_refine").exists()


def test_refine_poses_auto_refines_only_poses_whose_centres_jitter_above_the_trigger(sample_dir, tmp_path, monkeypatch):
    """``--refine-poses-auto`` refines where ``--smooth-poses auto`` would smooth (centres jittering above 2 mm per
    axis as read), resolves to ``--refine-poses`` there (record, fingerprints), and reads other poses as given;
    without pycolmap it warns and reads them as given."""
    import importlib.util

    from monoprior.pipeline import job
    from monoprior.pipeline.config import RunConfig

    called = []

    def fake_refine(cfg, seq):  # the refinement itself is tested above: here only whether it runs
        called.append(cfg.sequence)
        return dataclasses.replace(seq, notes=[*seq.notes, "poses refined by bundle adjustment (stub)"])

    monkeypatch.setattr(job, "refine_given_poses", fake_refine)

    def opened(auto=True, **kw):
        cfg = RunConfig.from_options(str(sample_dir), str(tmp_path / "o"), **kw)
        assert cfg.poses.auto  # run's default
        cfg = dataclasses.replace(cfg, poses=dataclasses.replace(cfg.poses, auto=auto))
        seq, _ = job.open_sequence(cfg)
        return job.resolve_auto_refinement(cfg, seq), seq

    cfg, seq = opened()  # the sample's rendered poses: smooth motion, below the trigger
    assert not called and not cfg.poses.refine and not any(job.AUTO_REFINE_NOTE in n for n in seq.notes)
    cfg, seq = opened(pose_noise="0.001,0")  # 1 mm of jitter: below it
    assert not called and not cfg.poses.refine
    # 5 mm, but not read by --smooth-poses auto (as read, as --online reads them; always smoothed; causal), or not asked
    for kw in ({"smooth_poses": 0}, {"smooth_poses": 3}, {"smooth_causal": True}, {"auto": False}):
        cfg, seq = opened(pose_noise="0.005,0", **kw)
        assert not called and not cfg.poses.refine, kw
    cfg, seq = opened(pose_noise="0.005,0")  # 5 mm, read by --smooth-poses auto: above the trigger
    assert len(called) == 1 and cfg.poses.refine and cfg.poses.auto
    why = [n for n in seq.notes if n.startswith(job.AUTO_REFINE_NOTE)]
    assert "poses refined by bundle adjustment (stub)" in seq.notes and len(why) == 1 and "mm per axis as read" in why[0]
    # the stub left the jitter: --smooth-poses auto then smooths what the refined poses still have, after them
    assert seq.notes.index(why[0]) < max(i for i, n in enumerate(seq.notes) if "--smooth-poses auto" in n)
    # the resolved run is the --refine-poses run: the same fingerprint (auto itself is not in it)
    explicit = RunConfig.from_options(str(sample_dir), str(tmp_path / "o"), pose_noise="0.005,0")
    explicit = dataclasses.replace(explicit, poses=dataclasses.replace(explicit.poses, refine=True))
    m = job.Models(model=None, prior=None, weights_spec=None, weights_path=None)
    assert job.resolve_auto_refinement(explicit, seq) is explicit  # --refine-poses given: nothing to resolve
    from monoprior.config import flatten, to_dict

    tree = lambda c: {k: v for k, v in flatten(to_dict(c)).items() if k != "poses.auto"}  # noqa: E731
    assert tree(cfg) == tree(explicit) and m.note is None
    job.resolve_auto_refinement(dataclasses.replace(cfg, poses=dataclasses.replace(cfg.poses, refine=False)), seq, m)
    assert m.note.startswith(job.AUTO_REFINE_NOTE)  # the run's note says why
    # no pycolmap: a warning that names the extra, the poses as given
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "pycolmap" else real(name, *a))
    with pytest.warns(UserWarning, match=r"sfm\]"):
        cfg, seq = opened(pose_noise="0.005,0")
    assert len(called) == 1 and not cfg.poses.refine


def test_the_refinement_line_says_when_the_adjustment_stopped_at_its_step_cap():
    from monoprior.io.pose_refine import PoseRefineResult

    r = PoseRefineResult(True, frames=10, points=200, observations=900, reprojection_px=(1.2, 0.4), steps=100, converged=False)
    assert r.line().endswith("not converged in 100 steps") and " s;" not in r.line()
    timed = PoseRefineResult(True, frames=10, points=200, observations=900, seconds={"total": 41.6})
    assert timed.line().endswith(", in 42 s")  # the refinement's seconds (now a default step of jittering runs)
    # the record round-trips it (refined.json is read back with the line dropped)
    assert PoseRefineResult(**{k: v for k, v in r.as_dict().items() if k != "line"}).converged is False


# -- focal lengths (--refine-focal) ---------------------------------------------------------------------


def test_focal_jacobian_matches_finite_differences_of_the_focal_factor(scene):
    from monoprior.geometry.bundle import focal_jacobian_np, scaled_focal_np

    T, X = scene
    Ks = np.tile(K, (len(T), 1, 1))
    Ks[:, 0, 1] = 0.7  # the skew scales with the focal lengths
    cam, pt = np.array([0, 3, 7, 11]), np.array([5, 40, 200, 599])
    uv = project_np(T, Ks, cam, X, pt)[0]
    eps = 1e-6
    fd = (project_np(T, scaled_focal_np(Ks, np.full(len(T), np.exp(eps))), cam, X, pt)[0]
          - project_np(T, scaled_focal_np(Ks, np.full(len(T), np.exp(-eps))), cam, X, pt)[0]) / (2 * eps)
    assert np.allclose(focal_jacobian_np(uv, Ks, cam), fd, rtol=1e-5, atol=1e-4)
    K2 = scaled_focal_np(Ks, np.full(len(T), 1.05))
    assert np.allclose(K2[:, :2, 2], Ks[:, :2, 2]) and np.allclose(K2[:, 0, :2], 1.05 * Ks[:, 0, :2])


def _misstated(T, X, factors_n, rot_deg=0.3, centre=0.002):
    """The jittered problem with camera ``c`` given focal lengths ``factors_n[c]`` times the true ones, the points
    triangulated from what is given: ``(J, K_given, cam, pt, uv, X0)``."""
    from monoprior.geometry.bundle import scaled_focal_np

    Ks, cam, pt, uv = _observe(T, X, noise_px=0.3)
    J = _jitter(T, rot_deg=rot_deg, centre=centre)
    Kg = scaled_focal_np(Ks, factors_n)
    X0, ok = triangulate_tracks_np(J, Kg, cam, pt, uv, len(X), max_reproj_px=20.0)
    keep = ok[pt]
    return J, Kg, cam[keep], (np.cumsum(ok) - 1)[pt[keep]], uv[keep], X0[ok]


def test_bundle_adjustment_finds_a_wrong_focal_length_per_camera_group_and_keeps_a_right_one(scene):
    T, X = scene
    n = len(T)
    # one camera, 5 % too long: the factor brings it within about half a per cent, the rotations still agree
    J, Kg, cam, pt, uv, X0 = _misstated(T, X, np.full(n, 1.05))
    fixed = bundle_adjust_np(J, Kg, cam, pt, uv, X0, np.radians(0.5), 0.004)
    r = bundle_adjust_np(J, Kg, cam, pt, uv, X0, np.radians(0.5), 0.004, focal_group_n=np.zeros(n, int))
    assert fixed.focal_factor_g.size == 0 and r.focal_factor_g.shape == (1,)
    assert abs(1.05 * r.focal_factor_g[0] - 1.0) < 0.012, r.focal_factor_g
    assert _relative_rotation_error_deg(r.world_T_cam_n44, T) < _relative_rotation_error_deg(J, T) / 3
    # two cameras (every other frame): one 5 % too short, one right; each group gets its own factor
    given = np.where(np.arange(n) % 2 == 0, 0.95, 1.0)
    J, Kg, cam, pt, uv, X0 = _misstated(T, X, given)
    r = bundle_adjust_np(J, Kg, cam, pt, uv, X0, np.radians(0.5), 0.004, focal_group_n=np.arange(n) % 2)
    assert np.abs(np.array([0.95, 1.0]) * r.focal_factor_g - 1.0).max() < 0.012, r.focal_factor_g
    # right focal lengths and poses: left within a per cent (what this short walk's rotations and 0.3 px tell)
    Ks, cam, pt, uv = _observe(T, X, noise_px=0.3)
    X0, ok = triangulate_tracks_np(T, Ks, cam, pt, uv, len(X))
    keep = ok[pt]
    r = bundle_adjust_np(T, Ks, cam[keep], (np.cumsum(ok) - 1)[pt[keep]], uv[keep], X0[ok], np.radians(0.5), 0.004,
                         focal_group_n=np.zeros(n, int))
    assert abs(r.focal_factor_g[0] - 1.0) < 0.01
    with pytest.raises(ValueError, match="focal_group_n"):
        bundle_adjust_np(T, Ks, cam[keep], (np.cumsum(ok) - 1)[pt[keep]], uv[keep], X0[ok], np.radians(0.5), 0.004,
                         focal_group_n=np.zeros(n - 1, int))


def test_refine_focal_needs_refine_poses_and_says_so(tmp_path, sample_dir, capsys):
    from monoprior.cli.main import main as cli

    rc = cli(["run", str(sample_dir), "--out", str(tmp_path / "o"), "--refine-focal", "--no-progress"])
    err = capsys.readouterr().err
    assert rc != 0 and "--poses.refine-focal: needs --refine-poses" in err and "Traceback" not in err


@pytest.mark.slow
def test_refine_focal_finds_a_rendered_rooms_focal_length_and_the_sequence_carries_it(photo_room, tmp_path):
    """Given focal lengths 5 % too long, the refinement with ``refine_focal`` finds the rendered ones within one and
    a half per cent and three of its standard deviations (the tracks triangulated again with the factor found), scales every record's fx and fy about its
    principal point, says so, and is reused by its record; a record made without the option is not reused for it."""
    pytest.importorskip("pycolmap", reason="the sfm extra: pip install 'monoprior-fusion[sfm]'")
    from monoprior.io.pose_refine import PoseRefineOptions, refine_poses
    from monoprior.io.readers import read_sequence

    seq = read_sequence(photo_room, focal_error=1.05)
    plain, res0 = refine_poses(seq, tmp_path / "w", PoseRefineOptions())
    assert res0.refined and res0.focal_factor == [] and np.array_equal(plain.records[0].K_color, seq.records[0].K_color)
    opts = PoseRefineOptions(refine_focal=True)
    out, res = refine_poses(seq, tmp_path / "w", opts)
    assert not res.reused and len(res.focal_factor) == 1 and len(res.focal_std) == 1
    f = res.focal_factor[0]
    # this short walk turns by a few degrees: it tells the focal length to about three quarters of a per cent
    assert abs(1.05 * f - 1.0) < min(0.015, 3 * res.focal_std[0]), (f, res.focal_std)
    assert 0 < res.focal_std[0] < 0.01
    K0, K1 = seq.records[0].K_color, out.records[0].K_color
    assert K1[0, 0] == pytest.approx(f * K0[0, 0]) and K1[1, 1] == pytest.approx(f * K0[1, 1]) and np.allclose(K1[:2, 2], K0[:2, 2])
    assert all(np.allclose(r.K_color, K1) for r in out.records)
    assert f"focal lengths x {f:.4f}" in out.notes[-1]
    again, res2 = refine_poses(seq, tmp_path / "w", opts)
    assert res2.reused and np.array_equal(again.records[-1].K_color, out.records[-1].K_color)
    assert np.array_equal(_poses(again), _poses(out))
