"""Numerical robustness: poses kilometres from the origin, zero baseline, pure rotation, depth beyond
the planes, non-finite values -- sensible output, never NaN depth on disk.

Uses the MPF network at a tiny config (untrained weights: the properties tested hold for any
weights) and the geometry functions.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from monoprior.geometry import invert_pose, relative_pose
from monoprior.model import MPFModel, ModelConfig
from test_readers_helpers import K as K_SMALL
from test_readers_helpers import render_color, trajectory, write_dvmvs

pytestmark = pytest.mark.timeout(120)

TINY = ModelConfig(name="tiny", image_width=64, image_height=64, num_sources=2, num_depth_planes=8,
                   image_encoder="resnet18", matching_stem_channels=8, matching_mlp_hidden=(8, 8),
                   cv_encoder_channels=(8, 8, 8, 8), decoder_channels=(8, 8, 8, 8), confidencer_channels=8,
                   prior_fusion=False, multiscale_fusion=False, virtual_plane_loss=False)
FAR = np.array([5000.0, -3000.0, 2000.0])  # about 6 km from the origin


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return MPFModel(TINY).eval()


def _batch(ref_T: np.ndarray, src_Ts: list[np.ndarray], seed: int = 0) -> dict:
    """A model batch from float64 poses (cast to float32 as the interface says)."""
    g = torch.Generator().manual_seed(seed)
    H, W, S = TINY.image_height, TINY.image_width, TINY.num_sources
    K = torch.tensor([[0.9 * W, 0, W / 2 - 0.5, 0], [0, 0.9 * W, H / 2 - 0.5, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])[None]
    wTc = torch.as_tensor(ref_T, dtype=torch.float64)[None]
    src = torch.as_tensor(np.stack(src_Ts), dtype=torch.float64)[None]
    return dict(image_b3hw=torch.rand(1, 3, H, W, generator=g), src_images_bs3hw=torch.rand(1, S, 3, H, W, generator=g),
                K_b44=K, src_K_bs44=K[:, None].expand(1, S, 4, 4).clone(),
                world_T_cam_b44=wTc.float(), cam_T_world_b44=torch.linalg.inv(wTc).float(),
                src_world_T_cam_bs44=src.float(), src_cam_T_world_bs44=torch.linalg.inv(src).float())


def _pose(R=np.eye(3), t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _rot_y(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def _check_depth(out: dict):
    """Finite, positive depth at every scale. (Not a range: the default ``depth_output="none"`` is
    an unbounded exp, and an untrained net gives about 1 m whatever the geometry does; the bound of
    ``"sigmoid"`` is tested on forced out-of-range output below.)"""
    for i in range(4):
        d = out[f"depth_pred_s{i}_b1hw"]
        assert torch.isfinite(d).all(), f"non-finite depth at scale {i}"
        assert float(d.min()) > 0, f"non-positive depth at scale {i}"


# ------------------------------------------------------------------------------------------------
# large world coordinates


def test_relative_pose_float64_exact_far_from_origin_float32_is_not():
    """Why batches must be re-centred: in float32 a 6 km offset costs ~1e-3 m of relative translation."""
    ref, src = trajectory(2)
    far = [T.copy() for T in (ref, src)]
    for T in far:
        T[:3, 3] += FAR
    rel_true = np.linalg.inv(src) @ ref
    for dtype, tol in ((torch.float64, 1e-9), (torch.float32, None)):
        r, s = (torch.as_tensor(T, dtype=dtype) for T in far)
        rel = relative_pose(invert_pose(s), r).double().numpy()
        err = np.abs(rel[:3, 3] - rel_true[:3, 3]).max()
        if tol is not None:
            assert err < tol
        else:
            assert err > 1e-5, "float32 was expected to lose precision at km coordinates"


def test_model_far_from_origin_matches_near_origin_when_recentred(model):
    """The network only sees relative poses: a batch re-centred on the keyframe in float64 gives the
    near-origin output; the raw float32 far batch is measurably off (what re-centring prevents)."""
    ref, s1, s2 = trajectory(3)
    with torch.no_grad():
        near = model(_batch(ref, [s1, s2]))
        shifted = [T.copy() for T in (ref, s1, s2)]
        for T in shifted:
            T[:3, 3] += FAR
        origin = shifted[0][:3, 3].copy()
        recentred = [T.copy() for T in shifted]
        for T in recentred:
            T[:3, 3] -= origin
        rec = model(_batch(*[recentred[0], recentred[1:]]))
    a, b = near["depth_pred_s0_b1hw"], rec["depth_pred_s0_b1hw"]
    _check_depth(rec)
    # the re-centred keyframe sits at the origin, the near one at trajectory()[0]: same relative poses
    assert torch.allclose(a, b, rtol=1e-4, atol=1e-5), float((a - b).abs().max())


def test_online_estimator_invariant_to_world_offset(model):
    """The run's batch builder (pipeline/online.py) re-centres: identical depth 6 km away."""
    from monoprior.pipeline.online import OnlineConfig, OnlineDepthEstimator
    from monoprior.priors import get_prior

    poses = trajectory(6)
    preds = []
    for offset in (np.zeros(3), FAR):
        est = OnlineDepthEstimator(model, get_prior("none"), OnlineConfig(frames="all"))
        out = []
        for i, T in enumerate(poses):
            T2 = T.copy()
            T2[:3, 3] += offset
            p = est.feed(i, f"{i:06d}", render_color(T), K_SMALL, T2)
            if p is not None:
                out.append(p.depth_hw)
        preds.append(out)
    assert len(preds[0]) == len(preds[1]) >= 4
    for a, b in zip(*preds):
        assert np.all(np.isfinite(b))
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def test_training_batches_keep_relative_poses_exact_far_from_origin(tmp_path):
    from monoprior.io.readers import read_sequence
    from monoprior.training.data import TrainTuple, TupleDataset

    poses = write_dvmvs(tmp_path / "near", n=4)
    far_poses = []
    for T in poses:
        T2 = T.copy()
        T2[:3, 3] += FAR
        far_poses.append(T2)
    from monoprior.io.writers import write_dvmvs_poses

    write_dvmvs(tmp_path / "far", n=4)
    write_dvmvs_poses(tmp_path / "far", [f"{i:06d}" for i in range(4)], far_poses, K_SMALL)
    seq = read_sequence(tmp_path / "far")
    ds = TupleDataset([seq], [TrainTuple(0, 3, (2, 1))], 64, 64, sort_sources=False)
    s = ds[0]
    rel = (s["src_cam_T_world_bs44"][0].double() @ s["world_T_cam_b44"].double()).numpy()
    true = np.linalg.inv(far_poses[2]) @ far_poses[3]
    assert np.abs(rel[:3, 3] - true[:3, 3]).max() < 1e-5


