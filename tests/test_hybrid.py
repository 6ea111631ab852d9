"""The hybrid estimator (monoprior.model.hybrid, `monoprior run --model hybrid`): its metric scale comes
from the plane sweep's matches, whatever the network's scale; its depth is the network's where nothing
matches."""

from __future__ import annotations

import html
import json
from types import SimpleNamespace

import pytest
import torch
from test_geometric import CFG, _batch, _plane_scene, _rel_err
from torch import nn

from monoprior.model.geometric import GeometricDepthModel
from monoprior.model.hybrid import HYBRID_MODES, HybridConfig, HybridDepthModel


class ScaledGT(nn.Module):
    """A stand-in network that predicts the GT depth times ``factor`` (right structure, wrong scale)."""

    def __init__(self, gt_b1hw: torch.Tensor, factor: float):
        super().__init__()
        self.cfg = SimpleNamespace(image_width=256, image_height=192, num_sources=CFG.num_sources)
        self.gt, self.factor = gt_b1hw, factor

    def forward(self, batch, timings=None):
        return {"depth_pred_s0_b1hw": self.gt * self.factor, "cost_volume_bdhw": torch.zeros(1, 2, *self.gt.shape[-2:])}


@pytest.fixture(scope="module")
def half_plain():
    """A textured left half and a textureless right half of one plane at 2 m."""
    return _batch(_plane_scene(0.0, depth=2.0, plain_half=True))


@torch.no_grad()
def _hybrid(batch, gt, factor, mode):
    return HybridDepthModel(ScaledGT(gt, factor), GeometricDepthModel(CFG), HybridConfig(mode=mode))(batch)


@pytest.mark.parametrize("mode", [m for m in HYBRID_MODES if m != "network"])
def test_scale_comes_from_the_matches_not_the_network(half_plain, mode):
    batch, gt = half_plain
    outs = {f: _hybrid(batch, gt, f, mode) for f in (0.7, 1.3)}
    for f, out in outs.items():
        keep = out["match_mask_b1hw"] > 0.5
        assert 0.2 < keep.float().mean() < 0.8  # the textured half matches, the plain half does not
        assert out["prior_scale_b"].item() == pytest.approx(1.0 / f, rel=0.02)
        err = _rel_err(out["depth_pred_s0_b1hw"], gt)
        assert err.median() < 0.02, (mode, f)
        plain = ~keep
        assert _rel_err(out["depth_pred_s0_b1hw"], gt, plain).median() < 0.03  # scale carried into the holes
    a, b = (outs[f]["depth_pred_s0_b1hw"] for f in (0.7, 1.3))
    assert ((a - b).abs() / b).median() < 0.01  # the network's scale does not reach the output


def test_fill_keeps_the_matches_and_no_match_gives_the_network(half_plain):
    batch, gt = half_plain
    out = _hybrid(batch, gt, 1.3, "fill")
    keep = out["match_mask_b1hw"] > 0.5
    assert torch.equal(out["depth_pred_s0_b1hw"][keep], out["matched_depth_b1hw"][keep])
    net = ScaledGT(gt, 1.3)
    model = HybridDepthModel(net, GeometricDepthModel(CFG))
    none = torch.zeros_like(keep)
    ds, s, _ = model.combine(gt * 1.3, out["matched_depth_b1hw"], none, out["confidence_b1hw"], modes=HYBRID_MODES)
    assert s.item() == 1.0 and set(ds) == set(HYBRID_MODES)
    for mode in HYBRID_MODES:
        assert torch.allclose(ds[mode], gt * 1.3), mode  # nothing matched: the network's depth


def test_config_and_size_checks():
    with pytest.raises(ValueError, match="hybrid mode"):
        HybridConfig(mode="average")
    gt = torch.ones(1, 1, 96, 128)
    net = ScaledGT(gt, 1.0)
    net.cfg = SimpleNamespace(image_width=320, image_height=240, num_sources=4)
    with pytest.raises(ValueError, match="plane sweep runs at 256x192"):
        HybridDepthModel(net, GeometricDepthModel(CFG))


