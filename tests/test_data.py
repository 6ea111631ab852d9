"""Training data: tuples, the batch dict, augmentation (flip geometry), sampler, prior cache."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from monoprior import geometry as g
from monoprior.training.augment import AugmentConfig, augment_sample, color_jitter, flip_sample
from monoprior.training.data import (
    PriorStore,
    StepBatchSampler,
    TrainTuple,
    TupleDataset,
    build_tuples,
    resample_depth,
    split_tuples,
)


@pytest.fixture(scope="module")
def synth_seq():
    from monoprior.synthetic import SynthConfig, make_sequence, to_posed_sequence

    return to_posed_sequence(make_sequence(3, 0, SynthConfig(width=128, height=96, frames=48)))


# ------------------------------------------------------------------------------------ flip geometry


def _scene(seed=0, h=24, w=32):
    gen = torch.Generator().manual_seed(seed)
    K = torch.tensor([[30.0, 0, 14.2, 0], [0, 31.0, 12.7, 0], [0, 0, 1, 0], [0, 0, 0, 1]])[None]
    ref = torch.eye(4)[None]
    ref[0, :3, 3] = torch.tensor([0.1, -0.2, 0.3])
    ang = 0.15
    R = torch.tensor([[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]], dtype=torch.float32)
    src = ref.clone()
    src[0, :3, :3] = R
    src[0, :3, 3] += torch.tensor([0.25, 0.05, -0.02])
    feats = torch.rand(1, 5, h, w, generator=gen)
    return K, ref, src, feats


def _warp(feats, K, ref_world_T_cam, src_world_T_cam, depths):
    src_T_ref = g.relative_pose(g.invert_pose(src_world_T_cam), ref_world_T_cam)
    return g.plane_sweep_warp(feats, depths, g.invert_intrinsics(K), K, src_T_ref)


def test_flipped_tuple_warps_to_the_flipped_warp():
    """Mirror world: warping flipped source features with flipped K and poses gives the flipped warp."""
    K, ref, src, feats = _scene()
    w = feats.shape[-1]
    depths = torch.tensor([[0.7, 1.3, 2.9]])
    warped, valid, z = _warp(feats, K, ref, src, depths)
    Kf = g.flip_intrinsics_horizontal(K, w)
    warped_f, valid_f, z_f = _warp(torch.flip(feats, (-1,)), Kf, g.flip_pose_horizontal(ref), g.flip_pose_horizontal(src), depths)
    assert valid.float().mean() > 0.3  # the views overlap: the test compares real samples
    assert torch.allclose(warped_f, torch.flip(warped, (-1,)), atol=1e-4)
    assert torch.equal(valid_f, torch.flip(valid, (-1,)))
    assert torch.allclose(z_f, torch.flip(z, (-1,)), atol=1e-5)
    # negative controls: a flip that forgets the poses or the intrinsics is not the mirror image
    bad_pose, _, _ = _warp(torch.flip(feats, (-1,)), Kf, ref, src, depths)
    bad_K, _, _ = _warp(torch.flip(feats, (-1,)), K, g.flip_pose_horizontal(ref), g.flip_pose_horizontal(src), depths)
    ref_err = (warped_f - torch.flip(warped, (-1,))).abs().mean()
    assert (bad_pose - torch.flip(warped, (-1,))).abs().mean() > 100 * ref_err + 1e-3
    assert (bad_K - torch.flip(warped, (-1,))).abs().mean() > 100 * ref_err + 1e-3


def test_flipped_relative_poses_stay_rigid_and_distances_unchanged():
    K, ref, src, _ = _scene()
    rel = g.relative_pose(g.invert_pose(src), ref)
    rel_f = g.relative_pose(g.invert_pose(g.flip_pose_horizontal(src)), g.flip_pose_horizontal(ref))
    assert g.rigidity_error(rel_f[0].double().numpy()) is None
    for a, b in zip(g.pose_distance(rel), g.pose_distance(rel_f)):
        assert torch.allclose(a, b, atol=1e-6)


def _reprojection_residual(s: dict) -> float:
    """Fraction of keyframe GT points whose depth in source 0 disagrees with source 0's GT depth there."""
    d = s["depth_b1hw"][None]
    pts = g.backproject(torch.nan_to_num(d, nan=0.0), g.invert_intrinsics(s["K_b44"][None]))
    src_T_ref = g.relative_pose(s["src_cam_T_world_bs44"][None, 0], s["world_T_cam_b44"][None])
    p = g.transform_points(src_T_ref, pts.reshape(1, 3, -1))
    pix, z = g.project(p, s["src_K_bs44"][None, 0])
    h, w = d.shape[-2:]
    sd, inside = g.sample_at_pixels(torch.nan_to_num(s["src_depth_bs1hw"][None, 0], nan=0.0), pix.reshape(1, 2, h, w), mode="nearest")
    zz = z.reshape(1, 1, h, w)
    ok = inside & torch.isfinite(d) & (sd > 0) & (zz > 0)
    res = ((zz - sd)[ok].abs() / sd[ok])
    assert ok.float().mean() > 0.2
    return float((res > 0.03).float().mean())  # fraction of pixels that disagree by more than 3 %


