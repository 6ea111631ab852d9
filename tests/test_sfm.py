"""Poses for images without them (monoprior.io.sfm, monoprior.pipeline.sfm): the similarity
alignment, what counts as an unposed input, the SfM itself on a synthetic sequence with its metric
scale from a known prior, and the failure message."""

from __future__ import annotations

import shutil
import warnings

import numpy as np
import pytest

from monoprior.geometry import absolute_trajectory_error_np, umeyama_sim3_np
from monoprior.io.errors import InputError
from monoprior.io.sfm import SfMConfig, is_unposed_input, run_sfm

pycolmap = pytest.importorskip("pycolmap", reason="the sfm extra: pip install 'monoprior-fusion[sfm]'")


def _rot(ax, ang):
    ax = np.asarray(ax, float) / np.linalg.norm(ax)
    K = np.array([[0, -ax[2], ax[1]], [ax[2], 0, -ax[0]], [-ax[1], ax[0], 0]])
    return np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K


def test_umeyama_recovers_a_similarity_and_ate_is_zero_for_it():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(20, 3))
    R, s, t = _rot([1, 2, 3], 0.7), 2.5, np.array([0.3, -1.0, 4.0])
    dst = s * src @ R.T + t
    s2, R2, t2 = umeyama_sim3_np(src, dst)
    assert s2 == pytest.approx(s) and np.allclose(R2, R) and np.allclose(t2, t)
    ate = absolute_trajectory_error_np(src, dst + rng.normal(scale=0.01, size=dst.shape))
    assert ate["rmse"] < 0.02 and ate["scale"] == pytest.approx(s, rel=0.01)
    with pytest.raises(ValueError):
        umeyama_sim3_np(src[:2], dst[:2])


def test_what_counts_as_unposed_input(sample_dir, tmp_path):
    assert not is_unposed_input(sample_dir)  # a posed layout (dvmvs)
    assert is_unposed_input(sample_dir / "images")  # images alone
    (tmp_path / "clip.mp4").write_bytes(b"")
    assert is_unposed_input(tmp_path / "clip.mp4") and not is_unposed_input(tmp_path / "nothing")


@pytest.fixture(scope="module")
def room(photo_room):
    return photo_room


def _images(seq_dir, tmp_path):
    d = tmp_path / "imgs"
    shutil.copytree(seq_dir / "images", d)
    return d


@pytest.mark.slow
def test_sfm_on_a_synthetic_sequence_recovers_the_trajectory_and_the_prior_its_scale(room, tmp_path):
    import torch

    from monoprior.io.readers import read_sequence
    from monoprior.io.sfm import sparse_depths
    from monoprior.pipeline.online import prepare_frame
    from monoprior.pipeline.sfm import metric_scale, read_model
    from monoprior.priors.sensor import SensorPrior

    torch.set_num_threads(1)
    gt = read_sequence(room)
    cfg = SfMConfig(threads=1)  # the intrinsics estimated by the mapper
    res = run_sfm(_images(room, tmp_path), tmp_path / "sfm", cfg)
    assert len(res.models[0]["frames"]) >= 30, res.summary()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        est = read_sequence(res.root, format="colmap", scale=1.0, images=str(res.image_dir))
    # a prior that is the true depth times 1.1: the scale must come out 1.1x the truth
    truth = {f.frame_id: (f.depth * 1.1, f.depth_K) for f in gt.iter_frames()}
    prior = SensorPrior(truth.get)
    scale, spread, n = metric_scale(est, sparse_depths(res.model_dir(0)), prior,
                                    lambda img, K: prepare_frame(img, K, 320, 240))
    assert n >= 10 and spread < 0.05
    metric = read_model(res, 0, scale)  # the reader's own scale=, as a run reads it
    gt_pos = {r.frame_id: r.world_T_cam[:3, 3] for r in gt.records}
    ids = [r.frame_id for r in metric.records]
    ate = absolute_trajectory_error_np(np.stack([r.world_T_cam[:3, 3] for r in metric.records]), np.stack([gt_pos[i] for i in ids]))
    path = sum(np.linalg.norm(np.diff(np.stack([gt_pos[i] for i in ids]), axis=0), axis=1))
    assert ate["rmse"] < 0.01 * path
    assert 1.0 / ate["scale"] == pytest.approx(1.1, rel=0.03)  # the trajectory at the prior's scale
    # a second call with the same inputs reuses the models
    again = run_sfm(tmp_path / "imgs", tmp_path / "sfm", cfg)
    assert again.seconds == res.seconds


def test_sfm_failure_names_what_to_try(sample_dir, tmp_path):
    d = tmp_path / "still"
    d.mkdir()
    first = sorted((sample_dir / "images").iterdir())[0]
    for i in range(6):
        shutil.copy(first, d / f"{i:03d}.png")  # a camera that never moves
    with pytest.raises(InputError, match="too little camera motion"):
        run_sfm(d, tmp_path / "sfm", SfMConfig(threads=1, min_model_frames=3))


