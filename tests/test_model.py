"""MPF network: shapes, gradients, ablations, zero-init equivalence, warping, lean/fast agreement,
config and weight round trips (tiny sizes)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from monoprior.geometry import invert_pose, log_depth_planes
from monoprior.io.errors import InputError
from monoprior.model import (
    ABLATIONS,
    MPFModel,
    ModelConfig,
    config_from_dict,
    config_to_dict,
    get_config,
    load_state_into,
    load_weights,
    save_weights,
    with_ablation,
)
from monoprior.evaluation.benchmark import synthetic_batch
from monoprior.model.cost_volume import CostVolumeGeometry, FeatureVolume
from monoprior.model.fusion import resize_prior_to_grid

TINY = ModelConfig(
    name="tiny",
    image_width=96,
    image_height=64,
    num_sources=2,
    num_depth_planes=8,
    image_encoder="resnet18",
    matching_stem_channels=16,
    matching_mlp_hidden=(8, 8),
    cv_encoder_channels=(8, 16, 16, 16),
    decoder_channels=(8, 8, 8, 8),
    confidencer_channels=8,
)


def make_batch(cfg: ModelConfig, b: int = 1, seed: int = 0) -> dict:
    """The benchmark's tuple (random images and prior maps, sources 5-30 cm apart), moved off the
    world origin so that no test leans on an identity pose."""
    batch = synthetic_batch(cfg, b=b, seed=seed)
    offset = torch.eye(4)
    offset[:3, 3] = torch.tensor([0.3, -0.2, 1.0])
    for name in ("world_T_cam_b44", "src_world_T_cam_bs44"):
        batch[name] = offset @ batch[name]
    batch["cam_T_world_b44"] = invert_pose(batch["world_T_cam_b44"])
    batch["src_cam_T_world_bs44"] = invert_pose(batch["src_world_T_cam_bs44"])
    return batch


@pytest.mark.parametrize("ablation", list(ABLATIONS))
def test_shapes_and_gradients_every_ablation(ablation):
    torch.manual_seed(0)
    cfg = with_ablation(TINY, ablation)
    model = MPFModel(cfg)
    batch = make_batch(cfg, b=2)
    out = model(batch)
    H, W, D = cfg.image_height, cfg.image_width, cfg.num_depth_planes
    for i in range(4):
        assert out[f"log_depth_pred_s{i}_b1hw"].shape == (2, 1, H // 2 ** (i + 1), W // 2 ** (i + 1))
        assert torch.allclose(out[f"depth_pred_s{i}_b1hw"], out[f"log_depth_pred_s{i}_b1hw"].exp())
    for k in ("cost_volume_bdhw", "fused_cost_volume_bdhw", "depth_planes_bdhw"):
        assert out[k].shape == (2, D, H // 4, W // 4)
    assert ("confidence_b1hw" in out) == cfg.prior_fusion
    if not cfg.prior_fusion:
        assert out["fused_cost_volume_bdhw"] is out["cost_volume_bdhw"]
    else:
        c = out["confidence_b1hw"]
        assert c.shape == (2, 1, H // 4, W // 4) and bool(((c > 0) & (c < 1)).all())
    loss = sum(out[f"log_depth_pred_s{i}_b1hw"].mean() for i in range(4)) + out["fused_cost_volume_bdhw"].mean()
    loss.backward()
    groups = {"matching_encoder": model.matching_encoder, "cost_volume": model.cost_volume, "encoder": model.encoder,
              "cv_encoder": model.cv_encoder, "depth_decoder": model.depth_decoder}
    if cfg.prior_fusion:
        # the zero-initialised last layer receives gradients; the earlier ones only once it is non-zero
        groups["fusion_last"] = model.prior_fusion.mlp.layers[-1]
    if cfg.multiscale_fusion:
        groups["multiscale_fusion"] = model.multiscale_fusion
    for name, mod in groups.items():
        grads = [p.grad for p in mod.parameters() if p.requires_grad]
        assert grads and all(g is not None for g in grads), name
        assert any(float(g.abs().sum()) > 0 for g in grads), name
        assert all(bool(torch.isfinite(g).all()) for g in grads), name


def test_ablation_switches_and_names():
    assert with_ablation(TINY, "base").ablation == "base"
    assert with_ablation(TINY, "+F,M").ablation == "FM"
    cfg = with_ablation(TINY, "FMV")
    assert (cfg.prior_fusion, cfg.multiscale_fusion, cfg.virtual_plane_loss) == (True, True, True)
    assert config_to_dict(with_ablation(TINY, "F"))["multiscale_fusion"] is False
    with pytest.raises(ValueError, match="unknown ablation"):
        with_ablation(TINY, "FV")
    base = MPFModel(with_ablation(TINY, "base"))
    assert base.prior_fusion is None and base.multiscale_fusion is None


def test_zero_init_fusion_makes_F_equal_base(tmp_path):
    torch.manual_seed(1)
    base = MPFModel(with_ablation(TINY, "base")).eval()
    save_weights(base, tmp_path / "base.safetensors")
    plus_f = MPFModel(with_ablation(TINY, "F")).eval()
    missing, unexpected = load_state_into(plus_f, tmp_path / "base.safetensors", strict=False)
    assert not unexpected and missing and all(k.startswith("prior_fusion.") for k in missing)
    batch = make_batch(TINY)
    with torch.no_grad():
        ob, of = base(batch), plus_f(batch)
    assert torch.equal(of["fused_cost_volume_bdhw"], ob["cost_volume_bdhw"])
    for i in range(4):
        assert torch.equal(of[f"depth_pred_s{i}_b1hw"], ob[f"depth_pred_s{i}_b1hw"])
    # and the check can fail: a non-zero last layer changes the output
    with torch.no_grad():
        plus_f.prior_fusion.mlp.layers[-1].bias.fill_(0.5)
        assert not torch.equal(plus_f(batch)["depth_pred_s0_b1hw"], ob["depth_pred_s0_b1hw"])


def test_the_decisiveness_cue_starts_as_the_model_it_extends_and_reads_the_scores_spread(tmp_path):
    """ModelConfig.fusion_decisiveness: weights without the cue load into it (one new, zero tensor) and
    predict the same bytes; once its weight is non-zero the residual follows the scores' spread over the
    planes, and a pixel whose scores are all equal (spread 0) gets exactly the four-cue residual."""
    from monoprior.model.fusion import PriorFusion

    torch.manual_seed(2)
    f = MPFModel(with_ablation(TINY, "F")).eval()
    save_weights(f, tmp_path / "f.safetensors")
    g = MPFModel(replace(with_ablation(TINY, "F"), fusion_decisiveness=True)).eval()
    missing, unexpected = load_state_into(g, tmp_path / "f.safetensors", strict=False)
    assert missing == ["prior_fusion.decisiveness_weight"] and not unexpected
    batch = make_batch(TINY)
    with torch.no_grad():
        of, og = f(batch), g(batch)
    for i in range(4):
        assert torch.equal(of[f"depth_pred_s{i}_b1hw"], og[f"depth_pred_s{i}_b1hw"])
    # the module alone: a flat score volume (every plane alike) gives the four-cue residual, a peaked one does not
    torch.manual_seed(3)
    four = PriorFusion((4, 8, 8, 1), confidencer_channels=4)
    five = PriorFusion((4, 8, 8, 1), confidencer_channels=4, decisiveness=True)
    five.load_state_dict(four.state_dict(), strict=False)
    with torch.no_grad():
        for m in (four, five):
            m.mlp.layers[-1].weight.normal_()
        five.mlp.layers[-1].weight.copy_(four.mlp.layers[-1].weight)
        five.decisiveness_weight.fill_(1.0)
    b, d, h, w = 1, 6, 4, 5
    args = (torch.linspace(0.5, 3.0, d)[None], torch.full((b, 1, h, w), 1.5), torch.nn.functional.normalize(torch.randn(b, 3, h, w), dim=1),
            torch.rand(b, 2, h, w), torch.rand(b, 3, h, w), torch.nn.functional.normalize(torch.randn(b, 3, h, w), dim=1))
    flat = torch.full((b, d, h, w), 0.3)
    peaked = flat.clone()
    peaked[:, 2] = 3.0
    with torch.no_grad():
        assert torch.allclose(five(flat, *args)[0], four(flat, *args)[0], atol=1e-6)
        assert not torch.allclose(five(peaked, *args)[0], four(peaked, *args)[0], atol=1e-3)


def test_metadata_has_202_channels_for_7_sources():
    cfg = get_config("paper")
    assert cfg.matching_mlp_channels == (202, 128, 128, 1)
    b, s, c, h, w = 1, 7, 16, 4, 6
    fv = FeatureVolume(s, c, cfg.matching_mlp_channels)
    src_T_ref = torch.eye(4).repeat(b, s, 1, 1)
    src_T_ref[:, :, 0, 3] = torch.linspace(0.1, 0.7, s)
    K = torch.tensor([[5.0, 0, 2.0, 0], [0, 5.0, 1.0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])[None]
    geo = CostVolumeGeometry(src_T_ref, torch.linalg.inv(K), K[:, None].expand(b, s, 4, 4), h, w)
    meta = fv.build_metadata(torch.randn(b, c, h, w), torch.randn(b, s, c, h, w), torch.tensor([[1.0, 2.0, 3.0]]), geo)
    assert meta.shape == (b, 202, 3, h, w)
    # plane-depth channel (index 16*8 + 7 + 7) holds d_k; pose t-measure channels hold |t|
    assert torch.allclose(meta[0, 142, :, 0, 0], torch.tensor([1.0, 2.0, 3.0]))
    assert torch.allclose(meta[0, 202 - 7 :, 0, 0, 0], torch.linspace(0.1, 0.7, s))
    # sources translated along x only: source depth = plane depth, all valid; the ray-angle cosine of
    # the principal-point pixel (u, v) = (2, 1) is d / sqrt(d^2 + t^2)
    C, S = 16 * 8, 7
    assert torch.allclose(meta[0, C + S : C + 2 * S, :, 1, 2], torch.tensor([1.0, 2.0, 3.0]).expand(S, 3))
    assert bool((meta[0, C : C + S] == 1).all())
    d_ = torch.tensor([1.0, 2.0, 3.0])[None]
    t_ = torch.linspace(0.1, 0.7, s)[:, None]
    assert torch.allclose(meta[0, C + 3 * S + 1 : C + 4 * S + 1, :, 1, 2], d_ / torch.sqrt(d_**2 + t_**2), atol=1e-5)
    # unit rays from each source centre (-t, 0, 0) to the point (0, 0, d): (t, 0, d) / sqrt(t^2 + d^2)
    rays = meta[0, 160:181, :, 1, 2].reshape(S, 3, 3)  # (source, xyz, plane)
    norm = torch.sqrt(d_**2 + t_**2)
    assert torch.allclose(rays[:, 0], t_.expand(S, 3) / norm, atol=1e-5)
    assert torch.allclose(rays[:, 1], torch.zeros(S, 3), atol=1e-6)
    assert torch.allclose(rays[:, 2], d_ / norm, atol=1e-5)
    assert torch.allclose(meta[0, 157:160, 0, 1, 2], torch.tensor([0.0, 0.0, 1.0]))  # reference unit ray
    assert ModelConfig(num_sources=3).matching_mlp_in == 26 * 3 + 20


def _random_geometry(b=2, s=3, h=12, w=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    T = torch.eye(4).repeat(b, s, 1, 1)
    ang = torch.rand(b, s, generator=g) * 0.2
    T[:, :, 0, 0], T[:, :, 0, 2], T[:, :, 2, 0], T[:, :, 2, 2] = ang.cos(), ang.sin(), -ang.sin(), ang.cos()
    T[:, :, :3, 3] = torch.randn(b, s, 3, generator=g) * 0.2
    K = torch.tensor([[14.0, 0, 7.5, 0], [0, 14.0, 5.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]]).expand(b, 4, 4)
    return CostVolumeGeometry(T, torch.linalg.inv(K), K[:, None].expand(b, s, 4, 4), h, w)


def test_lean_and_fast_paths_agree():
    torch.manual_seed(0)
    b, s, c, h, w, d = 2, 3, 4, 12, 16, 10
    geo = _random_geometry(b, s, h, w)
    chans = (c * (s + 1) + 10 * s + 4, 8, 8, 1)  # C(S+1) + 10S + 4 (202 for C=16, S=7)
    ref, src = torch.randn(b, c, h, w), torch.randn(b, s, c, h, w)
    depths = log_depth_planes(0.25, 5.0, d)[None].expand(b, -1)
    fast = FeatureVolume(s, c, chans, path="fast")
    results = {}
    for path, mem in (("fast", 0), ("lean", 0), ("auto", 1.2)):
        vol = FeatureVolume(s, c, chans, path=path, memory_mb=mem)
        vol.load_state_dict(fast.state_dict())
        if path == "auto":
            assert 1 < vol.chunk_size(b, h, w, d) < d  # a genuine middle chunking
        results[path] = vol(ref, src, depths, geo)
    assert results["fast"].shape == (b, d, h, w)
    assert torch.allclose(results["lean"], results["fast"], atol=1e-5, rtol=1e-5)
    assert torch.allclose(results["auto"], results["fast"], atol=1e-5, rtol=1e-5)
    # one builder: plane-by-plane metadata equals the all-planes metadata slice by slice
    full = fast.build_metadata(ref, src, depths, geo)
    for k in (0, d // 2, d - 1):
        assert torch.allclose(fast.build_metadata(ref, src, depths[:, k : k + 1], geo)[:, :, 0], full[:, :, k], atol=1e-6)
    # the factorised first layer (no concatenation) equals the MLP on the concatenated metadata
    assert torch.allclose(fast.mlp(full)[:, 0], results["fast"], atol=1e-5, rtol=1e-5)


def _plane_texture(x, y):
    """Unit-norm 2-D features of a point (x, y) on the textured plane: [cos t, sin t]."""
    t = 2.5 * torch.sin(7.0 * x + 1.3) + 2.0 * torch.cos(9.0 * y - 0.4) + 1.5 * torch.sin(5.0 * (x + y))
    return torch.stack([torch.cos(t), torch.sin(t)], 1)


def _render_plane_features(depth, world_T_cam_44, invK_33, h, w):
    """Features seen by a camera looking at the fronto-parallel plane z = depth (reference frame)."""
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    rays = invK_33 @ torch.stack([u, v, torch.ones_like(u)], 0).reshape(3, -1)
    dirs = world_T_cam_44[:3, :3] @ rays
    o = world_T_cam_44[:3, 3:4]
    lam = (depth - o[2]) / dirs[2]
    p = o + lam * dirs
    return _plane_texture(p[0][None], p[1][None]).reshape(2, h, w)


def test_fronto_parallel_plane_best_plane_is_true_depth():
    h, w, s, d = 48, 64, 4, 24
    planes = log_depth_planes(0.25, 5.0, d)
    k_true = 15
    depth = float(planes[k_true])
    K = torch.tensor([[50.0, 0, 31.5, 0], [0, 50.0, 23.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    invK = torch.linalg.inv(K)
    ref_T_src = torch.eye(4).repeat(s, 1, 1)
    ref_T_src[:, :3, 3] = torch.tensor([[0.4, 0.0, 0.0], [-0.4, 0.05, 0.0], [0.0, 0.35, 0.05], [0.3, -0.3, -0.1]])
    ref_feats = _render_plane_features(depth, torch.eye(4), invK[:3, :3], h, w)[None]
    src_feats = torch.stack([_render_plane_features(depth, ref_T_src[i], invK[:3, :3], h, w) for i in range(s)])[None]
    geo = CostVolumeGeometry(invert_pose(ref_T_src)[None], invK[None], K[None, None].expand(1, s, 4, 4), h, w)
    c = 2
    fv = FeatureVolume(s, c, (c * (s + 1) + 10 * s + 4, 4, 1), path="fast")
    meta = fv.build_metadata(ref_feats, src_feats, planes[None], geo)[0]  # (Cin, D, H, W)
    dots = meta[c * (s + 1) + 2 * s + 1 : c * (s + 1) + 3 * s + 1].sum(0)  # (D, H, W), summed over sources
    mask = meta[c * (s + 1) : c * (s + 1) + s]
    inner = (slice(8, h - 8), slice(12, w - 12))  # pixels seen by every source at the true depth
    assert bool(mask[:, k_true][:, inner[0], inner[1]].all())
    best = dots.argmax(0)[inner]
    assert float((best == k_true).float().mean()) > 0.95
    # the warped source features equal the reference features on the true plane (bilinear error only)
    warped = meta[c : c * (s + 1)].reshape(s, c, d, h, w)
    err = (warped - ref_feats[0][None, :, None]).pow(2).sum(1).mean(0)  # (D, H, W)
    assert float((err.argmin(0)[inner] == k_true).float().mean()) > 0.95
    assert float(err[k_true][inner].mean()) < 0.1 * float(err[k_true - 3][inner].mean())


def test_cached_matching_features_give_the_same_output():
    torch.manual_seed(2)
    model = MPFModel(TINY).eval()
    batch = make_batch(TINY)
    with torch.no_grad():
        out = model(batch)
        feats = model.compute_matching_features(torch.cat([batch["image_b3hw"], batch["src_images_bs3hw"][0]], 0))
        cached = dict(batch, matching_feats_bchw=feats[:1], src_matching_feats_bschw=feats[1:][None])
        del cached["src_images_bs3hw"]
        out2 = model(cached)
    assert torch.allclose(out2["depth_pred_s0_b1hw"], out["depth_pred_s0_b1hw"], atol=1e-5)
    # the sources' world_T_cam alone is enough (cam_T_world derived)
    del cached["src_cam_T_world_bs44"]
    with torch.no_grad():
        assert torch.allclose(model(cached)["depth_pred_s0_b1hw"], out["depth_pred_s0_b1hw"], atol=1e-5)


def test_geometry_stays_fp32_under_autocast():
    geo_holder = {}
    model = MPFModel(TINY).eval()
    orig = model.cost_volume.forward

    def spy(ref, src, depths, geo):
        geo_holder["geo"] = geo
        return orig(ref, src, depths, geo)

    model.cost_volume.forward = spy
    batch = make_batch(TINY)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        model(batch)
    geo = geo_holder["geo"]
    assert geo.pose_bs3.dtype == torch.float32 and geo.src_T_ref.dtype == torch.float32


def test_prior_resize_nearest_and_renormalised():
    d = torch.arange(16.0).reshape(1, 1, 4, 4)
    n = torch.zeros(1, 3, 4, 4)
    n[:, 2] = -2.0
    n[:, :, 0, 0] = 0.0
    c = torch.zeros(1, 2, 4, 4)
    d2, n2, c2 = resize_prior_to_grid(d, n, c, 2, 2)
    assert set(d2.flatten().tolist()) <= set(d.flatten().tolist())  # nearest: no mixed depths
    assert torch.allclose(n2[:, 2], torch.full((1, 2, 2), -1.0))


def test_missing_prior_is_a_clear_error():
    model = MPFModel(with_ablation(TINY, "F"))
    batch = make_batch(TINY)
    del batch["prior_normals_b3hw"]
    with pytest.raises(KeyError, match="prior_normals_b3hw"):
        model(batch)
    with pytest.raises(ValueError, match="expects 96x64"):
        model(dict(make_batch(TINY), image_b3hw=torch.rand(1, 3, 64, 64)))


def test_config_round_trip_and_rejections():
    for cfg in (get_config("paper"), get_config("lite"), TINY, with_ablation(TINY, "base")):
        d = json.loads(json.dumps(config_to_dict(cfg)))
        assert config_from_dict(d) == cfg
    with pytest.raises(ValueError, match=r"model\.num_planes: unknown key"):
        config_from_dict({"num_planes": 32})
    with pytest.raises(ValueError, match=r"model\.num_depth_planes: expected a whole number, got 32\.5"):
        config_from_dict({"num_depth_planes": 32.5})
    with pytest.raises(ValueError, match="true or false"):
        config_from_dict({"prior_fusion": 1})
    with pytest.raises(ValueError, match="multiples of 32"):
        ModelConfig(image_width=500)
    paper = get_config("paper")
    assert (paper.image_width, paper.image_height, paper.num_depth_planes, paper.num_sources) == (512, 384, 64, 7)
    assert paper.image_encoder == "efficientnet_v2_s" and (paper.min_depth, paper.max_depth) == (0.25, 5.0)


def test_safetensors_round_trip(tmp_path):
    torch.manual_seed(3)
    cfg = with_ablation(TINY, "FM")
    model = MPFModel(cfg).eval()
    with torch.no_grad():
        model.prior_fusion.mlp.layers[-1].weight.normal_()  # make F non-trivial
    path = tmp_path / "w.safetensors"
    save_weights(model, path)
    loaded = load_weights(path, "cpu").eval()
    assert loaded.cfg == cfg
    batch = make_batch(cfg)
    with torch.no_grad():
        assert torch.equal(loaded(batch)["depth_pred_s0_b1hw"], model(batch)["depth_pred_s0_b1hw"])
    # runtime-only options come from the user, architecture must match
    lean = load_weights(path, "cpu", cfg=replace(cfg, cost_volume_path="lean", cost_volume_memory_mb=1.0))
    assert lean.cfg.cost_volume_path == "lean"
    with pytest.raises(InputError, match="num_depth_planes: file has 8, requested 16"):
        load_weights(path, "cpu", cfg=replace(cfg, num_depth_planes=16))
    with pytest.raises(InputError, match="multiscale_fusion"):
        load_weights(path, "cpu", cfg=with_ablation(cfg, "F"))
    with pytest.raises(InputError, match="not found"):
        load_weights(tmp_path / "missing.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(InputError, match="safetensors"):
        load_weights(tmp_path / "junk.safetensors")


def test_zero_init_multiscale_residual_makes_FM_equal_F(tmp_path):
    """A +F,M model built on +F weights starts as that +F model (the fusion volumes are a residual
    with a zero-initialised projection); the paper's literal replacement does not."""
    torch.manual_seed(2)
    f = MPFModel(with_ablation(TINY, "F")).eval()
    with torch.no_grad():
        f.prior_fusion.mlp.layers[-1].weight.normal_()  # a trained-like, non-trivial F
    save_weights(f, tmp_path / "f.safetensors")
    fm = MPFModel(with_ablation(TINY, "FM")).eval()
    missing, unexpected = load_state_into(fm, tmp_path / "f.safetensors", strict=False)
    assert not unexpected and missing and all(k.startswith("multiscale_fusion.") for k in missing)
    batch = make_batch(TINY)
    with torch.no_grad():
        of, ofm = f(batch), fm(batch)
        for i in range(4):
            assert torch.equal(ofm[f"depth_pred_s{i}_b1hw"], of[f"depth_pred_s{i}_b1hw"])
        literal = MPFModel(replace(with_ablation(TINY, "FM"), multiscale_residual=False)).eval()
        load_state_into(literal, tmp_path / "f.safetensors", strict=False)
        assert not torch.equal(literal(batch)["depth_pred_s0_b1hw"], of["depth_pred_s0_b1hw"])
        # and training can move it: a non-zero projection changes the output
        fm.multiscale_fusion.out_proj.bias.fill_(0.3)
        assert not torch.equal(fm(batch)["depth_pred_s0_b1hw"], of["depth_pred_s0_b1hw"])


