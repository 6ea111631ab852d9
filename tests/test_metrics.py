"""Depth, cost-volume and mesh metrics against hand-computed and analytic answers; tables."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
import trimesh

from monoprior.evaluation import (
    DepthMetricsAccumulator,
    DepthVisibility,
    MetricsAccumulator,
    VisibilityVolume,
    cost_volume_metrics,
    depth_metrics,
    downsample_gt,
    mesh_metrics,
    multiscale_cost_volume_metrics,
)
from monoprior.evaluation.tables import PUBLISHED_DEPTH, depth_table, mesh_table, results_markdown, write_results
from monoprior.geometry import log_depth_planes, resize_nearest

# ----------------------------------------------------------------------------------------- depth


def test_nearest_upsampling_indices():
    pred = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    up = resize_nearest(pred.double(), (4, 4))
    expected = torch.tensor([[1, 1, 2, 2], [1, 1, 2, 2], [3, 3, 4, 4], [3, 3, 4, 4]], dtype=torch.float64)
    assert torch.equal(up, expected)
    # non-integer ratio: source index floor(i * 3 / 4) = 0, 0, 1, 2
    row = resize_nearest(torch.tensor([[10.0, 20.0, 30.0]]).double(), (1, 4))
    assert row.tolist() == [[10.0, 10.0, 20.0, 30.0]]
    # 2x downsampling keeps the top-left pixel of each cell (not centre-aligned "nearest-exact")
    grid = np.arange(16, dtype=np.uint16).reshape(4, 4)
    assert resize_nearest(grid, (2, 2)).tolist() == [[0, 2], [8, 10]]


def test_resize_nearest_numpy_and_torch_agree_and_keep_type():
    rng = np.random.default_rng(0)
    a = rng.random((2, 1, 7, 9)).astype(np.float32)
    a[0, 0, 3, 4] = np.nan
    for hw in ((14, 18), (3, 4), (7, 20), (5, 9)):
        n = resize_nearest(a, hw)
        t = resize_nearest(torch.from_numpy(a), hw)
        assert isinstance(n, np.ndarray) and n.dtype == np.float32 and n.shape == (2, 1) + hw
        assert isinstance(t, torch.Tensor) and t.dtype == torch.float32
        np.testing.assert_array_equal(n, t.numpy())  # NaN in the same places, values copied
        assert set(np.unique(n[np.isfinite(n)])) <= set(np.unique(a[np.isfinite(a)]))
    mm = (rng.random((5, 6)) * 60000).astype(np.uint16)  # depth PNG values survive exactly
    up = resize_nearest(mm, (10, 12))
    assert up.dtype == np.uint16 and np.array_equal(up[::2, ::2], mm)
    assert resize_nearest(mm, (5, 6)) is mm


def test_depth_metrics_hand_computed_with_masking_and_upsampling():
    # prediction 2x2 -> GT 4x4 by nearest: each pred value covers one 2x2 quadrant
    pred = np.array([[1.0, 2.0], [4.0, 3.0]], np.float32)
    gt = np.array(
        [
            [1.0, 1.25, 2.0, np.nan],  # NaN invalid
            [0.4, 0.5, 2.5, 2.0],  # 0.4 and 0.5 are not > 0.5 m
            [4.0, 12.0, 3.0, 3.0],  # 12 m is not < 10 m
            [5.0, 0.0, 3.36, 1.7],  # 0 invalid
        ],
        np.float32,
    )
    # valid pairs (pred, gt): (1,1) (1,1.25) (2,2) (2,2.5) (2,2) (4,4) (4,5) (3,3) (3,3) (3,3.36) (3,1.7)
    p = np.array([1, 1, 2, 2, 2, 4, 4, 3, 3, 3, 3], np.float64)
    g = np.array([1, 1.25, 2, 2.5, 2, 4, 5, 3, 3, 3.36, 1.7], np.float32).astype(np.float64)
    m = depth_metrics(pred, gt)
    assert m["n_valid"] == 11
    assert m["abs_diff"] == pytest.approx(np.mean(np.abs(p - g)))
    # spelled out: |diff| = 0, .25, 0, .5, 0, 0, 1, 0, 0, .36, 1.3 -> 3.41 / 11
    assert m["abs_diff"] == pytest.approx(3.41 / 11)
    assert m["abs_rel"] == pytest.approx((0.25 / 1.25 + 0.5 / 2.5 + 1 / 5 + 0.36 / 3.36 + 1.3 / 1.7) / 11)
    assert m["sq_rel"] == pytest.approx((0.0625 / 1.25 + 0.25 / 2.5 + 1 / 5 + 0.1296 / 3.36 + 1.69 / 1.7) / 11)
    assert m["rmse"] == pytest.approx(math.sqrt((0.0625 + 0.25 + 1 + 0.1296 + 1.69) / 11))
    assert m["log_rmse"] == pytest.approx(math.sqrt(np.mean((np.log(p) - np.log(g)) ** 2)))
    # ratios: 1, 1.25, 1, 1.25, 1, 1, 1.25, 1, 1, 1.12, 1.76
    assert m["delta_105"] == pytest.approx(100 * 6 / 11)
    assert m["delta_110"] == pytest.approx(100 * 6 / 11)
    assert m["delta_125"] == pytest.approx(100 * 7 / 11)  # 1.25 itself is not < 1.25
    assert m["delta_125_2"] == pytest.approx(100 * 10 / 11)
    assert m["delta_125_3"] == pytest.approx(100.0)


def test_depth_metrics_no_valid_pixels_and_perfect():
    gt = np.full((4, 4), np.nan, np.float32)
    m = depth_metrics(np.ones((2, 2)), gt)
    assert m["n_valid"] == 0 and math.isnan(m["abs_rel"])
    gt = np.full((4, 6), 2.0, np.float32)
    m = depth_metrics(torch.full((1, 1, 2, 3), 2.0), gt)
    assert m["abs_diff"] == 0 and m["delta_105"] == 100.0


def test_accumulator_frame_and_scene_averages():
    acc = DepthMetricsAccumulator()
    gt = np.full((2, 2), 2.0, np.float32)
    acc.add_frame(np.full((2, 2), 2.2), gt, scene="a", frame_id="0")  # abs_diff .2
    acc.add_frame(np.full((2, 2), 2.4), gt, scene="a", frame_id="1")  # .4
    acc.add_frame(np.full((2, 2), 3.0), gt, scene="b", frame_id="0")  # 1.0
    acc.add_frame(np.ones((2, 2)), np.full((2, 2), np.nan), scene="b")  # skipped
    assert len(acc) == 3 and acc.skipped == 1
    assert acc.frame_average()["abs_diff"] == pytest.approx((0.2 + 0.4 + 1.0) / 3)
    assert acc.scene_average()["abs_diff"] == pytest.approx(((0.2 + 0.4) / 2 + 1.0) / 2)
    d = acc.to_dict()
    assert d["per_scene"]["a"]["abs_diff"] == pytest.approx(0.3)
    assert d["num_scenes"] == 2 and len(d["frames"]) == 3
    generic = MetricsAccumulator()
    generic.add({"x": 1.0}, "s")
    generic.add({"x": 3.0}, "s")
    assert generic.frame_average() == {"x": 2.0}


def test_training_metrics_are_the_protocol_and_skip_frames_without_gt():
    """Validation metrics in training are depth_metrics' (its mask: 0.5 < GT < 10 m, its keys), and a
    frame without valid GT is skipped and counted instead of turning the batch mean into NaN."""
    from monoprior.evaluation import DEPTH_METRIC_KEYS
    from monoprior.training.metrics import batch_depth_metrics

    g = torch.Generator().manual_seed(0)
    gt = 1.0 + 3.0 * torch.rand(3, 1, 8, 8, generator=g)
    gt[0, 0, :2] = 0.3  # below the protocol's 0.5 m: not counted
    gt[0, 0, 2, :4] = 12.0  # beyond 10 m: not counted
    gt[1] = 0.0  # no valid GT at all
    gt[2, 0, 0, 0] = float("nan")
    pred = 1.0 + 3.0 * torch.rand(3, 1, 4, 4, generator=g)  # half resolution: nearest-upsampled
    m = batch_depth_metrics(pred, gt)
    assert m.num_frames == 2 and m.num_skipped == 1
    assert set(m.metrics) == set(DEPTH_METRIC_KEYS)
    assert all(math.isfinite(v) for v in m.metrics.values())
    per = [depth_metrics(pred[i, 0], gt[i, 0]) for i in (0, 2)]
    for k in DEPTH_METRIC_KEYS:
        assert m.metrics[k] == pytest.approx((per[0][k] + per[1][k]) / 2, rel=1e-12), k
    # a batch with no valid GT: no metrics, all frames counted
    none = batch_depth_metrics(pred[1:2], gt[1:2])
    assert none.metrics == {} and none.num_frames == 0 and none.num_skipped == 1


def test_training_metrics_do_not_hide_errors(monkeypatch):
    """No silent fallback to another implementation when the protocol's function fails."""
    import monoprior.evaluation.depth as depth_mod
    from monoprior.training.metrics import batch_depth_metrics

    def broken(*a, **k):
        raise RuntimeError("protocol failed")

    monkeypatch.setattr(depth_mod, "depth_metrics", broken)
    with pytest.raises(RuntimeError, match="protocol failed"):
        batch_depth_metrics(torch.ones(1, 1, 4, 4), torch.ones(1, 1, 4, 4))