def test_monoprior_run_model_hybrid_end_to_end(tmp_path):
    from monoprior.cli.main import main
    from monoprior.synthetic import sample

    seq = tmp_path / "seq"
    sample(seq)
    out = tmp_path / "out"
    rc = main(["run", str(seq), "--out", str(out), "--model", "hybrid", "--hybrid-mode", "local",
               "--max-frames", "8", "--no-progress", "--frames", "all", "--no-fuse"])
    assert rc == 0
    run = json.loads((out / "run.json").read_text())
    assert run["fingerprint"]["model"] == "hybrid" and run["fingerprint"]["hybrid_config"]["mode"] == "local"
    assert run["fingerprint"]["mesh_from"] == "estimator" and "filter_config" not in run["fingerprint"]  # --no-fuse: no filter by default
    assert "hybrid (local): the plane sweep" in (out / "report.html").read_text()
    frames = json.loads((out / "frames.json").read_text())["frames"]
    scales = [f["scale"] for f in frames]  # where each frame's metric scale came from
    assert all(s["from"] in ("sweep", "fallback") and s["pixels"] >= 0 and s["factor"] > 0 for s in scales)
    assert any(s["from"] == "sweep" for s in scales)
    summary = json.loads((out / "frames.json").read_text())["summary"]["scale"]
    assert summary["frames"] == len(frames) and summary["from_sweep"] == sum(s["from"] == "sweep" for s in scales)
    assert "metric scale" in html.unescape((out / "report.html").read_text())
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["depth"]["prediction"]["abs_rel"] < 0.2  # measured 0.131 with the shipped weights; the sweep alone 0.248
    assert main(["run", str(seq), "--out", str(tmp_path / "o2"), "--model", "mpf", "--hybrid-mode", "fill", "--no-progress"]) == 2


def test_the_scale_record_says_where_each_frame_got_its_scale():
    from monoprior.pipeline.finish import scale_line, scale_summary

    assert scale_summary([{"frame_id": "0"}]) is None and scale_line(None) is None  # a model that does not rescale
    ents = [{"scale": {"factor": f, "pixels": n, "from": w}} for f, n, w in
            ((0.9, 900, "sweep"), (1.1, 800, "sweep"), (1.0, 700, "sweep"), (2.0, 10, "fallback"))]
    s = scale_summary(ents)
    assert s == {"frames": 4, "from_sweep": 3, "fallback": 1, "median_factor": 1.0, "min_factor": 0.9, "max_factor": 1.1}
    line = scale_line(s)
    assert "on 3 of 4 predicted frames" in line and "times 1.000" in line and "1 with too few matches took the monocular prior's" in line
    assert "weighed" not in line
    for e, w in zip(ents, (1.0, 0.2, 0.4, None)):
        e["scale"]["sweep_weight"] = w
    s = scale_summary(ents)
    assert s["median_sweep_weight"] == pytest.approx(0.4) and s["frames_leaning_on_network"] == 2
    assert "the sweep's weight 0.40 (median), under 0.5 on 2 frames" in scale_line(s)
    from monoprior.pipeline.finish import far_line

    assert far_line(s, None) is None  # no far-range network
    for e, x in zip(ents, (0.0, 0.2, 0.1, 0.0)):
        e["scale"]["far_extended"] = x
    s = scale_summary(ents)
    assert s["far_extended_mean"] == pytest.approx(0.075) and s["far_frames"] == 2
    assert "'mpf-lite-far' gave the depth of 7.5 % of the pixels" in far_line(s, "/w/mpf-lite-far.safetensors")
    assert "2 of 4 frames had any" in far_line(s, None)