def test_dataset_sample_is_geometrically_consistent_and_flip_keeps_it(synth_seq):
    tuples = build_tuples([synth_seq], num_sources=2)
    assert len(tuples) >= 5
    ds = TupleDataset([synth_seq], tuples, 64, 48)
    s = ds[0]
    assert s["image_b3hw"].shape == (3, 48, 64) and s["src_images_bs3hw"].shape == (2, 3, 48, 64)
    assert s["depth_b1hw"].shape == (1, 48, 64) and s["src_depth_bs1hw"].shape == (2, 1, 48, 64)
    assert s["K_b44"][0, 0] == pytest.approx(synth_seq.records[0].K_color[0, 0] / 2, rel=1e-6)
    assert 0.0 <= float(s["image_b3hw"].min()) and float(s["image_b3hw"].max()) <= 1.0
    # sources sorted by ascending pose distance to the keyframe (SimpleRecon's canonical order)
    t = tuples[0]
    dist = [g.pose_distance_np(synth_seq.records[j].world_T_cam, synth_seq.records[t.kf].world_T_cam)[0] for j in t.srcs]
    rel = g.relative_pose(s["src_cam_T_world_bs44"].double(), s["world_T_cam_b44"].double()[None])
    got = [float(v) for v in g.pose_distance(rel)[0]]
    assert got == pytest.approx(sorted(dist), abs=1e-4)
    r0 = _reprojection_residual(s)
    r1 = _reprojection_residual(flip_sample(s))
    print(r0, r1)
    assert r0 < 0.1 and abs(r1 - r0) < 0.02  # GT depths of keyframe and source agree through K and poses
    # a flip of the images alone (no K / pose flip) breaks the consistency
    broken = dict(s)
    broken["depth_b1hw"] = torch.flip(s["depth_b1hw"], (-1,))
    broken["src_depth_bs1hw"] = torch.flip(s["src_depth_bs1hw"], (-1,))
    rb = _reprojection_residual(broken)
    print(rb)
    assert rb > 3 * r0 + 0.1