# ----------------------------------------------------------------------------------- cost volume


def _gt_and_planes(b=2, h=12, w=16, d=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    planes = log_depth_planes(0.25, 5.0, d)
    gt = torch.exp(math.log(0.3) + torch.rand(b, 1, h, w, generator=g) * math.log(4.5 / 0.3))
    k_star = (torch.log(planes)[None, :, None, None] - torch.log(gt)).abs().argmin(1)  # (B,H,W)
    return gt, planes, k_star


def test_rank_percentile_peaked_zero_random_half():
    gt, planes, k_star = _gt_and_planes(h=24, w=32)
    d = planes.numel()
    k = torch.arange(d)[None, :, None, None]
    peaked = -(k - k_star[:, None]).abs().float()  # maximum exactly at the GT plane
    m = cost_volume_metrics(peaked, planes, gt)
    assert m["rank_percentile"] == 0.0
    assert m["n_valid"] == gt.numel()
    rnd = torch.randn(2, d, 24, 32, generator=torch.Generator().manual_seed(1))
    m = cost_volume_metrics(rnd, planes, gt)
    assert abs(m["rank_percentile"] - 0.5) < 0.03
    # ties count half: a constant volume sits at exactly 0.5
    assert cost_volume_metrics(torch.zeros(2, d, 24, 32), planes, gt)["rank_percentile"] == pytest.approx(0.5)
    # the worst volume (GT plane lowest) scores 1
    assert cost_volume_metrics(-peaked, planes, gt)["rank_percentile"] == pytest.approx(1.0)


def test_depth_margin_and_quadfit_analytic():
    gt, planes, k_star = _gt_and_planes(b=1, h=6, w=7)
    d = planes.numel()
    k = torch.arange(d)[None, :, None, None].float()
    one_hot = 50.0 * (k == k_star[:, None]).float()
    m = cost_volume_metrics(one_hot, planes, gt)
    assert m["depth_margin"] == pytest.approx(1.0, abs=1e-6)
    assert m["depth_margin_soft"] == pytest.approx(1.0, abs=1e-6)
    # a parabola in log-depth index space peaking at the GT's continuous index: exact sub-plane fit
    kc = (torch.log(gt) - math.log(0.25)) / math.log(5.0 / 0.25) * (d - 1)
    parabola = -((k - kc) ** 2)
    m = cost_volume_metrics(parabola, planes, gt)
    assert m["quadfit_mae"] < 1e-4
    assert m["rank_percentile"] < 1.0 / (d - 1) + 1e-6
    # a flat-topped (uninformative) volume has a strongly negative margin
    m_far = cost_volume_metrics(50.0 * (k == (k_star[:, None] + d // 2) % d).float(), planes, gt)
    assert m_far["depth_margin"] == pytest.approx(-1.0, abs=1e-6)


def test_cost_volume_invalid_gt_and_range():
    planes = log_depth_planes(0.25, 5.0, 8)
    gt = torch.tensor([[[[np.nan, 0.1], [7.0, 1.0]]]])  # only 1.0 m is valid
    m = cost_volume_metrics(torch.randn(1, 8, 2, 2), planes, gt)
    assert m["n_valid"] == 1


def test_multiscale_before_after():
    b, d, h, w = 1, 64, 24, 32
    planes = log_depth_planes(0.25, 5.0, d)
    gt = torch.full((b, 1, 2 * h, 2 * w), 1.7)  # GT at twice the volume's resolution
    k_star = int((torch.log(planes) - math.log(1.7)).abs().argmin())
    k = torch.arange(d)[None, :, None, None].float()
    after = -(k - k_star).abs().expand(b, d, h, w).clone()
    before = torch.randn(b, d, h, w, generator=torch.Generator().manual_seed(0))
    out = {"cost_volume_bdhw": before, "fused_cost_volume_bdhw": after,
           "depth_planes_bdhw": planes[None, :, None, None].expand(b, d, h, w)}
    res = multiscale_cost_volume_metrics(out, gt)
    assert set(res["after"]) == {"32x24", "16x12", "8x6"}
    for r in res["after"].values():
        assert r["rank_percentile"] == 0.0
    assert res["before"]["32x24"]["rank_percentile"] > 0.3


def test_downsample_gt_modes():
    gt = torch.tensor([[[[1.0, 2.0, 5.0, np.nan], [3.0, 4.0, np.nan, np.nan]]]])
    assert downsample_gt(gt, (1, 2), "min").flatten().tolist() == [1.0, 5.0]
    med = downsample_gt(gt, (1, 2), "median").flatten().tolist()
    assert med[0] in (2.0, 3.0) and med[1] == 5.0  # torch's lower median for even counts
    assert downsample_gt(gt, (1, 2), "nearest").flatten().tolist() == [1.0, 5.0]
    full_nan = torch.full((1, 1, 2, 2), float("nan"))
    assert torch.isnan(downsample_gt(full_nan, (1, 1), "min")).all()


# ------------------------------------------------------------------------------------------ mesh


def _plane(z: float, size: float = 1.0, n: int = 20) -> trimesh.Trimesh:
    xs = np.linspace(0, size, n)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    v = np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], 1)
    f = []
    for i in range(n - 1):
        for j in range(n - 1):
            a = i * n + j
            f += [[a, a + n, a + 1], [a + 1, a + n, a + n + 1]]
    return trimesh.Trimesh(v, np.array(f), process=False)


def test_mesh_metrics_offset_planes():
    pred, gt = _plane(0.03), _plane(0.0, n=60)
    m = mesh_metrics(pred, gt, threshold=0.05, num_samples=20_000)
    # GT points are the GT vertices (grid spacing 1/59 m) -> distances slightly above 3 cm
    assert 0.03 <= m["acc"] < 0.031 and 0.03 <= m["comp"] < 0.031
    assert m["chamfer"] == pytest.approx((m["acc"] + m["comp"]) / 2)
    assert m["precision"] == 1.0 and m["recall"] == 1.0 and m["fscore"] == 1.0
    m2 = mesh_metrics(pred, gt, threshold=0.02, num_samples=20_000)
    assert m2["fscore"] == 0.0
    # far-away prediction: distances clamp at max_dist
    far = mesh_metrics(_plane(5.0), gt, num_samples=5000)
    assert far["acc"] == pytest.approx(1.0) and far["comp"] == pytest.approx(1.0)


def test_mesh_metrics_visibility_and_empty():
    # prediction = GT plane plus a far blob outside the visible region
    gt = _plane(0.0, n=40)
    blob = _plane(0.5)
    blob.vertices[:, 0] += 2.0
    pred = trimesh.util.concatenate([_plane(0.0), blob])
    no_mask = mesh_metrics(pred, gt, num_samples=20_000)
    grid = np.zeros((40, 10, 10), np.float32)
    grid[:15] = 1.0  # visible for x < 1.4 m (grid index = 10 * x)
    vis = VisibilityVolume(grid, np.diag([10.0, 10.0, 10.0, 1.0]), threshold=0.5)
    masked = mesh_metrics(pred, gt, num_samples=20_000, visibility=vis)
    assert no_mask["acc"] > 0.1 and masked["acc"] < 0.01
    assert masked["comp"] == pytest.approx(no_mask["comp"])  # completeness ignores visibility
    empty = trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), int))
    e = mesh_metrics(empty, gt)
    assert e["acc"] == 1.0 and e["recall"] == 0.0 and e["fscore"] == 0.0 and e["precision"] == 1.0
    # a mask under which nothing predicted is visible is an error, not a silent switch to all points
    nothing = VisibilityVolume(np.zeros((40, 10, 10), np.float32), np.diag([10.0, 10.0, 10.0, 1.0]))
    with pytest.raises(ValueError, match="no predicted point is visible"):
        mesh_metrics(pred, gt, num_samples=2000, visibility=nothing)
    with pytest.raises(ValueError, match="flags"):
        mesh_metrics(pred, gt, num_samples=2000, visibility=lambda p: np.ones(3, bool))