def test_run_default_mesh_fuses_the_matches_stream(tmp_path, capsys):
    """``monoprior run SEQ``: the hybrid, its mesh from its matches and its network's depth rescaled to
    them (--mesh-from matches); --mesh-from chooses, --fuse-geometric is --mesh-from both, and
    contradictions are one line."""
    from monoprior.cli.main import main
    from monoprior.synthetic import sample

    seq = tmp_path / "seq"
    sample(seq)
    out = tmp_path / "out"
    assert main(["run", str(seq), "--out", str(out), "--max-frames", "10", "--no-progress", "--threads", "1"]) == 0
    fp = json.loads((out / "run.json").read_text())["fingerprint"]
    assert fp["model"] == "hybrid" and fp["mesh_from"] == "matches"
    assert (out / "mesh.ply").is_file() and any((out / "depth_geometric").iterdir())
    report = html.unescape((out / "report.html").read_text())
    assert "rescaled locally to them in their holes, filtered (--mesh-from matches" in report
    o2 = tmp_path / "o2"
    assert main(["run", str(seq), "--out", str(o2), "--max-frames", "10", "--no-progress", "--threads", "1", "--no-fuse",
                 "--mesh-from", "sweep"]) == 0
    assert json.loads((o2 / "run.json").read_text())["fingerprint"]["mesh_from"] == "sweep"
    args = ["run", str(seq), "--out", str(tmp_path / "x"), "--no-progress"]
    assert main([*args, "--fuse-geometric", "--mesh-from", "sweep"]) == 2
    assert "--fuse-geometric is --mesh-from both" in capsys.readouterr().err
    assert main([*args, "--model", "geometric", "--mesh-from", "sweep"]) == 2
    assert "use --filter" in capsys.readouterr().err


def _identical_sources(batch: dict) -> dict:
    """Every source is the keyframe itself (same image, same pose): the views decide nothing."""
    b = dict(batch)
    s = batch["src_images_bs3hw"].shape[1]
    b["src_images_bs3hw"] = batch["image_b3hw"][:, None].expand(-1, s, -1, -1, -1).clone()
    b["src_world_T_cam_bs44"] = batch["world_T_cam_b44"][:, None].expand(-1, s, -1, -1).clone()
    b["src_cam_T_world_bs44"] = batch["cam_T_world_b44"][:, None].expand(-1, s, -1, -1).clone()
    return b


@pytest.mark.parametrize("mode", ["blend", "frame"])
def test_the_prior_sets_the_scale_only_where_the_views_cannot(half_plain, mode):
    """Ambiguous views (identical sources): the output follows a prior scaled by 1.2 to 1.2 +- 0.05.
    Decisive views (the textured half seen from 4 sources): a prior off by 1.5x moves it by < 5 %."""
    batch, gt = half_plain
    model = HybridDepthModel(ScaledGT(gt, 0.8), GeometricDepthModel(CFG), HybridConfig(mode=mode))
    amb = _identical_sources(batch)
    with torch.no_grad():
        base = model({**amb, "prior_depth_b1hw": gt})
        assert (base["match_mask_b1hw"] > 0).sum() < CFG.min_scale_pixels  # nothing to match on
        assert not bool(base["scale_from_sweep_b"][0]) and int(base["scale_pixels_b"][0]) < CFG.min_scale_pixels
        up = model({**amb, "prior_depth_b1hw": gt * 1.2})
        r = (up["depth_pred_s0_b1hw"] / base["depth_pred_s0_b1hw"]).median().item()
        assert r == pytest.approx(1.2, abs=0.05)
        assert _rel_err(base["depth_pred_s0_b1hw"], gt).median() < 0.01  # the prior's metric scale, the network's shape
        dec = model({**batch, "prior_depth_b1hw": gt})
        off = model({**batch, "prior_depth_b1hw": gt * 1.5})
    assert bool(dec["scale_from_sweep_b"][0]) and int(dec["scale_pixels_b"][0]) == int((dec["match_mask_b1hw"] > 0).sum())
    moved = ((off["depth_pred_s0_b1hw"] - dec["depth_pred_s0_b1hw"]).abs() / dec["depth_pred_s0_b1hw"]).median().item()
    assert moved < 0.05
    net_only = HybridDepthModel(ScaledGT(gt, 0.8), GeometricDepthModel(CFG), HybridConfig(mode=mode, fallback_scale="network"))
    with torch.no_grad():
        own = net_only({**amb, "prior_depth_b1hw": gt * 1.2})["depth_pred_s0_b1hw"]
    assert torch.allclose(own, gt * 0.8)  # fallback "network": its own scale, the prior ignored


