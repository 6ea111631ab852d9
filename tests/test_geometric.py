"""The training-free geometric estimator (monoprior.model.geometric) and `monoprior run --model geometric`."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from monoprior.geometry import (box_mean, box_sum_valid, invert_intrinsics, invert_pose, log_depth_planes, plane_sweep_grid,
                                project_plane_points, sample_at_pixels)
from monoprior.model.geometric import GeometricConfig, GeometricDepthModel, pushpull_fill
from monoprior.synthetic import Material, PointLight, Renderer, Scene, make_texture
from monoprior.synthetic.primitives import Rect

W, H = 256, 192  # model input; matching and output at 128x96
K_IN = np.array([[200.0, 0, 127.5], [0, 200.0, 95.5], [0, 0, 1]])
CFG = GeometricConfig(num_sources=4)


def _look_at_z(centre) -> np.ndarray:
    """Camera-to-world with OpenCV axes equal to the world's (looking along +z)."""
    T = np.eye(4)
    T[:3, 3] = centre
    return T


def _plane_scene(normal_yaw_deg: float = 0.0, depth: float = 2.0, plain_half: bool = False) -> Scene:
    """A large textured rectangle ``depth`` metres in front of the origin, turned about the vertical
    (y) axis by ``normal_yaw_deg``; with ``plain_half``, its right half is a second, textureless one."""
    rng = np.random.default_rng(3)
    a = math.radians(normal_yaw_deg)
    e1 = np.array([math.cos(a), 0.0, -math.sin(a)])  # in-plane horizontal direction
    e2 = np.array([0.0, 1.0, 0.0])
    mats = [Material(make_texture("noise", rng, 256), texel_size=0.004, kind="noise")]
    centre = np.array([0.0, 0.0, depth])
    if not plain_half:
        prims = [Rect(material=0, centre=centre, e1=e1, e2=e2, half=(6.0, 6.0))]
    else:
        mats.append(Material(np.full((8, 8, 3), 0.6, np.float32), texel_size=0.1, kind="plain"))
        prims = [Rect(material=0, centre=centre - 3.0 * e1, e1=e1, e2=e2, half=(3.0, 6.0)),
                 Rect(material=1, centre=centre + 3.0 * e1, e1=e1, e2=e2, half=(3.0, 6.0))]
    return Scene(primitives=prims, materials=mats, light=PointLight(np.array([0.0, -1.0, 0.0]), 1.0, 0.05), ambient=0.4,
                 footprint=[], height=3.0)