def test_confidencer_sees_an_invalid_prior():
    """A missing prior (depth 0) and a valid 1 m prior (log-depth 0) are different inputs to the
    Confidencer with the validity channel, and the same input without it (the old behaviour)."""
    from monoprior.model.fusion import Confidencer

    torch.manual_seed(3)
    n = torch.nn.functional.normalize(torch.randn(1, 3, 6, 8), dim=1)
    conf, rgb = torch.rand(1, 2, 6, 8), torch.rand(1, 3, 6, 8)
    zeros = torch.zeros(1, 1, 6, 8)
    with torch.no_grad():
        new = Confidencer(8, validity=True)
        c_missing = new(zeros, n, conf, rgb, torch.zeros(1, 1, 6, 8, dtype=torch.bool))
        c_one_metre = new(zeros, n, conf, rgb, torch.ones(1, 1, 6, 8, dtype=torch.bool))
        assert (c_missing - c_one_metre).abs().max() > 1e-3
        old = Confidencer(8, validity=False)
        assert torch.equal(old(zeros, n, conf, rgb), old(zeros, n, conf, rgb, torch.zeros(1, 1, 6, 8)))
    # through the model: prior depth 0 vs 1 m give different confidences
    model = MPFModel(with_ablation(TINY, "F")).eval()
    batch = make_batch(TINY)
    with torch.no_grad():
        batch["prior_depth_b1hw"] = torch.zeros_like(batch["prior_depth_b1hw"])
        c0 = model(batch)["confidence_b1hw"]
        batch["prior_depth_b1hw"] = torch.ones_like(batch["prior_depth_b1hw"])
        c1 = model(batch)["confidence_b1hw"]
    assert (c0 - c1).abs().max() > 1e-3