def test_sources_that_disagree_hand_the_scale_to_the_fallback(half_plain):
    """network_scale_sigma: the frame's log scale is the inverse-variance mean of the sweep's (its error
    the sources' spread) and the fallback's (its error sigma). Agreeing sources keep the sweep's scale;
    a source whose baseline is off by 1.5x moves the scale towards the network's own by the weight."""
    from monoprior.geometry import invert_pose

    batch, gt = half_plain
    sweep = GeometricDepthModel(CFG)
    plain = HybridDepthModel(ScaledGT(gt, 0.8), sweep, HybridConfig(mode="frame"))
    trust = HybridDepthModel(ScaledGT(gt, 0.8), sweep, HybridConfig(mode="frame", network_scale_sigma=0.05))
    T = batch["src_world_T_cam_bs44"].clone()
    T[0, 1, :3, 3] *= 1.5
    bad = {**batch, "src_world_T_cam_bs44": T, "src_cam_T_world_bs44": invert_pose(T)}
    with torch.no_grad():
        a, b = plain(batch), trust(batch)
        assert "sweep_weight_b" not in a and b["sweep_weight_b"].item() > 0.9  # agreeing sources
        assert b["prior_scale_b"].item() == pytest.approx(1 / 0.8, rel=0.02)
        p, t = plain(bad), trust(bad)
    spread = t["scale_spread_b"].item()
    assert spread > 0.1  # one of four sources 1.5x off
    w = 0.05 ** 2 / (0.05 ** 2 + spread ** 2)
    assert t["sweep_weight_b"].item() == pytest.approx(w, rel=1e-4) and p["scale_spread_b"].item() == pytest.approx(spread)
    s_sweep = p["prior_scale_b"].item()  # the sweep's own scale; the fallback's is 1 (the network's own)
    assert t["prior_scale_b"].item() == pytest.approx(s_sweep ** w, rel=1e-4)
    assert torch.allclose(t["depth_pred_s0_b1hw"], gt * 0.8 * s_sweep ** w, rtol=1e-4)
    with pytest.raises(ValueError, match="network_scale_sigma"):
        HybridConfig(network_scale_sigma=0.0)


def test_the_runs_plane_sweep_options_reach_the_hybrids_sweep_at_the_networks_size():
    """--estimator.geometric.* set the hybrid's own plane sweep (and so its scale and the adaptation's
    pseudo-labels); its input size and sources stay the network's. Without them it is the default sweep."""
    import warnings

    from monoprior.model import get_config
    from monoprior.model.geometric import GeometricConfig
    from monoprior.model.hybrid import hybrid_geometric_config
    from monoprior.pipeline.config import build_model

    net_cfg = get_config("lite")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # untrained weights: only the sweep's settings are looked at
        tuned, _ = build_model(None, net_cfg, kind="hybrid", geometric=GeometricConfig(min_score=0.5, image_width=64, num_sources=2))
        plain, _ = build_model(None, net_cfg, kind="hybrid")
    g = tuned.sweep.cfg
    assert g.min_score == 0.5 and (g.image_width, g.image_height, g.num_sources) == (net_cfg.image_width, net_cfg.image_height, net_cfg.num_sources)
    assert plain.sweep.cfg == hybrid_geometric_config(net_cfg) == GeometricConfig(
        image_width=net_cfg.image_width, image_height=net_cfg.image_height, num_sources=net_cfg.num_sources)