def _batch(scene: Scene, num_sources: int = 4, baseline: float = 0.12):
    """Keyframe at the origin, sources on a small circle around it (all looking along +z)."""
    r = Renderer(scene)
    ref = r.render(K_IN, _look_at_z([0, 0, 0]), W, H)
    angles = np.linspace(0, 2 * np.pi, num_sources, endpoint=False)
    srcs = [_look_at_z([baseline * math.cos(t), 0.5 * baseline * math.sin(t), 0.02 * k]) for k, t in enumerate(angles)]
    src_img = [r.render(K_IN, T, W, H).image for T in srcs]
    img = lambda a: torch.from_numpy(a).permute(2, 0, 1).float()[None] / 255.0  # noqa: E731
    K4 = torch.eye(4)
    K4[:3, :3] = torch.as_tensor(K_IN, dtype=torch.float32)
    src_T = torch.as_tensor(np.stack(srcs), dtype=torch.float32)[None]
    T0 = torch.eye(4)[None]
    batch = {
        "image_b3hw": img(ref.image), "src_images_bs3hw": torch.cat([img(a) for a in src_img])[None],
        "K_b44": K4[None], "src_K_bs44": K4[None, None].expand(1, num_sources, 4, 4).clone(),
        "world_T_cam_b44": T0, "cam_T_world_b44": T0, "src_world_T_cam_bs44": src_T, "src_cam_T_world_bs44": invert_pose(src_T),
    }
    gt = torch.from_numpy(ref.depth)[None, None]
    gt_s0 = F.interpolate(gt, size=(H // 2, W // 2), mode="area")  # GT at the output grid (the planes are smooth)
    return batch, gt_s0


def _rel_err(pred_b1hw, gt_b1hw, mask=None):
    m = torch.isfinite(gt_b1hw) & (pred_b1hw > 0)
    if mask is not None:
        m &= mask
    return ((pred_b1hw - gt_b1hw).abs() / gt_b1hw)[m]


@torch.no_grad()
def _run(batch, cfg=CFG):
    return GeometricDepthModel(cfg)(batch)


# ------------------------------------------------------------------------------ building blocks
def test_box_mean_equals_avg_pool_with_border_counts():
    x = torch.rand(2, 3, 17, 23, dtype=torch.float64)
    for k in (3, 5, 9):
        ref = F.avg_pool2d(x, k, stride=1, padding=k // 2, count_include_pad=False)
        assert torch.allclose(box_mean(x, k), ref, atol=1e-12)


def test_box_sum_valid_equals_avg_pool_over_the_boxes_inside_and_refuses_a_box_too_big():
    x = torch.rand(2, 3, 17, 23, dtype=torch.float64)
    for k in (1, 2, 3, 5, 9):
        ref = F.avg_pool2d(x, k, stride=1) * k * k
        assert box_sum_valid(x, k).shape == ref.shape == (2, 3, 18 - k, 24 - k)
        assert torch.allclose(box_sum_valid(x, k), ref, atol=1e-12)
    g = torch.rand(1, 1, 6, 6, requires_grad=True)  # the gradient of a box sum counts the boxes each pixel is in
    box_sum_valid(g, 3).sum().backward()
    assert g.grad[0, 0, 0, 0] == 1 and g.grad[0, 0, 0, 2] == 3 and g.grad[0, 0, 2, 3] == 9
    with pytest.raises(ValueError, match="does not fit"):
        box_sum_valid(x, 24)


def test_plane_sweep_grid_matches_project_plane_points():
    g = torch.Generator().manual_seed(0)
    S, D, h, w = 3, 6, 20, 28
    K = torch.tensor([[30.0, 0, 13.5, 0], [0, 31, 9.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]]).expand(S, 4, 4)
    T = torch.eye(4).repeat(S, 1, 1)
    T[:, :3, 3] = torch.randn(S, 3, generator=g) * 0.2
    c, s = math.cos(0.1), math.sin(0.1)
    T[:, :3, :3] = torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    depths = log_depth_planes(0.5, 5.0, D)[None].expand(S, D)
    grid, z = plane_sweep_grid(depths, invert_intrinsics(K), K, T, h, w)
    pix, z_ref = project_plane_points(depths, invert_intrinsics(K), K, T, h, w)
    feats = torch.rand(S, 2, h, w, generator=g)
    want, inside = sample_at_pixels(feats, pix.permute(0, 2, 1, 3, 4).reshape(S, 2, D * h, w))
    got = F.grid_sample(feats, grid.reshape(S, D * h, w, 2), align_corners=False)
    assert torch.allclose(got, want, atol=1e-4)
    assert torch.allclose(z, z_ref[:, :, 0], atol=1e-5)
    assert torch.equal(grid.abs().amax(-1).reshape(S, D * h, w) <= 1, inside[:, 0])


def test_pushpull_fill_keeps_values_and_fills_from_the_nearest_cell():
    v = torch.zeros(1, 1, 8, 8)
    m = torch.zeros(1, 1, 8, 8, dtype=torch.bool)
    v[..., :4, :4], m[..., :4, :4] = 2.0, True  # top-left quadrant known, value 2
    v[..., 6, 7], m[..., 6, 7] = 5.0, True  # one sample in the bottom-right quadrant
    out = pushpull_fill(v, m)
    assert torch.equal(out[m], v[m])
    assert torch.allclose(out[..., 4:, 4:], torch.full((4, 4), 5.0))  # its own quadrant's only sample
    assert torch.allclose(out[..., :4, 4:], torch.full((4, 4), (16 * 2.0 + 5.0) / 17))  # the whole image's mean
    assert not pushpull_fill(v, torch.zeros_like(m)).any()  # nothing known: nothing filled


def test_config_validation():
    with pytest.raises(ValueError, match="fill"):
        GeometricConfig(fill="zeros")
    with pytest.raises(ValueError, match="zncc_window"):
        GeometricConfig(zncc_window=4)
    with pytest.raises(ValueError, match="multiples of 16"):
        GeometricConfig(image_width=250)


# ------------------------------------------------------------------------------ planes
def test_recovers_a_textured_fronto_parallel_plane():
    batch, gt = _batch(_plane_scene(0.0, depth=2.0))
    out = _run(batch)
    keep = out["match_mask_b1hw"] > 0.5
    assert keep.float().mean() > 0.6  # a textured plane seen by every source: most pixels match
    err = _rel_err(out["matched_depth_b1hw"], gt, keep)
    assert err.median() < 0.01 and err.mean() < 0.02
    assert out["depth_pred_s0_b1hw"].shape == (1, 1, H // 2, W // 2)
    assert out["depth_pred_s3_b1hw"].shape == (1, 1, H // 16, W // 16)
    assert _rel_err(out["depth_pred_s0_b1hw"], gt).median() < 0.01
    assert torch.isnan(out["prior_scale_b"]).all()  # no prior in the batch


def test_recovers_a_slanted_plane():
    batch, gt = _batch(_plane_scene(35.0, depth=2.0))
    assert (gt.amax() / gt[torch.isfinite(gt)].amin()) > 1.4  # really slanted: depth varies by > 40 %
    out = _run(batch)
    keep = out["match_mask_b1hw"] > 0.5
    assert keep.float().mean() > 0.5
    err = _rel_err(out["matched_depth_b1hw"], gt, keep)
    assert err.median() < 0.015 and err.mean() < 0.03


def test_subplane_refinement_beats_the_plane_spacing():
    # a plane half-way (in log depth) between two planes: the winning plane is off by half a spacing
    planes = log_depth_planes(CFG.min_depth, CFG.max_depth, CFG.num_depth_planes)
    k = 18
    depth = float(torch.sqrt(planes[k] * planes[k + 1]))
    half_spacing = 0.5 * math.log(float(planes[k + 1] / planes[k]))  # about 5 % for 32 planes over 0.25-5 m
    batch, gt = _batch(_plane_scene(0.0, depth=depth))
    out = _run(batch)
    keep = out["match_mask_b1hw"] > 0.5
    wta = planes[out["cost_volume_bdhw"].argmax(1, keepdim=True)]
    wta_err = _rel_err(wta, gt, keep).median()
    ref_err = _rel_err(out["matched_depth_b1hw"], gt, keep).median()
    assert wta_err > 0.8 * half_spacing  # the planes alone cannot do better
    assert ref_err < 0.25 * half_spacing


def test_holes_are_filled_from_the_prior_at_the_matches_scale():
    batch, gt = _batch(_plane_scene(0.0, depth=2.0, plain_half=True))
    wrong_scale = 0.6
    batch["prior_depth_b1hw"] = torch.nan_to_num(F.interpolate(gt, size=(H, W), mode="nearest") * wrong_scale, nan=0.0)
    out = _run(batch)
    keep = out["match_mask_b1hw"] > 0.5
    holes = ~keep & torch.isfinite(gt)
    assert keep.float().mean() > 0.3 and holes.float().mean() > 0.3  # the plain half does not match
    assert abs(float(out["prior_scale_b"][0]) * wrong_scale - 1.0) < 0.01  # the prior's scale, from the matches
    assert _rel_err(out["depth_pred_s0_b1hw"], gt, holes).median() < 0.01  # holes at the matched scale
    # the prior alone would be off by its scale there; with a prior at the right scale, the scale is 1
    batch["prior_depth_b1hw"] = batch["prior_depth_b1hw"] / wrong_scale
    assert abs(float(_run(batch)["prior_scale_b"][0]) - 1.0) < 0.01


def test_fill_holes_scale_rule_and_no_prior_rules():
    m = GeometricDepthModel(GeometricConfig(min_scale_pixels=10))
    truth = torch.linspace(1.0, 3.0, 64).view(1, 1, 8, 8)
    keep = torch.zeros(1, 1, 8, 8, dtype=torch.bool)
    keep[..., :, :3] = True
    depth, scale = m.fill_holes(truth, keep, truth / 2.5)
    assert torch.allclose(scale, torch.tensor([2.5])) and torch.allclose(depth, truth)
    _, scale = m.fill_holes(truth, keep & False, truth / 2.5)  # too few matches: the prior as it is
    assert torch.allclose(scale, torch.tensor([1.0]))
    depth, _ = m.fill_holes(truth, keep)  # no prior: push-pull from the matches
    assert (depth > 0).all() and torch.equal(depth[keep], truth[keep])
    depth, _ = GeometricDepthModel(GeometricConfig(fill="none")).fill_holes(truth, keep)
    assert torch.equal(depth > 0, keep)


# ------------------------------------------------------------------------------ end to end
def test_online_estimator_drop_in_caches_grey_features():
    from monoprior.pipeline.online import OnlineConfig, OnlineDepthEstimator
    from monoprior.priors import get_prior
    from monoprior.synthetic import sample

    seq = sample()
    est = OnlineDepthEstimator(GeometricDepthModel(CFG), get_prior("none"), OnlineConfig(frames="all"))
    preds = []
    used = set()
    for i in range(12):
        fr = seq[i]
        p = est.feed(i, fr.frame_id, fr.image, fr.K_color, fr.world_T_cam)
        if p is not None:
            preds.append((p, fr.depth))
            used |= {i, *p.source_indices}
    assert preds and est.features_computed == len(used)  # once per frame, never per keyframe
    p, gt = preds[-1]
    assert p.depth_hw.shape == (H // 2, W // 2) and (p.depth_hw > 0).all()


def test_monoprior_run_model_geometric_end_to_end(tmp_path):
    from monoprior.cli.main import main
    from monoprior.synthetic import sample

    seq = tmp_path / "seq"
    sample(seq)
    out = tmp_path / "out"
    rc = main(["run", str(seq), "--out", str(out), "--model", "geometric", "--max-frames", "16", "--no-progress",
               "--frames", "all"])
    assert rc == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["model"] == "geometric" and metrics["untrained"] is False
    assert metrics["prediction_coverage"] > 0.99  # holes filled (push-pull: no prior given)
    assert metrics["depth"]["prediction"]["abs_rel"] < 0.25
    run = json.loads((out / "run.json").read_text())
    assert run["fingerprint"]["model_config"]["name"] == "geometric" and run["fingerprint"]["weights"] == "none (geometric)"
    assert "geometric" in (out / "report.html").read_text() and (out / "mesh.ply").is_file()
    frames = json.loads((out / "frames.json").read_text())["frames"]
    assert frames and all("model" in e["timings"] for e in frames)


def test_run_model_geometric_refuses_weights(tmp_path):
    from monoprior.pipeline import RunConfig, run_job
    from monoprior.io.errors import InputError
    from monoprior.synthetic import sample

    seq = tmp_path / "seq"
    sample(seq)
    with pytest.raises(InputError, match="no --weights"):
        run_job(RunConfig.from_options(str(seq), str(tmp_path / "out"), model="geometric", weights="mpf-lite-fastdepth",
                                           progress=False))


def test_local_prior_scale_follows_a_prior_whose_error_varies_across_the_image():
    truth = torch.full((1, 1, 48, 64), 2.0)
    ramp = torch.linspace(0.7, 1.3, 64).view(1, 1, 1, 64).expand(1, 1, 48, 64)
    prior = truth * ramp  # off by -30 % on the left to +30 % on the right
    keep = torch.zeros(1, 1, 48, 64, dtype=torch.bool)
    keep[..., ::4, ::4] = True  # sparse matches everywhere
    keep[..., 20:28, :] = False  # and a band of holes
    holes = ~keep
    err = {}
    for mode in ("frame", "local"):
        d, _ = GeometricDepthModel(GeometricConfig(prior_scale=mode, min_scale_pixels=10)).fill_holes(truth, keep, prior)
        err[mode] = float(((d - truth).abs() / truth)[holes].mean())
    assert err["frame"] > 0.1  # one scale cannot undo a ramp
    assert err["local"] < 0.5 * err["frame"]  # (shrunk towards the frame scale where matches are few)


def test_geometric_config_from_dict_round_trip_and_rejections():
    from monoprior.model import config_to_dict
    from monoprior.model.geometric import geometric_config_from_dict

    cfg = GeometricConfig(fill="none", min_score=0.5, guided_eps=1)
    assert geometric_config_from_dict(config_to_dict(cfg)) == cfg
    with pytest.raises(ValueError, match=r"geometric\.zncc: unknown key"):
        geometric_config_from_dict({"zncc": 5})
    with pytest.raises(ValueError, match=r"geometric\.zncc_window: expected a whole number, got 5\.5"):
        geometric_config_from_dict({"zncc_window": 5.5})


def test_benchmark_compare_times_both_in_one_run(capsys):
    from monoprior.cli.main import main

    assert main(["benchmark", "--model", "geometric", "--compare", "--repeats", "1", "--warmup", "1", "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    geo, net = res["geometric"], res["network"]
    assert geo["config"] == "geometric" and net["config"] == "lite"
    assert geo["sections_s"]["cost_volume"] > 0 and "aggregation" in geo["sections_s"]
    r = res["ratio_geometric_over_network"]["model"]
    assert math.isclose(r, geo["latency_s"]["model"] / net["latency_s"]["model"], rel_tol=1e-9)
    hyb = res["hybrid"]  # the hybrid without and with a far-range network, timed in the same round robin
    assert hyb["config"] == "hybrid" and hyb["sections_s"]["cost_volume"] > 0  # the network's sections ran inside it
    assert math.isclose(res["ratio_hybrid_over_network"]["model"], hyb["latency_s"]["model"] / net["latency_s"]["model"],
                        rel_tol=1e-9)
    far = res["hybrid_far"]
    assert far["config"] == "hybrid+far" and far["sections_s"]["far_network"] > 0


def test_a_source_with_a_stretched_baseline_sees_the_scene_farther_by_that_factor():
    """Per-source offsets (the log ratio of the depth each source alone matches to the combined match):
    with exact poses every source agrees; a source whose translation is 1.25x its true one matches the
    scene 1.25x farther (depth scales with the assumed baseline), the others stay put, and the spread
    rises to about log(1.25) / sqrt(S)."""
    from monoprior.model.geometric import scale_spread

    batch, _ = _batch(_plane_scene(0.0, depth=2.0))
    cfg = GeometricConfig(num_sources=4)
    assert "scale_spread_b" not in _run(batch, cfg)  # measured only when asked (the hybrid's sweep)
    sweep = GeometricDepthModel(cfg, source_offsets=True)
    with torch.no_grad():
        exact = sweep(batch)
    assert exact["source_log_offsets_bs"].abs().max() < 0.02
    assert exact["scale_spread_b"].item() < 0.02
    T = batch["src_world_T_cam_bs44"].clone()
    T[0, 1, :3, 3] *= 1.25  # the keyframe is at the origin: source 1's baseline, stretched
    bad = {**batch, "src_world_T_cam_bs44": T, "src_cam_T_world_bs44": invert_pose(T)}
    with torch.no_grad():
        out = sweep(bad)
    off = out["source_log_offsets_bs"][0]
    assert off[1].item() == pytest.approx(math.log(1.25), abs=0.03)
    assert off[[0, 2, 3]].abs().max() < 0.02
    assert out["scale_spread_b"].item() == pytest.approx(math.log(1.25) / 2, abs=0.02)
    assert scale_spread(torch.tensor([[math.nan, 0.3, -0.4]])).item() == pytest.approx(math.sqrt(0.125))
    assert math.isnan(scale_spread(torch.full((1, 3), math.nan)).item())