def test_older_configs_load_as_the_architecture_they_were_saved_with():
    """A stored config without the fields added later (matching trunk, Confidencer validity,
    multi-scale residual) gets their legacy values, so the first shipped weights keep loading."""
    from monoprior.model.config import LEGACY_DEFAULTS

    d = config_to_dict(get_config("lite"))
    for k in LEGACY_DEFAULTS:
        d.pop(k)
    old = config_from_dict(d, stored=True)
    assert (old.matching_encoder, old.confidencer_validity, old.multiscale_residual) == ("resnet18", False, False)
    assert config_from_dict(d).matching_encoder == "resnet18"  # a partial user config: the dataclass defaults
    assert config_from_dict(d).confidencer_validity and config_from_dict(d).multiscale_residual
    new = config_from_dict(config_to_dict(get_config("lite")), stored=True)
    assert (new.matching_encoder, new.confidencer_validity, new.multiscale_residual) == ("mobilenet_v2", True, True)


MOBILENET_TFLITE = Path(__file__).resolve().parents[1] / ".." / "shared" / "models" / "tf2_mobilenet_v2_1.0_224_ptq.tflite"


@pytest.mark.skipif(not MOBILENET_TFLITE.is_file(), reason="needs ../shared/models/tf2_mobilenet_v2_1.0_224_ptq.tflite")
def test_lite_matching_trunk_starts_from_the_imagenet_blocks():
    """The lite preset's matching trunk is MobileNetV2 features.0-3 with the TFLite ImageNet weights
    (the same tensors as the image encoder's first four blocks); a random init differs."""
    cfg = replace(get_config("lite"), image_width=64, image_height=64)
    pre = MPFModel(cfg, image_encoder_weights=MOBILENET_TFLITE)
    trunk = pre.matching_encoder.mobilenet
    enc = pre.encoder
    for a, b in zip(trunk.features.state_dict().items(), torch.nn.Sequential(*list(enc.features)[:4]).state_dict().items()):
        assert a[0] == b[0] and torch.equal(a[1], b[1])
    assert torch.equal(trunk.input_adapter.scale_c, enc.input_adapter.scale_c)
    scratch = MPFModel(cfg)
    w_pre = pre.matching_encoder.mobilenet.features[0][0].weight
    assert not torch.allclose(w_pre, scratch.matching_encoder.mobilenet.features[0][0].weight)
    x = torch.rand(1, 3, 64, 64)
    assert pre.compute_matching_features(x).shape == (1, cfg.matching_feat_dim, 16, 16)