def test_the_frames_scale_leaves_out_matches_the_network_puts_beyond_the_sweeps_planes():
    """scale_far_fraction: a far wall that the network puts at 6 m and the sweep's 5 m planes can only
    "match" at 4.5 m is no measurement of the scale; the near half (network and sweep agree) sets it."""
    gt = torch.full((1, 1, 96, 128), 2.0)
    net = gt.clone()
    net[..., 64:] = 6.0
    matched = gt.clone()
    matched[..., 64:] = 4.5  # censored by the planes' far end
    keep = torch.ones_like(gt, dtype=torch.bool)
    conf = torch.ones_like(gt)
    sweep = GeometricDepthModel(CFG)
    scales = {}
    for frac in (None, 0.8):
        model = HybridDepthModel(ScaledGT(gt, 1.0), sweep, HybridConfig(mode="frame", scale_far_fraction=frac))
        out, scale, _ = model.combine(net, matched, keep, conf)
        scales[frac] = float(scale[0])
    assert scales[0.8] == pytest.approx(1.0)  # the matches inside the planes agree with the network
    assert scales[None] < 0.9  # every match: the far wall's censored matches pull the frame nearer
    with pytest.raises(ValueError, match="scale_far_fraction"):
        HybridConfig(scale_far_fraction=1.5)


class CutGT(nn.Module):
    """A stand-in network with planes to ``max_depth``: the GT depth times ``factor``, cut at ``cut_m``."""

    def __init__(self, gt_b1hw: torch.Tensor, factor: float, max_depth: float, cut_m: float | None = None):
        super().__init__()
        self.cfg = SimpleNamespace(image_width=256, image_height=192, num_sources=CFG.num_sources, max_depth=max_depth)
        self.gt, self.factor, self.cut = gt_b1hw, factor, cut_m

    def forward(self, batch, timings=None):
        d = self.gt * self.factor
        if self.cut is not None:
            d = d.clamp(max=self.cut)
        return {"depth_pred_s0_b1hw": d, "cost_volume_bdhw": torch.zeros(1, 2, *self.gt.shape[-2:])}


def test_the_far_network_extends_the_output_only_where_the_networks_depth_is_cut():
    """far_weights: a hall whose back half lies at 8 m, beyond the network's 5 m planes (its depth stops at
    4.9 m there); the far network (planes to 10 m) has the structure but a 25 % wrong scale. Where both
    networks are inside 80 % of the network's planes the output is unchanged to the bit; where either is
    beyond, the far depth aligned to the output on the pixels both put inside: 8 m, not 4.9 m nor 10 m."""
    gt = torch.full((1, 1, 96, 128), 2.0)
    gt[..., 64:] = 8.0
    net = gt.clamp(max=4.9)
    far = gt * 1.25
    cfg = HybridConfig(mode="frame", far_weights="far.safetensors")
    model = HybridDepthModel(CutGT(gt, 1.0, 5.0, 4.9), GeometricDepthModel(CFG), cfg, far_network=CutGT(gt, 1.25, 10.0))
    out, far_scale, share = model.extend_far(net, net, far, torch.ones(1))
    assert torch.equal(out[..., :64], net[..., :64])
    assert far_scale.item() == pytest.approx(0.8)
    assert torch.allclose(out[..., 64:], gt[..., 64:])
    assert share.item() == pytest.approx(0.5)
    # compressed short of the cut (3.9 m): the far network, which sees the wall beyond it, marks it cut
    squeezed = gt.clamp(max=3.9)
    out, far_scale, _ = model.extend_far(squeezed, squeezed, far, torch.ones(1))
    assert far_scale.item() == pytest.approx(0.8) and torch.allclose(out[..., 64:], gt[..., 64:])
    # a far network that puts the cut pixels nearer than the network's cut never pulls them in
    out, _, _ = model.extend_far(net, net, torch.where(gt > 5, torch.full_like(gt, 3.0), far), torch.ones(1))
    assert torch.equal(out, net)
    # no uncut pixel to align on: the far depth takes the frame's metric scale (what scaled the network)
    out, far_scale, share = model.extend_far(net[..., 64:] * 1.1, net[..., 64:], far[..., 64:], torch.full((1,), 1.1))
    assert far_scale.item() == pytest.approx(1.1) and share.item() == 1.0
    with pytest.raises(ValueError, match="far_fraction"):
        HybridConfig(far_fraction=0.0)
    with pytest.raises(ValueError, match="no farther"):
        HybridDepthModel(CutGT(gt, 1.0, 5.0), GeometricDepthModel(CFG), cfg, far_network=CutGT(gt, 1.0, 5.0))


