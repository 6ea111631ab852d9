"""The run's depth range (monoprior.pipeline.depth_range, ``run --depth-range``): a scene outside the
trained planes is scaled into them, which is exactly planes over the scaled range; the choice, its
parsing and what a run records."""

from __future__ import annotations

import dataclasses
import json
import math
import warnings

import numpy as np
import pytest
import torch
from test_run import TINY, _run

from monoprior.io.errors import InputError
from monoprior.model import MPFModel
from monoprior.pipeline.config import RunConfig
from monoprior.pipeline.depth_range import AUTO_TARGET, choose_depth_range, parse_depth_range
from monoprior.pipeline.online import OnlineConfig, OnlineDepthEstimator
from monoprior.priors.sensor import SensorPrior


def test_choice_of_the_range():
    planes = (0.25, 5.0)
    assert choose_depth_range("fixed", planes, 0.2).scale == 1.0
    room = choose_depth_range("auto", planes, 2.0)
    assert room.scale == 1.0 and room.planes_m == planes  # room-scale scenes run as trained
    close = choose_depth_range("auto", planes, 0.24)
    assert close.scale == pytest.approx(AUTO_TARGET / 0.24) and close.planes_m[0] < 0.15 < 0.35 < close.planes_m[1]
    assert choose_depth_range("auto", planes, 40.0).scale == pytest.approx(AUTO_TARGET / 40.0)
    assert choose_depth_range("auto", planes, None).scale == 1.0  # no prior depth: as trained
    given = choose_depth_range("0.1 0.4", planes)
    assert math.sqrt(given.planes_m[0] * given.planes_m[1]) == pytest.approx(0.2)  # centred on the given range
    assert given.planes_m[1] / given.planes_m[0] == pytest.approx(20.0)  # the trained planes' ratio kept
    # the sweep's far end is reported, never rescaled for: a room whose 95th percentile lies beyond 4 m keeps
    # its planes and says that depth beyond 5 m is cut; a room whose far end fits says nothing
    hall = choose_depth_range("auto", planes, (3.4, "the plane sweep's", 5.1))
    assert hall.scale == 1.0 and hall.far_cut and "beyond 5 m is cut" in hall.line() and hall.as_dict()["far_m"] == 5.1
    # with run's far-range network the same hall's far end is not cut but extended, and the note says from where
    ext = dataclasses.replace(hall, extended_m=10.0)
    assert "is cut" not in ext.line() and "depth there comes from the far-range network (planes to 10 m)" in ext.line()
    assert ext.as_dict()["extended_m"] == 10.0 and "extended_m" not in hall.as_dict()
    room = choose_depth_range("auto", planes, (2.0, "the plane sweep's", 3.0))
    assert not room.far_cut and "cut" not in room.line()
    near = choose_depth_range("auto", planes, (0.24, "the plane sweep's", 0.34))  # scaled: its far end at 2.1 m fits
    assert near.scale == pytest.approx(AUTO_TARGET / 0.24) and not near.far_cut
    # the far end is judged against the model's own planes: planes to 20 m hold the hall's 5.1 m, to 6 m do not
    wide = choose_depth_range("auto", (0.25, 20.0), (3.4, "the plane sweep's", 5.1))
    assert wide.scale == 1.0 and not wide.far_cut and "cut" not in wide.line()
    assert choose_depth_range("auto", (0.25, 6.0), (3.4, "the plane sweep's", 5.1)).far_cut
    calls = []
    choose_depth_range("fixed", planes, lambda: calls.append(1))
    assert not calls  # the prior is read only for "auto"
    for bad in ("near", "0.3 0.1", "0 1", "1 2 3", ("a", 1)):
        with pytest.raises(ValueError):
            parse_depth_range(bad)
    with pytest.raises(InputError, match="--depth-range"):
        RunConfig("s", "o", depth_range=("0.5",)).check()
    with pytest.raises(InputError, match="--eval-range"):
        RunConfig.from_options("s", "o", eval_range=(2.0, 1.0)).check()