def test_paper_matching_trunk_loads_a_torchvision_resnet18(tmp_path):
    """The ResNet-18 trunk takes conv1, bn1 and layer1 from a torchvision-format state dict."""
    from monoprior.model.encoders import ResNet18Encoder
    from monoprior.model.matching import MatchingEncoder

    torch.manual_seed(5)
    tv = ResNet18Encoder()
    with torch.no_grad():
        tv.bn1.running_mean.normal_()
    sd = {k: v for k, v in tv.state_dict().items() if not k.startswith("input_adapter.")}
    sd["fc.weight"] = torch.zeros(1000, 512)  # a torchvision checkpoint carries its classifier
    torch.save(sd, tmp_path / "resnet18.pth")
    m = MatchingEncoder(16, 64, "resnet18").load_pretrained(tmp_path / "resnet18.pth")
    assert torch.equal(m.conv1.weight, tv.conv1.weight)
    assert torch.equal(m.bn1.running_mean, tv.bn1.running_mean)
    assert torch.equal(m.layer1[1].conv2.weight, tv.layer1[1].conv2.weight)
    with pytest.raises(InputError, match="stem_channels=64"):
        MatchingEncoder(16, 32, "resnet18").load_pretrained(tmp_path / "resnet18.pth")
    with pytest.raises(InputError, match="not found"):
        m.load_pretrained(tmp_path / "missing.pth")