def test_a_room_inside_the_networks_planes_gets_exactly_the_depth_it_had_without_the_far_network(half_plain):
    """The whole forward pass: a plane at 2 m that both networks put inside the network's planes (the far
    one at another scale, 3 m) gets no pixel changed; the far network only records its own depth and that it
    extended nothing."""
    batch, gt = half_plain
    with torch.no_grad():
        plain = HybridDepthModel(CutGT(gt, 0.8, 5.0), GeometricDepthModel(CFG), HybridConfig(mode="frame"))(batch)
        ext = HybridDepthModel(CutGT(gt, 0.8, 5.0), GeometricDepthModel(CFG), HybridConfig(mode="frame", far_weights="x"),
                               far_network=CutGT(gt, 1.5, 10.0))(batch)
    assert torch.equal(ext["depth_pred_s0_b1hw"], plain["depth_pred_s0_b1hw"])
    assert ext["far_extended_b"].item() == 0.0 and torch.equal(ext["far_depth_s0_b1hw"], gt * 1.5)
    assert "far_depth_s0_b1hw" not in plain
    from monoprior.pipeline.online import _frame_scale  # frames.json says what the far network did, frame by frame

    rec = _frame_scale(ext)
    assert rec["far_extended"] == 0.0 and rec["far_scale"] == pytest.approx(ext["far_scale_b"].item(), abs=1e-4)
    assert "far_extended" not in _frame_scale(plain)