def test_video_frames_are_kept_by_motion(tmp_path):
    """A still start, a slow pan, then a pan three times as fast: the still frames give the first frame
    and the max_gap one, and the fast pan keeps frames about three times as often as the slow one."""
    av = pytest.importorskip("av", reason="the phone / sfm extra (PyAV)")
    from monoprior.io.sfm import sample_video

    rng = np.random.default_rng(0)
    big = (rng.random((15, 60)) * 255).astype(np.uint8)
    big = np.repeat(np.repeat(big, 16, 0), 16, 1)[:240]  # 16 px blocks, 960 px wide
    x = [0] * 20 + list(range(1, 121)) + list(range(123, 483, 3))  # still, 1 px per frame, 3 px per frame
    path = tmp_path / "pan.mp4"
    with av.open(str(path), "w") as c:
        st = c.add_stream("mpeg4", rate=30)
        st.width, st.height, st.pix_fmt = 320, 240, "yuv420p"
        for k in x:
            img = av.VideoFrame.from_ndarray(np.repeat(big[:, k: k + 320, None], 3, -1), format="rgb24")
            for pkt in st.encode(img):
                c.mux(pkt)
        for pkt in st.encode():
            c.mux(pkt)
    names = sample_video(path, tmp_path / "kept", SfMConfig(motion_threshold=0.1, max_gap=15))
    idx = [int(n[6:12]) for n in names]
    assert all((tmp_path / "kept" / n).is_file() for n in names)
    assert [i for i in idx if i < 20] == [0, 15]  # nothing moved: the first frame and the max_gap one
    slow = len([i for i in idx if 20 <= i < 140]) / 120
    fast = len([i for i in idx if i >= 140]) / 120
    assert slow < 1 / 3 and 2.0 < fast / slow < 4.5, (slow, fast)


@pytest.mark.slow
def test_a_run_on_photos_of_two_rooms_runs_each_model(shared_data, tmp_path):
    """Photos of two real rooms in one folder (TUM fr1_xyz's desk, ICL-NUIM's living room) give two
    SfM models; model 0 runs into OUT, model 1 into OUT/models/1, each in its own world frame."""
    import json

    from test_run import _run

    tum, icl = shared_data / "tum" / "rgbd_dataset_freiburg1_xyz" / "rgb", shared_data / "icl_nuim" / "living_room_traj2" / "rgb"
    if not (tum.is_dir() and icl.is_dir()):
        pytest.skip("needs TUM fr1_xyz and ICL-NUIM kt2 in ../shared/data")
    photos = tmp_path / "photos"
    photos.mkdir()
    for k, p in enumerate(sorted(tum.iterdir())[:40:2]):
        shutil.copy(p, photos / f"a_{k:03d}.jpg")
    for k in range(20):
        shutil.copy(icl / f"{100 + 3 * k}.jpg", photos / f"b_{k:03d}.jpg")
    out = tmp_path / "out"
    _run(photos, out, prior="none", max_frames=None, frames="keyframes", fuse=False)
    run = json.loads((out / "run.json").read_text())
    models = run["sfm"]["models"]
    assert len(models) == 2 and all(m["frames"] >= 15 for m in models), models
    assert (out / "depth").is_dir() and (out / "models" / "1" / "run.json").is_file()
    sub = json.loads((out / "models" / "1" / "run.json").read_text())
    assert sub["fingerprint"]["format"] == "colmap"


@pytest.mark.slow
def test_a_video_without_poses_runs_end_to_end(room, tmp_path):
    """``monoprior run clip.mp4``: frames chosen by motion, SfM poses, depth maps and a mesh; the
    report names the SfM and the run's note says how many frames it posed."""
    import json

    av = pytest.importorskip("av", reason="the sfm extra (PyAV)")
    import imageio.v3 as iio
    from test_run import _run

    clip = tmp_path / "clip.mp4"
    with av.open(str(clip), "w") as c:
        st = c.add_stream("mpeg4", rate=15)
        st.width, st.height, st.pix_fmt = 320, 240, "yuv420p"
        st.bit_rate = 4_000_000
        for p in sorted((room / "images").iterdir()):
            for pkt in st.encode(av.VideoFrame.from_ndarray(iio.imread(p)[..., :3], format="rgb24")):
                c.mux(pkt)
        for pkt in st.encode():
            c.mux(pkt)
    out = tmp_path / "out"
    summary = _run(clip, out, prior="none", max_frames=None, frames="keyframes")
    sfm = json.loads((out / "run.json").read_text())["sfm"]
    assert sfm["models"][0]["frames"] >= 10 and 10 <= sfm["frames"] <= 40
    assert summary.frames_predicted >= 2 and (out / "mesh.ply").is_file()
    assert "SfM posed" in summary.note and "SfM posed" in (out / "report.html").read_text()
