"""Camera realism and prior failures of the training augmentation (training/augment.py): seeded,
analytic where possible (blur direction, vignetting, scale), normals consistent with perturbed
depth, and the flip still exact afterwards."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from monoprior.geometry import normals_from_depth
from monoprior.training.augment import (
    AmbiguousTupleConfig,
    AugmentConfig,
    CameraRealismConfig,
    PriorFailureConfig,
    ambiguous_tuple,
    augment_sample,
    camera_realism,
    flip_sample,
    image_motion_direction,
    jpeg_recompress,
    motion_blur,
    prior_failure,
)

H, W = 48, 64


def _K():
    K = torch.eye(4)
    K[0, 0], K[1, 1], K[0, 2], K[1, 2] = 50.0, 50.0, (W - 1) / 2, (H - 1) / 2
    return K


def make_sample(seed: int = 0, with_prior: bool = True) -> dict:
    g = torch.Generator().manual_seed(seed)
    poses = torch.eye(4).repeat(8, 1, 1)
    poses[:, 0, 3] = torch.arange(8) * 0.05  # a sideways walk
    K = _K()
    s = {
        "image_b3hw": torch.rand(3, H, W, generator=g),
        "src_images_bs3hw": torch.rand(7, 3, H, W, generator=g),
        "K_b44": K, "src_K_bs44": K.repeat(7, 1, 1), "invK_b44": torch.linalg.inv(K),
        "world_T_cam_b44": poses[0], "cam_T_world_b44": torch.linalg.inv(poses[0]),
        "src_world_T_cam_bs44": poses[1:], "src_cam_T_world_bs44": torch.linalg.inv(poses[1:]),
        "depth_b1hw": torch.full((1, H, W), 2.0), "src_depth_bs1hw": torch.full((7, 1, H, W), 2.0),
        "flipped": torch.tensor(False),
    }
    if with_prior:
        v = torch.arange(H, dtype=torch.float32).view(1, H, 1).expand(1, H, W)
        depth = 1.5 + 0.02 * v  # a slanted surface
        s["prior_depth_b1hw"] = depth.clone()
        s["prior_normals_b3hw"] = normals_from_depth(depth[None], K[None], exact=True)[0]
        s["prior_confidence_b2hw"] = torch.full((2, H, W), 0.5)
    return s


def test_augmentation_is_a_pure_function_of_the_seed():
    cfg = AugmentConfig(camera=CameraRealismConfig(**{f.name: 1.0 for f in dataclasses.fields(CameraRealismConfig)
                                                      if f.name.endswith("_prob")}),
                        prior_failure=PriorFailureConfig(prob=1.0))
    a = augment_sample(make_sample(), cfg, torch.Generator().manual_seed(7))
    b = augment_sample(make_sample(), cfg, torch.Generator().manual_seed(7))
    c = augment_sample(make_sample(), cfg, torch.Generator().manual_seed(8))
    for k in ("image_b3hw", "src_images_bs3hw", "prior_depth_b1hw", "prior_normals_b3hw", "prior_confidence_b2hw"):
        assert torch.equal(a[k], b[k]), k
    assert not torch.equal(a["image_b3hw"], c["image_b3hw"])
    for k in ("image_b3hw", "src_images_bs3hw"):
        assert a[k].min() >= 0 and a[k].max() <= 1 and a[k].shape == make_sample()[k].shape


def test_realism_off_changes_nothing():
    img = torch.rand(3, H, W, generator=torch.Generator().manual_seed(1))
    out = camera_realism(img, CameraRealismConfig.off(), torch.Generator().manual_seed(0), _K())
    assert torch.equal(out, img)


@pytest.mark.parametrize("du,dv,axis", [(1.0, 0.0, "x"), (0.0, 1.0, "y"), (-3.0, 0.2, "x")])
def test_motion_blur_follows_the_image_motion(du, dv, axis):
    img = torch.zeros(3, 31, 31)
    img[:, 15, 15] = 1.0
    out = motion_blur(img, du, dv, 7.0)[0]
    ys, xs = torch.nonzero(out > 1e-3, as_tuple=True)
    spread_x, spread_y = int(xs.max() - xs.min()), int(ys.max() - ys.min())
    if axis == "x":
        assert spread_x >= 4 and spread_y <= 1
    else:
        assert spread_y >= 4 and spread_x <= 1
    assert out.sum() == pytest.approx(1.0, abs=1e-4)  # energy kept


def test_image_motion_direction_is_the_analytic_flow():
    K = _K()
    T0 = torch.eye(4, dtype=torch.float64)
    T1 = torch.eye(4, dtype=torch.float64)
    T1[0, 3] = 0.1  # the other camera 10 cm to the right
    du, dv = image_motion_direction(K, T0, T1, 2.0)
    assert du == pytest.approx(-50.0 * 0.1 / 2.0) and dv == pytest.approx(0.0, abs=1e-9)
    T1 = torch.eye(4, dtype=torch.float64)
    a = math.radians(2.0)  # the other camera's optical axis (0, -sin a, cos a): tilted up, points move down
    T1[1, 1], T1[1, 2], T1[2, 1], T1[2, 2] = math.cos(a), -math.sin(a), math.sin(a), math.cos(a)
    du, dv = image_motion_direction(K, T0, T1, 2.0)
    assert abs(du) < 1e-9 and dv == pytest.approx(50.0 * math.tan(a), rel=1e-6)


def test_vignetting_darkens_corners_not_the_centre():
    cfg = dataclasses.replace(CameraRealismConfig.off(), vignetting_prob=1.0, vignetting=0.3)
    img = torch.full((3, H + 1, W + 1), 0.5)  # odd sizes: a pixel on the principal point
    K = _K()
    K[0, 2], K[1, 2] = W / 2, H / 2
    out = camera_realism(img, cfg, torch.Generator().manual_seed(3), K)
    assert out[:, H // 2, W // 2] == pytest.approx(torch.full((3,), 0.5))
    corner = float(out[0, 0, 0])
    assert 0.5 * 0.7 - 1e-6 <= corner < 0.5
    assert float(out[0, 0, W // 2]) > corner  # falls off with the radius


def test_noise_and_jpeg_stay_close_and_in_range():
    img = torch.full((3, H, W), 0.5)
    cfg = dataclasses.replace(CameraRealismConfig.off(), noise_prob=1.0)
    out = camera_realism(img, cfg, torch.Generator().manual_seed(4), _K())
    var = float((out - img).var())
    assert 0 < var <= cfg.shot_noise * 0.5 + cfg.read_noise ** 2 + 1e-6
    tex = torch.rand(3, H, W, generator=torch.Generator().manual_seed(5))
    j = jpeg_recompress(tex, 30)
    assert j.shape == tex.shape and 0 < float((j - tex).abs().mean()) < 0.25


def test_prior_scale_failure_keeps_normals():
    s = make_sample()
    cfg = PriorFailureConfig(prob=1.0, scale_prob=1.0, region_prob=0.0, blur_prob=0.0, missing_prob=0.0)
    out = prior_failure(s, cfg, torch.Generator().manual_seed(0))
    ratio = out["prior_depth_b1hw"] / s["prior_depth_b1hw"]
    r = float(ratio.mean())
    assert 0.5 <= r <= 2.0 and torch.allclose(ratio, torch.full_like(ratio, r), rtol=1e-5)
    assert torch.equal(out["prior_normals_b3hw"], s["prior_normals_b3hw"])
    assert out["prior_failure"].tolist() == [True, False, False, False]


def test_prior_region_and_missing_failures():
    cfg = PriorFailureConfig(prob=1.0, scale_prob=0.0, region_prob=1.0, blur_prob=0.0, missing_prob=0.0)
    planes = 0
    for seed in range(20):
        s = make_sample()
        out = prior_failure(s, cfg, torch.Generator().manual_seed(seed))
        changed = (out["prior_depth_b1hw"] != s["prior_depth_b1hw"])[0]
        assert changed.any()
        n_out = out["prior_normals_b3hw"]
        d = out["prior_depth_b1hw"][0]
        flat = changed.clone()
        for shift, dim in ((1, 0), (-1, 0), (1, 1), (-1, 1)):
            flat &= torch.abs(d - d.roll(shift, dim)) < 1e-6
        inner = flat.clone()
        inner[:2], inner[-2:], inner[:, :2], inner[:, -2:] = False, False, False, False
        inner &= torch.nn.functional.max_pool2d((~flat).float()[None, None], 11, 1, 5)[0, 0] == 0  # blur + Sobel reach
        if inner.any():  # a wrong plane: fronto-parallel normals, facing the camera
            planes += 1
            assert torch.allclose(n_out[:, inner], torch.tensor([0.0, 0.0, -1.0]).view(3, 1), atol=1e-4)
        # elsewhere normals are the slanted surface's (a region at a wrong distance keeps its shape)
        assert torch.allclose(n_out[:, ~changed], s["prior_normals_b3hw"][:, ~changed])
    assert planes > 0
    cfg = PriorFailureConfig(prob=1.0, scale_prob=0.0, region_prob=0.0, blur_prob=0.0, missing_prob=1.0)
    out = prior_failure(make_sample(), cfg, torch.Generator().manual_seed(1))
    miss = out["prior_depth_b1hw"][0] == 0
    assert miss.any() and not miss.all()
    assert (out["prior_normals_b3hw"][:, miss] == 0).all() and (out["prior_confidence_b2hw"][:, miss] == 0).all()
    assert (out["prior_confidence_b2hw"][:, ~miss] == 0.5).all()


def test_prior_blur_keeps_a_plane_and_its_normals():
    s = make_sample()
    cfg = PriorFailureConfig(prob=1.0, scale_prob=0.0, region_prob=0.0, blur_prob=1.0, missing_prob=0.0)
    out = prior_failure(s, cfg, torch.Generator().manual_seed(2))
    # depth linear in v: a Gaussian blur (replicate padding) keeps it away from the top/bottom borders
    m = slice(20, H - 20)
    assert torch.allclose(out["prior_depth_b1hw"][:, m], s["prior_depth_b1hw"][:, m], atol=1e-4)
    assert torch.allclose(out["prior_normals_b3hw"][:, m, 2:-2], s["prior_normals_b3hw"][:, m, 2:-2], atol=1e-3)


def test_flip_after_prior_failure_and_realism_is_exact():
    cfg = AugmentConfig(flip_prob=0.0, prior_failure=PriorFailureConfig(prob=1.0, missing_prob=1.0))
    plain = augment_sample(make_sample(3), cfg, torch.Generator().manual_seed(11))
    flipped = augment_sample(make_sample(3), dataclasses.replace(cfg, flip_prob=1.0), torch.Generator().manual_seed(11))
    ref = flip_sample(plain)  # the flip draw comes last: both runs drew the same perturbations
    for k in ("image_b3hw", "src_images_bs3hw", "prior_depth_b1hw", "prior_normals_b3hw", "prior_confidence_b2hw",
              "K_b44", "world_T_cam_b44", "src_world_T_cam_bs44"):
        assert torch.equal(flipped[k], ref[k]), k
    assert bool(flipped["flipped"])
    # samples with and without a failure collate into one batch
    other = augment_sample(make_sample(4), AugmentConfig(prior_failure=PriorFailureConfig.off()),
                           torch.Generator().manual_seed(1))
    batch = torch.utils.data.default_collate([plain, other])
    assert batch["prior_failure"].shape == (2, 4) and not batch["prior_failure"][1].any()


def test_ambiguous_tuple_has_no_parallax_and_scales_gt_with_the_prior():
    """Sources become the keyframe (image, pose, K, depth), and GT and prior scale by one factor, so
    the prior is the only metric cue; no prior failure on top; every sample carries its scale."""
    from monoprior.training.module import FUSION_MODULES, fusion_param_groups

    s = make_sample()
    out = ambiguous_tuple(s, AmbiguousTupleConfig(prob=1.0, scale_range=(1.2, 1.2)), torch.Generator().manual_seed(0))
    assert torch.equal(out["src_images_bs3hw"], s["image_b3hw"][None].expand(7, -1, -1, -1))
    assert torch.equal(out["src_world_T_cam_bs44"], s["world_T_cam_b44"][None].expand(7, -1, -1))
    assert torch.allclose(out["depth_b1hw"], 1.2 * s["depth_b1hw"]) and torch.allclose(out["src_depth_bs1hw"][3], out["depth_b1hw"])
    assert torch.allclose(out["prior_depth_b1hw"] / s["prior_depth_b1hw"], torch.tensor(1.2))
    assert torch.equal(out["prior_normals_b3hw"], s["prior_normals_b3hw"]) and float(out["ambiguous_scale"]) == pytest.approx(1.2)
    cfg = AugmentConfig(flip_prob=0.0, camera=CameraRealismConfig.off(), prior_failure=PriorFailureConfig(prob=1.0),
                        ambiguous=AmbiguousTupleConfig(prob=1.0, scale_range=(0.8, 1.25)))
    a = augment_sample(make_sample(), cfg, torch.Generator().manual_seed(3))
    assert not a["prior_failure"].any() and 0.8 <= float(a["ambiguous_scale"]) <= 1.25
    assert float(augment_sample(make_sample(), AugmentConfig(), torch.Generator().manual_seed(3))["ambiguous_scale"]) == 1.0
    # the fusion modules' own learning rate
    from monoprior.model import MPFModel, get_config

    m = MPFModel(get_config("lite"))
    g = fusion_param_groups(m, 1e-4, 10.0)
    fused = {id(p) for n, p in m.named_parameters() if n.startswith(FUSION_MODULES)}
    assert g[1]["lr"] == pytest.approx(1e-3) and {id(p) for p in g[1]["params"]} == fused and fused
    assert len(fusion_param_groups(m, 1e-4, 1.0)) == 1


def test_scene_scale_scales_poses_and_depths_together():
    """A scaled scene: translations, GT and prior depth by one factor, the inverses still inverse,
    rotations, images and intrinsics untouched; every sample records its factor."""
    from monoprior.training.augment import SceneScaleConfig, scale_scene

    s = make_sample()
    out = scale_scene(s, 1.5)
    assert torch.allclose(out["world_T_cam_b44"][:3, 3], 1.5 * s["world_T_cam_b44"][:3, 3])
    assert torch.allclose(out["world_T_cam_b44"][:3, :3], s["world_T_cam_b44"][:3, :3])
    assert torch.allclose(out["cam_T_world_b44"] @ out["world_T_cam_b44"], torch.eye(4), atol=1e-5)
    assert torch.allclose(out["src_cam_T_world_bs44"] @ out["src_world_T_cam_bs44"], torch.eye(4).expand(7, 4, 4), atol=1e-5)
    assert torch.allclose(out["depth_b1hw"], 1.5 * s["depth_b1hw"], equal_nan=True)
    assert torch.allclose(out["prior_depth_b1hw"], 1.5 * s["prior_depth_b1hw"])
    assert torch.equal(out["image_b3hw"], s["image_b3hw"]) and torch.equal(out["K_b44"], s["K_b44"])
    cfg = AugmentConfig(flip_prob=0.0, camera=CameraRealismConfig.off(), prior_failure=PriorFailureConfig(prob=0.0),
                        scene_scale=SceneScaleConfig(prob=1.0, scale_range=(0.7, 0.7)))
    a = augment_sample(make_sample(), cfg, torch.Generator().manual_seed(0))
    assert float(a["scene_scale"]) == pytest.approx(0.7)
    assert float(augment_sample(make_sample(), AugmentConfig(), torch.Generator().manual_seed(0))["scene_scale"]) == 1.0