def test_build_model_loads_the_far_network_at_the_networks_size_and_refuses_one_that_reaches_no_farther(tmp_path):
    import dataclasses
    import warnings

    from monoprior.io.errors import InputError
    from monoprior.model import MPFModel, get_config, save_weights
    from monoprior.pipeline.config import build_model

    lite = get_config("lite")
    for name, depth in (("far", 10.0), ("near", 5.0)):
        torch.manual_seed(0)
        save_weights(MPFModel(dataclasses.replace(lite, max_depth=depth)), tmp_path / f"{name}.safetensors")
    size = lambda wh, multiple: (wh[0] // 2 // multiple * multiple, wh[1] // 2 // multiple * multiple)  # noqa: E731
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # untrained network: only the far network's loading is looked at
        model, _ = build_model(None, lite, kind="hybrid", size=size,
                               hybrid=HybridConfig(far_weights=str(tmp_path / "far.safetensors")))
        assert model.far_network.cfg.max_depth == 10.0
        assert (model.far_network.cfg.image_width, model.far_network.cfg.image_height) == (model.cfg.image_width, model.cfg.image_height) \
            == size((lite.image_width, lite.image_height), 32)
        with pytest.raises(InputError, match="far-weights: the far network's planes end at 5 m, no farther"):
            build_model(None, lite, kind="hybrid", hybrid=HybridConfig(far_weights=str(tmp_path / "near.safetensors")))


def test_far_weights_auto_takes_the_registered_far_network_for_the_prior_and_none_leaves_it_out():
    """`--estimator.hybrid.far-weights auto` names the far-range network registered for the run's prior
    (mpf-lite-far for the learned prior; none for FastDepth, which has none); `none` (and run's default)
    leaves it out, and `--model mpf` with the default hybrid settings is no conflict."""
    from monoprior.cli.cmd_run import config_from_argv
    from monoprior.evaluation.weights_registry import FAR_AUTO, far_weights_for, registered_weights
    assert config_from_argv(["seq", "--out", "o"]).estimator.hybrid == HybridConfig() and HybridConfig().far_weights is None
    assert config_from_argv(["seq", "--out", "o", "--estimator.hybrid.far-weights", "auto"]).estimator.hybrid.far_weights == FAR_AUTO
    assert config_from_argv(["seq", "--out", "o", "--estimator.hybrid.far-weights", "none"]).estimator.hybrid.far_weights is None
    config_from_argv(["seq", "--out", "o", "--model", "mpf"]).check()  # the default hybrid settings are not "set"
    assert far_weights_for("fastdepth") is None and far_weights_for(None) is None
    if "mpf-lite-far" in registered_weights():
        assert far_weights_for("learned") == "mpf-lite-far"


def test_the_far_networks_cached_features_are_its_own_and_give_the_depth_it_computes_without_them():
    """With a far network the online cache holds both networks' matching features, joined on the channels:
    each network gets its own part, so the output equals the pass that computes every feature itself, and
    features of the network alone (a cache without the far part) leave the far network to compute its own."""
    import dataclasses

    from monoprior.model import MPFModel, get_config

    lite = dataclasses.replace(get_config("lite"), image_width=128, image_height=96, num_sources=2)
    torch.manual_seed(0)
    net, far = MPFModel(lite).eval(), MPFModel(dataclasses.replace(lite, max_depth=10.0)).eval()
    model = HybridDepthModel(net, config=HybridConfig(far_weights="x"), far_network=far).eval()
    g = torch.Generator().manual_seed(1)
    K = torch.tensor([[100.0, 0, 64, 0], [0, 100.0, 48, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    poses = [torch.eye(4) for _ in range(3)]
    for k, p in enumerate(poses[1:]):
        p[0, 3] = 0.05 * (k + 1)
    batch = {"image_b3hw": torch.rand(1, 3, 96, 128, generator=g), "K_b44": K[None],
             "src_images_bs3hw": torch.rand(1, 2, 3, 96, 128, generator=g), "src_K_bs44": K[None, None].expand(1, 2, 4, 4),
             "world_T_cam_b44": poses[0][None], "cam_T_world_b44": poses[0][None],
             "src_world_T_cam_bs44": torch.stack(poses[1:])[None], "src_cam_T_world_bs44": torch.stack([p.inverse() for p in poses[1:]])[None],
             "prior_depth_b1hw": 1 + 2 * torch.rand(1, 1, 96, 128, generator=g),
             "prior_normals_b3hw": torch.nn.functional.normalize(torch.rand(1, 3, 96, 128, generator=g) - 0.5, dim=1),
             "prior_confidence_b2hw": torch.rand(1, 2, 96, 128, generator=g)}
    with torch.no_grad():
        plain = model(batch)["depth_pred_s0_b1hw"]
        joined = model.compute_matching_features(torch.cat([batch["image_b3hw"], batch["src_images_bs3hw"][0]]))
        assert joined.shape[1] == 2 * lite.matching_feat_dim
        cached = model({**batch, "matching_feats_bchw": joined[:1], "src_matching_feats_bschw": joined[1:][None]})
        own = net.compute_matching_features(torch.cat([batch["image_b3hw"], batch["src_images_bs3hw"][0]]))
        alone = model({**batch, "matching_feats_bchw": own[:1], "src_matching_feats_bschw": own[1:][None]})
    assert torch.allclose(cached["depth_pred_s0_b1hw"], plain, atol=1e-5)
    assert torch.allclose(alone["depth_pred_s0_b1hw"], plain, atol=1e-5)
    assert torch.allclose(cached["far_depth_s0_b1hw"], alone["far_depth_s0_b1hw"], atol=1e-5)