@torch.no_grad()
def test_a_scaled_scene_with_its_scale_gives_the_same_depth_scaled(sample_dir):
    """A scene 5x smaller (poses and sensor depth) run with scene_scale 5 sees exactly the original
    inputs: the same keyframes, and depth 5x smaller. So the planes cover the scaled scene as the
    original's are covered."""
    from monoprior.io.readers import read_sequence

    seq = read_sequence(sample_dir)
    frames = list(seq.iter_frames())
    outs = {}
    for shrink, scale in ((1.0, 1.0), (5.0, 5.0), (5.0, 1.0)):
        depth_of = {f.frame_id: (f.depth / shrink, f.depth_K) for f in frames}
        torch.manual_seed(0)
        est = OnlineDepthEstimator(MPFModel(TINY), SensorPrior(depth_of.get), OnlineConfig(scene_scale=scale))
        preds = []
        for i, f in enumerate(frames):
            T = f.world_T_cam.copy()
            T[:3, 3] /= shrink
            p = est.feed(i, f.frame_id, f.image, f.K_color, T)
            if p is not None:
                preds.append((i, p.depth_hw * shrink, p.prior_depth_hw * shrink))
        outs[shrink, scale] = preds
    kf = {k: [p[0] for p in v] for k, v in outs.items()}
    assert kf[1.0, 1.0] == kf[5.0, 5.0] and len(kf[1.0, 1.0]) >= 3  # the same keyframes
    assert len(kf[5.0, 1.0]) < len(kf[1.0, 1.0])  # unscaled, the small scene's motion looks too small for keyframes
    for a, b in zip(outs[1.0, 1.0], outs[5.0, 5.0]):
        np.testing.assert_allclose(b[1], a[1], rtol=1e-4)
        np.testing.assert_allclose(b[2], a[2], rtol=1e-6)  # the prior written in the real scene's metres


@torch.no_grad()
def test_every_depth_stream_of_the_hybrid_comes_back_in_metres(sample_dir):
    """The hybrid on a scene 5x smaller with scene_scale 5: its depth, its matches-filled stream (the
    default mesh's, ``fill_depth_s0_b1hw``), the sweep's stream and the log depth are the original
    scene's divided by 5, so the mesh lies where the scene is."""
    from monoprior.io.readers import read_sequence
    from monoprior.model.geometric import GeometricDepthModel
    from monoprior.model.hybrid import HybridConfig, HybridDepthModel, hybrid_geometric_config
    from monoprior.pipeline.online import DEPTH_OUTPUT_PREFIXES, LOG_DEPTH_OUTPUT_PREFIXES

    seq = read_sequence(sample_dir)
    frames = list(seq.iter_frames())
    outs = {}
    for shrink in (1.0, 5.0):
        torch.manual_seed(0)
        net = MPFModel(TINY).eval()
        model = HybridDepthModel(net, GeometricDepthModel(hybrid_geometric_config(TINY)), HybridConfig())
        depth_of = {f.frame_id: (f.depth / shrink, f.depth_K) for f in frames}
        seen = []

        est = OnlineDepthEstimator(model, SensorPrior(depth_of.get), OnlineConfig(scene_scale=shrink))
        unscaled = est._unscaled  # record the outputs as the estimator hands them on
        est._unscaled = lambda out: seen.append(unscaled(out)) or seen[-1]
        for i, f in enumerate(frames):
            T = f.world_T_cam.copy()
            T[:3, 3] /= shrink
            est.feed(i, f.frame_id, f.image, f.K_color, T)
        outs[shrink] = seen
    assert len(outs[1.0]) == len(outs[5.0]) >= 2
    keys = [k for k in outs[1.0][0] if "depth" in k and k.endswith("_b1hw")]
    assert "fill_depth_s0_b1hw" in keys and "log_depth_pred_s0_b1hw" in keys
    for a, b in zip(outs[1.0], outs[5.0]):
        for k in keys:
            if k.startswith(LOG_DEPTH_OUTPUT_PREFIXES):
                torch.testing.assert_close(b[k] + math.log(5.0), a[k], rtol=0, atol=1e-3)  # log metres
            else:
                assert k.startswith(DEPTH_OUTPUT_PREFIXES), k  # every metric depth stream is unscaled
                torch.testing.assert_close(b[k] * 5.0, a[k], rtol=1e-3, atol=1e-4)