def test_flip_average_is_the_mean_of_both_mirror_images_and_mirror_equivariant():
    """--flip: each depth is the geometric mean of the tuple's and of its mirror image's (mirrored back),
    so the flip average of a mirrored tuple is exactly the mirror of the flip average, which the
    network alone is not; cached features of the unmirrored images never reach the mirrored pass."""
    from monoprior.model.flip import flip_batch

    torch.manual_seed(3)
    model = MPFModel(TINY).eval()
    batch = make_batch(TINY)
    with torch.no_grad():
        plain = model(batch)["depth_pred_s0_b1hw"]
        mirror = torch.flip(model(flip_batch(batch))["depth_pred_s0_b1hw"], dims=(-1,))
        model.flip_average = True
        timings = {}
        out = model(batch, timings=timings)
        avg, avg_of_mirror = out["depth_pred_s0_b1hw"], model(flip_batch(batch))["depth_pred_s0_b1hw"]
        feats = model.compute_matching_features(torch.cat([batch["image_b3hw"], batch["src_images_bs3hw"][0]], 0))
        cached = model(dict(batch, matching_feats_bchw=feats[:1], src_matching_feats_bschw=feats[1:][None]))
    assert not torch.allclose(plain, mirror, rtol=1e-3)  # an untrained network is not symmetric
    assert torch.allclose(avg, torch.sqrt(plain * mirror), rtol=1e-4)
    assert torch.allclose(out["log_depth_pred_s0_b1hw"], torch.log(avg), atol=1e-4)
    assert torch.allclose(torch.flip(avg_of_mirror, dims=(-1,)), avg, rtol=1e-4)
    assert torch.allclose(cached["depth_pred_s0_b1hw"], avg, rtol=1e-4)
    assert timings["flip"] > 0 and "cost_volume" in timings


def test_cached_mirror_features_give_the_flip_average():
    """The online estimator caches each frame's mirrored matching features: given them, the flip average
    is the one it computes from the images."""
    from monoprior.model.flip import flip_batch

    torch.manual_seed(4)
    model = MPFModel(TINY).eval()
    model.flip_average = True
    batch = make_batch(TINY)
    with torch.no_grad():
        ref = model(batch)["depth_pred_s0_b1hw"]
        imgs = torch.cat([batch["image_b3hw"], batch["src_images_bs3hw"][0]], 0)
        f, fm = model.compute_matching_features(imgs), model.compute_matching_features(torch.flip(imgs, dims=(-1,)))
        cached = dict(batch, matching_feats_bchw=f[:1], src_matching_feats_bschw=f[1:][None],
                      mirror_matching_feats_bchw=fm[:1], mirror_src_matching_feats_bschw=fm[1:][None])
        assert torch.allclose(model(cached)["depth_pred_s0_b1hw"], ref, rtol=1e-4)
    back = flip_batch(flip_batch(cached))
    assert all(torch.equal(back[k], cached[k]) for k in cached)