# ------------------------------------------------------------------------------------------------
# degenerate motion and depth ranges


def test_zero_baseline_gives_finite_bounded_depth(model):
    ref = _pose(t=(0.1, 0.2, 0.3))
    with torch.no_grad():
        out = model(_batch(ref, [ref.copy(), ref.copy()]))
    _check_depth(out)
    near_dup = ref.copy()
    near_dup[0, 3] += 1e-9
    with torch.no_grad():
        _check_depth(model(_batch(ref, [near_dup, near_dup])))


def test_pure_rotation_gives_finite_bounded_depth(model):
    ref = _pose()
    with torch.no_grad():
        out = model(_batch(ref, [_pose(_rot_y(10.0)), _pose(_rot_y(-25.0))]))
    _check_depth(out)


def test_sources_behind_or_far_away_give_finite_depth(model):
    """A source 100 m away (no overlap) or facing the other way: scores are masked, depth stays finite."""
    ref = _pose()
    with torch.no_grad():
        _check_depth(model(_batch(ref, [_pose(t=(100.0, 0, 0)), _pose(_rot_y(180.0), (0, 0, 1.0))])))


@pytest.mark.parametrize("scale", [1e-3, 1e3])
def test_scene_outside_the_depth_planes_gives_finite_depth(model, scale):
    """Motion scaled so the true depths fall far outside [min_depth, max_depth]: no plane matches,
    the depth is still finite and positive."""
    ref, s1, s2 = trajectory(3)
    Ts = [T.copy() for T in (ref, s1, s2)]
    for T in Ts:
        T[:3, 3] *= scale
    with torch.no_grad():
        _check_depth(model(_batch(Ts[0], Ts[1:])))