def test_a_run_of_a_5x_smaller_scene_at_its_range_writes_every_stream_scaled(sample_dir, tmp_path):
    """``run --model hybrid`` on the sample with its translations divided by 5 at a 5x smaller depth range
    (scale 5) writes the same keyframes, and each written stream (the depth, the matches-filled stream
    that the default mesh fuses, the prior-free filtered depth) is the original's divided by 5."""
    import shutil

    from monoprior.io.images import read_depth

    small = tmp_path / "small"
    shutil.copytree(sample_dir, small)
    rows = np.loadtxt(small / "poses.txt")
    rows[:, [3, 7, 11]] /= 5.0
    np.savetxt(small / "poses.txt", rows, fmt="%.9g")
    shutil.rmtree(small / "depth")  # no GT: nothing to score, only the streams to compare
    kw = dict(model="hybrid", frames="keyframes", max_frames=40)
    _run(sample_dir, tmp_path / "a", depth_range="0.25 5.0", **kw)
    _run(small, tmp_path / "b", depth_range="0.05 1.0", **kw)
    for stream in ("depth", "depth_geometric"):
        names = sorted(p.name for p in (tmp_path / "a" / stream).glob("*.png"))
        assert names and names == sorted(p.name for p in (tmp_path / "b" / stream).glob("*.png"))
        for n in names:
            a, b = (read_depth(tmp_path / r / stream / n, 1000.0) for r in ("a", "b"))
            a, b = np.nan_to_num(a), np.nan_to_num(b)
            ok = (a > 0) & (b > 0)
            assert ok.mean() > 0.5 and np.array_equal(a > 0, b > 0), (stream, n)
            np.testing.assert_allclose(5.0 * b[ok], a[ok], rtol=0.01, atol=0.006)  # millimetre PNGs


def test_run_records_its_range_and_scales_fusion(sample_dir, tmp_path):
    out = tmp_path / "near"
    _run(sample_dir, out, prior="sensor", depth_range="0.05 0.6", max_frames=8, eval_range=(0.1, 20.0))
    run = json.loads((out / "run.json").read_text())
    dr = run["depth_range"]
    assert dr["scene_scale"] > 1 and run["fingerprint"]["scene_scale"] == dr["scene_scale"]
    assert run["voxel_size"] == pytest.approx(0.04 / dr["scene_scale"]) and run["fusion_max_depth"] == pytest.approx(3.0 / dr["scene_scale"])
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["depth_range"] == dr and "a stated range" in metrics["protocol"]
    report = (out / "report.html").read_text()
    assert "scaled by" in report and "depth range" in report
    # at the trained scale nothing is recorded in the fingerprint (earlier runs resume as before)
    out2 = tmp_path / "room"
    _run(sample_dir, out2, max_frames=6, depth_range="fixed")
    run2 = json.loads((out2 / "run.json").read_text())
    assert "scene_scale" not in run2["fingerprint"] and run2["voxel_size"] == 0.04
    # a given voxel size is kept as given
    out3 = tmp_path / "given"
    _run(sample_dir, out3, prior="sensor", depth_range="0.05 0.6", max_frames=6, voxel_size=0.01)
    assert json.loads((out3 / "run.json").read_text())["voxel_size"] == 0.01