def test_depth_visibility_sees_the_free_space_and_a_margin_behind_the_gt_only():
    """A camera at the origin looking down +z at a wall 2 m away (GT depth 2 m, a hole in one
    pixel): visible = in the view, on a pixel with GT, no further than 0.3 m behind the wall."""
    K = np.array([[50.0, 0, 15.5], [0, 50.0, 11.5], [0, 0, 1]])
    depth = np.full((24, 32), 2.0, np.float32)
    depth[5, 7] = 0.0  # a GT hole
    vis = DepthVisibility()
    vis.add(depth, K, np.eye(4))

    def at(u, v, z):  # the point that projects onto pixel (u, v) at camera depth z
        return [(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z]

    pts = np.array([at(3, 4, 2.0), at(3, 4, 1.0), at(3, 4, 2.29), at(3, 4, 2.31), at(3, 4, -1.0),
                    at(7, 5, 2.0), at(40, 4, 2.0), at(31.49, 23.49, 2.0), at(31.51, 4, 2.0), at(-0.49, 4, 2.0)])
    assert vis(pts).tolist() == [True, True, True, False, False, False, False, True, False, True]
    # a second view that sees behind the wall makes those points visible; the original mask is a subset
    behind = DepthVisibility()
    behind.add(depth, K, np.eye(4))
    T = np.eye(4)
    T[2, 3] = -1.0  # a camera 1 m further back that sees 4 m deep (through a window in the wall)
    behind.add(np.full((24, 32), 4.0, np.float32), K, T)
    v2 = behind(pts)
    assert v2[3] and (v2 | ~vis(pts)).all()
    # GT outside the depth protocol's range (0.5 < d < 10 m) sees nothing
    far = DepthVisibility()
    far.add(np.full((24, 32), 12.0, np.float32), K, np.eye(4))
    assert not far(pts).any()


def test_masked_metrics_carry_the_unmasked_ones_from_the_same_samples():
    gt = _plane(0.0, n=40)
    blob = _plane(0.5)
    blob.vertices[:, 0] += 2.0
    pred = trimesh.util.concatenate([_plane(0.0), blob])
    grid = np.zeros((40, 10, 10), np.float32)
    grid[:15] = 1.0
    vis = VisibilityVolume(grid, np.diag([10.0, 10.0, 10.0, 1.0]), threshold=0.5)
    both = mesh_metrics(pred, gt, num_samples=20_000, visibility=vis, visible_also=True)
    alone = mesh_metrics(pred, gt, num_samples=20_000, visibility=vis)
    plain = mesh_metrics(pred, gt, num_samples=20_000)
    keys = ("acc", "comp", "chamfer", "precision", "recall", "fscore")
    assert {k: both[k] for k in plain} == plain  # every point scored, as without a mask
    assert {k: both["visible"][k] for k in keys} == {k: alone[k] for k in keys}  # the masked metrics beside
    assert both["visible"]["num_points"] == alone["num_visible_pred_points"] < both["num_pred_points"]
    assert both["precision"] < 0.7 < both["visible"]["precision"]
    nothing = VisibilityVolume(np.zeros((40, 10, 10), np.float32), np.diag([10.0, 10.0, 10.0, 1.0]))
    none_seen = mesh_metrics(pred, gt, num_samples=20_000, visibility=nothing, visible_also=True)
    assert "visible" not in none_seen and {k: none_seen[k] for k in plain} == plain


# ---------------------------------------------------------------------------------------- tables


def test_tables_and_results_files(tmp_path):
    ours = {"MPF": {"abs_diff": 0.08, "abs_rel": 0.04, "sq_rel": 0.012, "delta_105": 75.0, "delta_125": 98.0,
                    "rmse": float("nan")}}
    md = depth_table(ours, "ScanNetV2")
    sr = next(r for r in PUBLISHED_DEPTH["scannet"] if r["method"] == "SimpleRecon (as in DT)")
    assert "| SimpleRecon (as in DT) | 0.0873 | 0.0430 | 0.0128 | 74.11 | 98.05 |" in md
    assert sr["abs_diff"] == 0.0873
    assert "| **MPF (ours)** | 0.0800 | 0.0400 | 0.0120 | 75.00 | 98.00 |" in md
    assert "SimpleRecon" not in depth_table(ours, "tum")
    mt = mesh_table({"MPF": {"acc": 0.05, "comp": 0.06, "chamfer": 0.055, "precision": 0.7, "recall": 0.6,
                             "fscore": 0.65}}, "scannet")
    assert "| **MPF (ours)** | 5.00 | 6.00 | 5.50 | 0.700 | 0.600 | 0.650 |" in mt and "VoRTX" in mt
    results = {"dataset": "scannet", "depth": ours,
               "cost_volume": {"before": {"128x96": {"rank_percentile": 0.3}}, "after": {"128x96": {"rank_percentile": 0.05}}}}
    write_results(tmp_path, results)
    j = json.loads((tmp_path / "results.json").read_text())
    assert j["depth"]["MPF"]["rmse"] is None  # NaN -> null
    text = (tmp_path / "results.md").read_text()
    assert "Cost-volume" in text and "0.354" in text and text == results_markdown(results)


def test_multiscale_metrics_on_model_outputs():
    """The model's outputs feed the Table 7 metrics directly (tiny random model)."""
    from monoprior.geometry import invert_pose
    from monoprior.model import MPFModel, ModelConfig

    cfg = ModelConfig(name="tiny", image_width=96, image_height=64, num_sources=2, num_depth_planes=8,
                      image_encoder="resnet18", matching_stem_channels=16, matching_mlp_hidden=(8, 8),
                      cv_encoder_channels=(8, 16, 16, 16), decoder_channels=(8, 8, 8, 8), confidencer_channels=8)
    torch.manual_seed(0)
    H, W, S = 64, 96, 2
    K = torch.tensor([[[0.9 * W, 0, W / 2 - 0.5, 0], [0, 0.9 * W, H / 2 - 0.5, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]])
    wTc = torch.eye(4)[None].clone()
    src = wTc[:, None].repeat(1, S, 1, 1)
    src[:, :, 0, 3] += torch.tensor([-0.1, -0.2])
    batch = dict(image_b3hw=torch.rand(1, 3, H, W), src_images_bs3hw=torch.rand(1, S, 3, H, W), K_b44=K,
                 src_K_bs44=K[:, None].repeat(1, S, 1, 1), world_T_cam_b44=wTc, cam_T_world_b44=invert_pose(wTc),
                 src_world_T_cam_bs44=src, src_cam_T_world_bs44=invert_pose(src),
                 prior_depth_b1hw=torch.full((1, 1, H, W), 2.0), prior_normals_b3hw=torch.zeros(1, 3, H, W),
                 prior_confidence_b2hw=torch.zeros(1, 2, H, W))
    batch["prior_normals_b3hw"][:, 2] = -1.0
    with torch.no_grad():
        out = MPFModel(cfg).eval()(batch)
    gt = torch.full((1, 1, H, W), 2.0)
    res = multiscale_cost_volume_metrics(out, gt)
    assert set(res) == {"before", "after"}
    assert set(res["before"]) == {"24x16", "12x8", "6x4"}
    for stage in res.values():
        for r in stage.values():
            assert r["n_valid"] > 0 and 0.0 <= r["rank_percentile"] <= 1.0 and math.isfinite(r["quadfit_mae"])


def test_cost_volume_gt_is_taken_at_the_cells_centres():
    """The cost-volume metrics' default GT downsampling is centred on each cell: the cell median for
    integer factors (nearest would take the top-left pixel, 1.5 px off at 1/4), the pixel nearest to
    the centre otherwise (e.g. 160x120 GT against a 64x48 volume)."""
    import torch

    from monoprior.evaluation.cost_volume import downsample_gt

    u = torch.arange(8, dtype=torch.float32).repeat(8, 1)[None, None] + 1  # depth = column + 1
    c = downsample_gt(u, (2, 2))[0, 0, 0]
    # a median of the cell's middle columns (torch takes the lower of the two): centres 2.5 and 6.5
    assert 2.0 <= c[0] <= 3.0 and 6.0 <= c[1] <= 7.0
    assert torch.allclose(downsample_gt(u, (2, 2), "nearest")[0, 0, 0], torch.tensor([1.0, 5.0]))
    g = torch.arange(10, dtype=torch.float32).repeat(10, 1)[None, None]
    c = downsample_gt(g, (4, 4))  # factor 2.5: the pixel nearest to each cell centre, 1.25 + 2.5 i
    assert c[0, 0, 0].tolist() == [1.0, 3.0, 6.0, 8.0]


def test_depth_visibility_on_real_kinect_frames_sees_the_gt_mesh_and_not_behind_it(shared_data):
    """TUM fr1_xyz, 6 frames 0.5 s apart: the mesh fused from their GT depth lies where that depth
    sees (its vertices are visible), the same surface pushed 0.5 m away from the cameras is not
    (mostly: it is hidden behind the GT), and pulled 0.5 m towards them it is (free space in front of GT)."""
    from monoprior.evaluation.protocol import GTReference
    from monoprior.io.readers import read_sequence

    p = shared_data / "tum" / "rgbd_dataset_freiburg1_xyz"
    if not p.is_dir():
        pytest.skip(f"real data not available: {p}")
    seq = read_sequence(p, max_frames=90)
    ref = GTReference(3.0, "cpu", voxel_size=0.04)
    for rec in seq.records[::15]:
        ref.integrate(rec, seq.load_depth(rec))
    mesh = ref.extract_mesh()
    v = np.asarray(mesh.vertices)
    assert len(ref.visibility) == 6 and len(v) > 2000
    centre = np.mean([r.world_T_cam[:3, 3] for r in seq.records[::15]], axis=0)
    away = (v - centre) / np.linalg.norm(v - centre, axis=1, keepdims=True)
    seen, behind, front = (ref.visibility(v + s * away).mean() for s in (0.0, 0.5, -0.5))
    # measured 0.994 / 0.287 / 0.988: a pushed-back point stays visible only where some view sees
    # further (the room behind the desk), i.e. it lies in free space there
    assert seen > 0.95 and behind < 0.4 and front > 0.9


def test_scale_ratio_and_spread():
    """A prediction off by a known factor has that per-frame scale ratio; the spread is the MAD."""
    from monoprior.evaluation.depth import depth_metrics, scale_spread

    rng = np.random.default_rng(0)
    gt = rng.uniform(1.0, 4.0, (24, 32)).astype(np.float32)
    assert depth_metrics(gt / 1.2, gt)["scale_ratio"] == pytest.approx(1.2, rel=1e-5)
    assert depth_metrics(gt, gt)["scale_ratio"] == pytest.approx(1.0)
    s = scale_spread([1.0, 1.1, 0.9, 1.05, float("nan")])
    assert s["scale_ratio_median"] == pytest.approx(1.025)
    assert s["scale_ratio_mad"] == pytest.approx(0.05)
    assert scale_spread([float("nan")]) == {}