def test_flip_sample_flips_priors_and_normals():
    h, w = 6, 8
    gen = torch.Generator().manual_seed(1)
    n = torch.randn(3, h, w, generator=gen)
    s = {
        "image_b3hw": torch.rand(3, h, w, generator=gen),
        "prior_depth_b1hw": torch.rand(1, h, w, generator=gen),
        "prior_normals_b3hw": n / n.norm(dim=0, keepdim=True),
        "prior_confidence_b2hw": torch.rand(2, h, w, generator=gen),
        "K_b44": torch.tensor([[5.0, 0, 3.2, 0], [0, 5, 2.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
        "world_T_cam_b44": torch.eye(4),
    }
    f = flip_sample(s)
    assert torch.equal(f["prior_depth_b1hw"], torch.flip(s["prior_depth_b1hw"], (-1,)))
    assert torch.equal(f["prior_confidence_b2hw"], torch.flip(s["prior_confidence_b2hw"], (-1,)))
    nf = torch.flip(s["prior_normals_b3hw"], (-1,))
    assert torch.equal(f["prior_normals_b3hw"][0], -nf[0]) and torch.equal(f["prior_normals_b3hw"][1:], nf[1:])
    assert f["K_b44"][0, 2] == pytest.approx(w - 1 - 3.2)
    # the flipped normals face the flipped camera exactly as the originals face theirs: n . ray is
    # the mirror image of the original map (x of both the normal and the ray change sign)
    dot = lambda samp: (samp["prior_normals_b3hw"] * g.camera_rays(h, w, g.invert_intrinsics(samp["K_b44"][None]))[0]).sum(0)  # noqa: E731
    assert torch.allclose(dot(f), torch.flip(dot(s), (-1,)), atol=1e-6)
    wrong = dict(f, prior_normals_b3hw=nf)  # flipped maps without negating x
    assert not torch.allclose(dot(wrong), torch.flip(dot(s), (-1,)), atol=1e-3)
    # flipping twice is the identity
    ff = flip_sample(f)
    for k in s:
        assert torch.allclose(ff[k], s[k], atol=1e-6), k


def test_model_sees_the_mirror_image_of_a_flipped_tuple(synth_seq):
    """Flip test on the real model's cost-volume inputs: for a flipped tuple every metadata part the
    matching MLP sees is the mirror image of the unflipped one (ray x components negated), and the
    prior-fusion inputs are flipped with normals' x negated. Features are a mirror-equivariant map
    of the images so the comparison is exact up to float noise."""
    from monoprior.model.config import ModelConfig
    from monoprior.model.cost_volume import CostVolumeGeometry, FeatureVolume

    cfg = ModelConfig(image_width=64, image_height=64, num_sources=2, num_depth_planes=6)
    ds = TupleDataset([synth_seq], build_tuples([synth_seq], num_sources=2), 64, 64)

    def parts(s):
        b = {k: v[None] for k, v in s.items() if torch.is_tensor(v) and v.ndim > 0}
        H = W = 64
        src_T_ref = g.relative_pose(b["src_cam_T_world_bs44"], b["world_T_cam_b44"][:, None])
        K4 = g.resize_intrinsics(b["K_b44"], (W, H), (16, 16))
        sK4 = g.resize_intrinsics(b["src_K_bs44"], (W, H), (16, 16))
        geo = CostVolumeGeometry(src_T_ref, g.invert_intrinsics(K4), sK4, 16, 16)
        feat = lambda im: F.avg_pool2d(im, 4)  # noqa: E731  (mirror-equivariant for W divisible by 4)
        fv = FeatureVolume(2, 3, cfg.matching_mlp_channels)
        depths = g.log_depth_planes(0.25, 5.0, 6)[None]
        return dict(fv.metadata_parts(feat(b["image_b3hw"]), feat(b["src_images_bs3hw"].flatten(0, 1)).unflatten(0, (1, 2)), depths, geo))

    s = ds[1]
    p0, p1 = parts(s), parts(flip_sample(s))
    assert p0["mask"].mean() > 0.3
    for name, a in p0.items():
        b = p1[name]
        if name == "pose":
            assert torch.allclose(a, b, atol=1e-5), name
            continue
        exp = torch.flip(a, (-1,))
        if name == "ref_ray":
            exp = exp * torch.tensor([-1.0, 1, 1]).view(1, 3, 1, 1, 1)
        if name == "src_rays":
            exp = exp * torch.tensor([-1.0, 1, 1] * 2).view(1, 6, 1, 1, 1)
        assert torch.allclose(b, exp, atol=2e-4), (name, float((b - exp).abs().max()))


# ------------------------------------------------------------------------------------ augmentation


def test_color_jitter_is_seeded_per_frame_and_keeps_range():
    img = torch.rand(3, 16, 16, generator=torch.Generator().manual_seed(0))
    cfg = AugmentConfig()
    a = color_jitter(img, cfg, torch.Generator().manual_seed(5))
    b = color_jitter(img, cfg, torch.Generator().manual_seed(5))
    c = color_jitter(img, cfg, torch.Generator().manual_seed(6))
    assert torch.equal(a, b) and not torch.allclose(a, c)
    assert a.min() >= 0 and a.max() <= 1
    none = color_jitter(img, AugmentConfig(brightness=0, contrast=0, saturation=0, hue=0), torch.Generator())
    assert torch.equal(none, img)
    s = {"image_b3hw": img, "src_images_bs3hw": torch.stack([img, img]), "K_b44": torch.eye(4)}
    out = augment_sample(s, AugmentConfig(flip_prob=0.0), torch.Generator().manual_seed(1))
    assert not torch.allclose(out["src_images_bs3hw"][0], out["src_images_bs3hw"][1])  # independent per frame


def test_augmented_samples_are_a_function_of_their_seed(synth_seq):
    tuples = build_tuples([synth_seq], num_sources=2)[:4]
    ds = TupleDataset([synth_seq], tuples, 32, 32, augment=AugmentConfig())
    a, b = ds[(2, 123)], ds[(2, 123)]
    for k in a:
        assert torch.equal(torch.nan_to_num(a[k]), torch.nan_to_num(b[k])), k
    flips = {bool(ds[(0, q)]["flipped"]) for q in range(12)}
    assert flips == {True, False}


# ------------------------------------------------------------------------------------ depth resampling


def test_resample_depth_nearest_and_registered_intrinsics():
    d = np.arange(48, dtype=np.float32).reshape(6, 8) + 1.0
    K = np.array([[8.0, 0, 3.5], [0, 8.0, 2.5], [0, 0, 1]])
    K2 = g.resize_intrinsics(torch.from_numpy(K), (8, 6), (4, 3)).numpy()
    out = resample_depth(d, K, K2, 4, 3, 0.0, 100.0)[0].numpy()
    # each output pixel is one of the 2x2 input pixels it covers (nearest)
    for v in range(3):
        for u in range(4):
            assert out[v, u] in d[2 * v:2 * v + 2, 2 * u:2 * u + 2]
    same = resample_depth(d, K, K, 8, 6, 0.0, 100.0)[0].numpy()
    assert np.array_equal(same, d)
    clipped = resample_depth(d, K, K, 8, 6, 5.0, 40.0)[0].numpy()
    assert np.isnan(clipped[d <= 5.0]).all() and np.isnan(clipped[d >= 40.0]).all()


# ------------------------------------------------------------------------------------ sampler, split


def test_step_sampler_resume_and_ranks():
    full = list(StepBatchSampler(10, 3, 8, seed=4))
    assert len(full) == 8 and all(len(b) == 3 for b in full)
    tail = list(StepBatchSampler(10, 3, 8, seed=4, start_batch=5))
    assert tail == full[5:]
    # each pass over the data is a permutation
    stream = [i for b in full for i, _ in b]
    assert sorted(stream[:10]) == list(range(10)) and sorted(stream[10:20]) == list(range(10))
    # two ranks split every global batch of 2 x 3
    r0 = list(StepBatchSampler(10, 3, 4, seed=4, rank=0, world_size=2))
    r1 = list(StepBatchSampler(10, 3, 4, seed=4, rank=1, world_size=2))
    glob = list(StepBatchSampler(10, 6, 4, seed=4))
    assert [a + b for a, b in zip(r0, r1)] == glob
    assert list(StepBatchSampler(10, 3, 8, seed=5)) != full


def test_split_tuples_is_deterministic_and_disjoint():
    ts = [TrainTuple(0, i, (i + 1,)) for i in range(20)]
    tr, va = split_tuples(ts, 0.2, seed=1)
    tr2, va2 = split_tuples(ts, 0.2, seed=1)
    assert tr == tr2 and va == va2 and len(va) == 4 and not set(tr) & set(va)


# ------------------------------------------------------------------------------------ prior cache


def test_prior_runs_once_per_frame(tmp_path, synth_seq):
    tuples = build_tuples([synth_seq], num_sources=2)[:3]
    store = PriorStore("learned", tmp_path / "cache", 32, 32)
    ds = TupleDataset([synth_seq], tuples, 32, 32, prior_store=store)
    n = ds.fill_prior_cache()
    assert n == len({t.kf for t in tuples}) and store.computed == n
    s = ds[0]
    assert s["prior_depth_b1hw"].shape == (1, 32, 32) and s["prior_normals_b3hw"].shape == (3, 32, 32)
    assert ds.fill_prior_cache() == 0  # everything cached
    # a fresh store (a DataLoader worker) reads the cache and never builds the network
    store2 = PriorStore("learned", tmp_path / "cache", 32, 32)
    store2._key = store.key
    ds2 = TupleDataset([synth_seq], tuples, 32, 32, prior_store=store2)
    s2 = ds2[0]
    assert store2.computed == 0 and store2._prior is None
    assert torch.equal(s2["prior_depth_b1hw"], s["prior_depth_b1hw"])


def _mirror_symmetric_model(cfg):
    """The real MPFModel at initialisation with mirror-symmetric weights where the cost volume and
    prior fusion need them: conv kernels averaged with their left-right mirror, and the weights that
    read x components of rays (matching MLP) and of prior normals (Confidencer) set to zero, the only
    inputs that change sign under a mirror."""
    from monoprior.model import MPFModel

    torch.manual_seed(0)
    m = MPFModel(cfg).eval()
    S, C = cfg.num_sources, cfg.matching_feat_dim
    sizes = [("ref_feats", C), ("warped", S * C), ("mask", S), ("src_depth", S), ("plane", 1), ("dot", S),
             ("ray_cos", S), ("ref_ray", 3), ("src_rays", 3 * S), ("pose", 3 * S)]
    offs, o = {}, 0
    for n, k in sizes:
        offs[n] = o
        o += k
    with torch.no_grad():
        for mod in m.modules():
            if isinstance(mod, torch.nn.Conv2d):
                mod.weight.copy_(0.5 * (mod.weight + mod.weight.flip(-1)))
        W = m.cost_volume.mlp.layers[0].weight
        assert W.shape[1] == o
        W[:, offs["ref_ray"]] = 0
        for s in range(S):
            W[:, offs["src_rays"] + 3 * s] = 0
        first = m.prior_fusion.confidencer.net[0]
        first.weight[:, 1] = 0  # channel order: log depth, normals (x, y, z), confidence (2), rgb (3), validity
        g = torch.Generator().manual_seed(2)
        for mod in m.prior_fusion.modules():  # the zero-initialised last Fusion-MLP layer: make it act
            if isinstance(mod, torch.nn.Linear) and not mod.weight.any():
                mod.weight.copy_(torch.randn(mod.weight.shape, generator=g))
                mod.bias.copy_(torch.randn(mod.bias.shape, generator=g))
    return m


def test_flip_augmentation_gives_the_flipped_cost_volume_of_the_real_model(synth_seq):
    """Flip acceptance test on the real network at initialisation: predicting on a flipped sample gives
    the flipped cost volume S and fused cost volume S' of the unflipped sample, up to float noise.
    (The final depth cannot be compared this way: stride-2 convolutions are not mirror-equivariant.)"""
    from monoprior.model import ModelConfig

    cfg = ModelConfig(image_width=64, image_height=64, num_sources=2, num_depth_planes=8, image_encoder="resnet18",
                      matching_stem_channels=16, matching_mlp_hidden=(8, 8), cv_encoder_channels=(8, 16, 16, 16),
                      decoder_channels=(8, 8, 8, 8), confidencer_channels=8, multiscale_fusion=False)
    model = _mirror_symmetric_model(cfg)
    ds = TupleDataset([synth_seq], build_tuples([synth_seq], num_sources=2), 64, 64)
    s = ds[1]
    gen = torch.Generator().manual_seed(1)
    # prior maps constant over the 4x4 cells of the cost-volume grid: the model nearest-resizes them to
    # 1/4, and nearest downsampling by an even factor picks a pixel right of the cell centre, which no
    # flip can mirror exactly (reported to the model's owner)
    up = lambda x: x.repeat_interleave(4, -1).repeat_interleave(4, -2)  # noqa: E731
    s["prior_depth_b1hw"] = up(F.avg_pool2d(torch.nan_to_num(s["depth_b1hw"], nan=2.0)[None], 4)[0] * (1 + 0.1 * torch.rand(1, 16, 16, generator=gen)))
    n = torch.randn(3, 16, 16, generator=gen)
    s["prior_normals_b3hw"] = up(n / n.norm(dim=0, keepdim=True))
    s["prior_confidence_b2hw"] = up(torch.rand(2, 16, 16, generator=gen))
    proj = torch.randn(cfg.matching_feat_dim, 3, generator=gen)

    def feats(img_n3hw):  # mirror-equivariant matching features (the encoder's stride-4 convs are not)
        return torch.einsum("cd,ndhw->nchw", proj, F.avg_pool2d(img_n3hw, 4))

    def run(sample):
        b = {k: v[None] for k, v in sample.items() if torch.is_tensor(v) and v.ndim > 0}
        b["matching_feats_bchw"] = feats(b["image_b3hw"])
        b["src_matching_feats_bschw"] = feats(b["src_images_bs3hw"][0])[None]
        with torch.no_grad():
            out = model(b)
        return out["cost_volume_bdhw"], out["fused_cost_volume_bdhw"]

    cv, fused = run(s)
    cv_f, fused_f = run(flip_sample(s))
    assert not torch.allclose(fused, cv)  # prior fusion acts
    err = lambda a, b: float((a - b).abs().max() / b.abs().max())  # noqa: E731
    assert err(cv_f, torch.flip(cv, (-1,))) < 1e-4
    assert err(fused_f, torch.flip(fused, (-1,))) < 1e-4
    # negative controls: images flipped without the pose/intrinsics flip; normals not negated
    images_only = dict(s)
    for k in ("image_b3hw", "src_images_bs3hw", "prior_depth_b1hw", "prior_normals_b3hw", "prior_confidence_b2hw"):
        images_only[k] = torch.flip(s[k], (-1,))
    assert err(run(images_only)[0], torch.flip(cv, (-1,))) > 1e-2
    no_neg = flip_sample(s)
    no_neg["prior_normals_b3hw"] = torch.flip(s["prior_normals_b3hw"], (-1,))
    assert err(run(no_neg)[1], torch.flip(fused, (-1,))) > 1e-3


def test_sequence_entries_expand_globs_and_list_files(tmp_path):
    from monoprior.training.run import expand_sequence_paths

    for name in ("scene_a", "scene_b", "other"):
        (tmp_path / name).mkdir()
    (tmp_path / "list.txt").write_text("# train split\nscene_b\n\n" + str(tmp_path / "other") + "  # absolute\n")
    got = expand_sequence_paths([str(tmp_path / "scene_*"), str(tmp_path / "list.txt"), str(tmp_path / "x")])
    assert got == [tmp_path / "scene_a", tmp_path / "scene_b", tmp_path / "scene_b", tmp_path / "other", tmp_path / "x"]
    from monoprior.io.errors import InputError

    with pytest.raises(InputError):
        expand_sequence_paths([str(tmp_path / "nothing_*")])


@pytest.mark.realdata
def test_real_icl_tuples_are_consistent_and_flip_keeps_it(icl_dir):
    """ICL-NUIM through the reader: crawler tuples of 8 frames whose GT depths agree across views
    through the resized intrinsics and poses, before and after the flip."""
    import warnings

    from monoprior.io.readers import read_sequence

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        seq = read_sequence(icl_dir).subset(range(0, 300))
    tuples = build_tuples([seq], num_sources=7)
    assert len(tuples) > 20
    ds = TupleDataset([seq], tuples, 256, 192)
    s = ds[len(tuples) // 2]
    assert s["src_images_bs3hw"].shape == (7, 3, 192, 256)
    r0, r1 = _reprojection_residual(s), _reprojection_residual(flip_sample(s))
    assert r0 < 0.03 and abs(r1 - r0) < 1e-3