def test_the_sweep_probe_measures_the_scene_from_the_poses(sample_dir, shared_data):
    """On real Kinect frames the probe's median depth is the scene's (TUM fr1_xyz's validation part:
    1.04 m against the GT's 0.94 m; it favours the textured surfaces it can match), and it follows the
    poses' scale exactly."""
    import dataclasses

    from monoprior.io.readers import read_sequence
    from monoprior.pipeline.depth_range import sweep_depths

    def sweep_median_depth(seq, width, height):
        return float(np.median(sweep_depths(seq, width, height)))

    tum = shared_data / "tum" / "rgbd_dataset_freiburg1_xyz"
    if tum.is_dir():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            seq = read_sequence(tum, start=279)
            n = len(seq)
            gt = float(np.nanmedian(np.concatenate([seq[int(i)].depth.ravel() for i in np.linspace(6, n - 7, 3)])))
        assert sweep_median_depth(seq, 256, 192) == pytest.approx(gt, rel=0.2)
    seq = read_sequence(sample_dir)
    d = sweep_median_depth(seq, 160, 128)
    small = dataclasses.replace(seq, records=[dataclasses.replace(r, world_T_cam=r.world_T_cam.copy()) for r in seq.records])
    for r in small.records:
        r.world_T_cam[:3, 3] *= 0.2
    assert sweep_median_depth(small, 160, 128) == pytest.approx(0.2 * d, rel=0.05)


def test_the_sweep_probe_is_measured_once_per_frames_poses_and_size(sample_dir, monkeypatch):
    """run's jitter trigger and its depth range (and an adaptation before the run) ask for the same probe:
    it is measured once and shared read-only; other poses, another size or other frames measure again."""
    import dataclasses

    import monoprior.model.geometric as geometric
    import monoprior.pipeline.depth_range as depth_range
    from monoprior.io.readers import read_sequence
    from monoprior.pipeline.depth_range import sweep_depths

    monkeypatch.setattr(depth_range, "_SWEEPS", {})  # nothing kept from the tests before
    built = []
    real = geometric.GeometricDepthModel
    monkeypatch.setattr(geometric, "GeometricDepthModel", lambda *a, **k: built.append(1) or real(*a, **k))
    seq = read_sequence(sample_dir)
    first = sweep_depths(seq, 160, 128)
    again = sweep_depths(read_sequence(sample_dir), 160, 128)  # read again: the same frames, poses and K
    assert again is first and len(built) == 1 and not first.flags.writeable
    moved = dataclasses.replace(seq, records=[dataclasses.replace(r, world_T_cam=r.world_T_cam.copy()) for r in seq.records])
    moved.records[len(seq) // 2].world_T_cam[0, 3] += 0.01
    assert sweep_depths(moved, 160, 128) is not first and len(built) == 2
    sweep_depths(seq, 128, 96)
    sweep_depths(dataclasses.replace(seq, records=seq.records[1:]), 160, 128)
    assert len(built) == 4


def test_a_run_says_when_the_planes_cut_a_halls_far_end(tmp_path):
    """A procedural hall (9-14 m across) whose sweep median lies in the room band keeps the planes as
    trained, and the run's note and report say that the sweep's far end lies beyond them (depth past 5 m is
    cut); the room-scale sample says nothing of it."""
    from monoprior.pipeline.job import run_job
    from monoprior.synthetic import SceneConfig, SynthConfig, generate_dataset

    cfg = SynthConfig(width=128, height=96, frames=40, scene=SceneConfig(room_size=(9.0, 14.0), room_height=(2.8, 3.6)),
                      write_normals=False, write_mesh=False)
    hall = generate_dataset(tmp_path / "hall", 1, seed=3, cfg=cfg)[0]
    rc = RunConfig.from_options(str(hall), str(tmp_path / "out"), format="dvmvs", model="geometric", fuse=False, progress=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        summary = run_job(rc)
    rng = json.loads((tmp_path / "out" / "run.json").read_text())["depth_range"]
    assert rng["scene_scale"] == 1.0 and rng["far_m"] > 4.0
    assert "beyond 5 m is cut" in summary.note and "beyond 5 m is cut" in (tmp_path / "out" / "report.html").read_text()