@pytest.mark.parametrize("log_depth", [-30.0, 30.0])
def test_sigmoid_output_clamps_depth_that_would_leave_the_range(log_depth):
    """Decoder heads forced to a log depth of +-30 (exp: 1e-13 m or 1e13 m): ``depth_output="none"``
    passes it through (so the forcing does leave the range), ``"sigmoid"`` keeps every scale inside
    [min_depth, max_depth], at the bound the forcing pushes towards."""
    from dataclasses import replace

    ref, s1, s2 = trajectory(3)
    batch = _batch(ref, [s1, s2])
    depth = {}
    for mode in ("none", "sigmoid"):
        cfg = replace(TINY, depth_output=mode)
        torch.manual_seed(0)
        net = MPFModel(cfg).eval()
        with torch.no_grad():
            for head in net.depth_decoder.heads:
                head.weight.zero_()
                head.bias.fill_(log_depth)
            out = net(batch)
        _check_depth(out)
        depth[mode] = torch.cat([out[f"depth_pred_s{i}_b1hw"].flatten().double() for i in range(4)])
    lo, hi = TINY.min_depth, TINY.max_depth
    unclamped = depth["none"]
    assert (unclamped < 0.01 * lo).all() if log_depth < 0 else (unclamped > 100 * hi).all()
    clamped = depth["sigmoid"]
    assert float(clamped.min()) >= lo * (1 - 1e-5) and float(clamped.max()) <= hi * (1 + 1e-5)
    bound = lo if log_depth < 0 else hi
    assert torch.allclose(clamped, torch.full_like(clamped, bound), rtol=1e-4)


def test_nonfinite_values_never_reach_depth_files(model, tmp_path, monkeypatch):
    """A NaN pose is never used as a source or keyframe; NaN network output (forced here) becomes 0
    (= no depth) with a count in the online estimator, and the PNG writer never writes NaN."""
    from monoprior.pipeline.online import OnlineConfig, OnlineDepthEstimator
    from monoprior.io.images import read_depth, write_depth_png
    from monoprior.priors import get_prior

    poses = trajectory(4)
    bad = poses[1].copy()
    bad[0, 3] = np.nan
    est = OnlineDepthEstimator(model, get_prior("none"), OnlineConfig(frames="all"))
    preds = [est.feed(i, str(i), render_color(T), K_SMALL, T) for i, T in enumerate([poses[0], bad, poses[2], poses[3]])]
    preds = [p for p in preds if p is not None]
    assert preds and all(1 not in p.source_indices and p.index != 1 for p in preds)
    for p in preds:
        assert np.all(np.isfinite(p.depth_hw)) and np.all(p.depth_hw >= 0)

    forward = model.forward

    def nan_forward(batch, **kw):
        out = dict(forward(batch, **kw))
        d = out["depth_pred_s0_b1hw"].clone()
        d[..., :2, :] = float("nan")
        d[..., 2, :] = float("inf")
        out["depth_pred_s0_b1hw"] = d
        return out

    monkeypatch.setattr(model, "forward", nan_forward)
    est = OnlineDepthEstimator(model, get_prior("none"), OnlineConfig(frames="all"))
    preds = [est.feed(i, str(i), render_color(T), K_SMALL, T) for i, T in enumerate(poses)]
    preds = [p for p in preds if p is not None]
    assert preds
    for p in preds:
        w = p.depth_hw.shape[1]
        assert np.all(np.isfinite(p.depth_hw)) and np.all(p.depth_hw[:3] == 0) and p.nonfinite == 3 * w
    d = np.array([[np.nan, np.inf, -np.inf, -1.0], [0.0, 1e-4, 2.5, 1e9]], np.float32)
    write_depth_png(tmp_path / "d.png", d)
    back = read_depth(tmp_path / "d.png", 1000.0)
    assert np.isnan(back[0]).all() and np.isnan(back[1, :2]).all()  # 0 on disk = invalid
    assert back[1, 2] == pytest.approx(2.5) and back[1, 3] == pytest.approx(65.535)
    from PIL import Image

    raw = np.asarray(Image.open(tmp_path / "d.png"))
    assert raw.dtype == np.uint16 and raw[0].tolist() == [0, 0, 0, 0] and raw[1].tolist() == [0, 0, 2500, 65535]
