"""Test-time adaptation (``monoprior adapt``, ``run --adapt``; docs/adapt.md) on the built-in synthetic
sample (40 frames, 5 keyframe tuples) with a tiny MPF model: the photometric loss falls, a wrong
global scale comes back, rejected pixels never become pseudo-labels, and a killed adaptation
leaves its folder readable and completes on ``--resume``."""

from __future__ import annotations

import dataclasses
import json
import math
import warnings

import numpy as np
import pytest
import torch

from monoprior.cli.cmd_adapt import run_adaptation
from monoprior.fusion.consistency import filter_depth_sequence
from monoprior.geometry import resize_nearest
from monoprior.io.errors import InputError
from monoprior.io.readers import read_sequence
from monoprior.losses.selfsup import identity_error, pseudo_label_loss, reprojection_loss, ssim_dissimilarity
from monoprior.model import MPFModel, ModelConfig, load_weights, save_weights
from monoprior.model.geometric import GeometricConfig, GeometricDepthModel
from monoprior.pipeline import RunConfig
from monoprior.pipeline.adapt_data import _pseudo_raw, gather_tuples, prepare_tuples, pseudo_label_filter_config
from monoprior.priors import get_prior
from monoprior.training.adapt import (CARD_FILE, STATE_FILE, WEIGHTS_FILE, AdaptConfig, FeatureCache, adaptation_losses,
                                      read_card, read_state, split_tuples, trained_parameters)

TINY = ModelConfig(name="tiny", image_width=128, image_height=96, num_sources=3, num_depth_planes=16,
                   image_encoder="mobilenet_v2", matching_feat_dim=8, matching_stem_channels=16, matching_mlp_hidden=(16,),
                   cv_encoder_channels=(16, 16, 32, 32), decoder_channels=(8, 16, 16, 32), confidencer_channels=8,
                   cost_volume_path="fast", prior_fusion=False, multiscale_fusion=True, virtual_plane_loss=False)


def _adapt(seq, weights, out, **kw):
    resume = kw.pop("resume", False)
    hook = kw.pop("step_hook", None)
    run_opts = kw.pop("run_opts", {})
    kw.setdefault("time_s", 120.0)
    cfg = RunConfig.from_options(str(seq), str(out), model="mpf", weights=str(weights), prior="none", progress=False, **run_opts)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return run_adaptation(cfg, AdaptConfig(**kw), out, resume=resume, progress=False, step_hook=hook)


@pytest.fixture(scope="module")
def setup(sample_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp("adapt")
    torch.manual_seed(0)
    weights = root / "tiny.safetensors"
    save_weights(MPFModel(TINY), weights)
    seq = read_sequence(sample_dir)
    data = gather_tuples(seq, TINY.image_width, TINY.image_height, TINY.num_sources)
    prepare_tuples(data, get_prior("none"))
    gt = {t.index: torch.from_numpy(resize_nearest(seq.load_depth(seq.records[t.index]), data.s0_hw)) for t in data.tuples}
    return root, weights, sample_dir, data, gt


def _log_ratios(model, data, gt, where=None) -> torch.Tensor:
    """log(pred / GT) at s0 over the tuples' valid GT pixels (``where(t, ok)``: a narrower pixel set)."""
    cache = FeatureCache(model.eval(), data, "cpu")
    out = []
    with torch.no_grad():
        for t in data.tuples:
            d = model(cache.batch(data, t))["depth_pred_s0_b1hw"][0, 0]
            g = gt[t.index]
            ok = torch.isfinite(g) & (g > 0.1)
            if where is not None:
                ok = where(t, ok)
            out.append(torch.log(d[ok] / g[ok]))
    return torch.cat(out)


def _scale(model, data, gt, where=None) -> float:
    return float(torch.exp(_log_ratios(model, data, gt, where).median()))


def test_tuples_and_pseudo_labels_follow_the_runs_scene_scale(setup):
    """With the run's depth-range scale (run --depth-range: a close-up scaled up to the planes), the
    adaptation sees the scene as the run's network does: the buffer selects on the scaled translations,
    the poses are scaled, and the plane sweep's pseudo-labels come out in the scaled units."""
    _, _, sample, data, _ = setup
    seq = read_sequence(sample)
    half = gather_tuples(seq, TINY.image_width, TINY.image_height, TINY.num_sources, scene_scale=0.5)
    assert half.scene_scale == 0.5 and 0 < len(half.tuples) < len(data.tuples)  # half the motion: fewer keyframes
    for k, (_, _, T) in half.frames.items():
        want = np.asarray(seq.records[k].world_T_cam, dtype=np.float64)
        assert np.allclose(T[:3, :3], want[:3, :3]) and np.allclose(T[:3, 3], 0.5 * want[:3, 3])
    # a tuple's pseudo-labels in the scaled units: half those of the same tuple in the real scene's metres
    geo = GeometricDepthModel(GeometricConfig(image_width=TINY.image_width, image_height=TINY.image_height,
                                              num_sources=TINY.num_sources, min_depth=0.1, max_depth=5.0)).eval()
    scaled = half.batch(half.tuples[len(half.tuples) // 2])
    real = dict(scaled)
    for k in ("world_T_cam_b44", "src_world_T_cam_bs44"):
        real[k] = scaled[k].clone()
        real[k][..., :3, 3] *= 2.0
    real["cam_T_world_b44"], real["src_cam_T_world_bs44"] = torch.linalg.inv(real["world_T_cam_b44"]), torch.linalg.inv(real["src_world_T_cam_bs44"])
    with torch.no_grad():
        a, b = _pseudo_raw(geo, scaled), _pseudo_raw(geo, real)
    both = (a > 0) & (b > 0)
    assert both.float().mean() > 0.2 and float((a[both] / b[both]).median()) == pytest.approx(0.5, rel=0.02)


def test_pseudo_labels_stop_short_of_the_sweeps_far_plane_when_asked(setup):
    """--adapt-pseudo-far: no pseudo-label at or beyond that share of the sweep's far plane; the labels
    inside it are the same matches."""
    _, _, _, data, _ = setup
    geo = GeometricDepthModel(GeometricConfig(image_width=TINY.image_width, image_height=TINY.image_height,
                                              num_sources=TINY.num_sources)).eval()
    batch = data.batch(data.tuples[len(data.tuples) // 2])
    with torch.no_grad():
        every = _pseudo_raw(geo, batch)
        far_m = float(every[every > 0].quantile(0.5))  # a cut inside the sample's depths, so both sides are populated
        cut = _pseudo_raw(geo, batch, far_m)
    assert (every >= far_m).any() and not (cut >= far_m).any()
    inside = (every > 0) & (every < far_m)
    assert torch.equal(cut[inside], every[inside]) and (cut > 0).sum() == inside.sum()
    assert AdaptConfig().fingerprint() == {k: v for k, v in AdaptConfig(pseudo_far_fraction=0.8).fingerprint().items()
                                           if k != "pseudo_far_fraction"}  # unset: the fingerprint of older adaptations
    with pytest.raises(InputError, match="--adapt-pseudo-far"):
        AdaptConfig(pseudo_far_fraction=1.5).validate()


def test_a_scene_5x_smaller_at_a_5x_smaller_depth_range_adapts_as_the_original(setup, tmp_path):
    """The sample with every camera translation divided by 5, run at a depth range 5x smaller (scale 5),
    is the original in the network's units: the same tuples and the same adapted weights."""
    import shutil

    root, weights, sample, _, _ = setup
    small = tmp_path / "small"
    shutil.copytree(sample, small)
    rows = np.loadtxt(small / "poses.txt")
    rows[:, [3, 7, 11]] /= 5.0
    np.savetxt(small / "poses.txt", rows, fmt="%.9g")
    kw = dict(time_s=600.0, max_epochs=2.0, min_gain=0.0, lr=1e-3, dtype="float32")
    a = _adapt(sample, weights, tmp_path / "a", run_opts={"depth_range": ("0.25", "5.0")}, **kw)
    b = _adapt(small, weights, tmp_path / "b", run_opts={"depth_range": ("0.05", "1.0")}, **kw)
    assert "scene_scale" not in a["fingerprint"] and b["fingerprint"]["scene_scale"] == pytest.approx(5.0)
    assert a["tuples"] == b["tuples"] and a["steps"] == b["steps"] > 0
    wa, wb = load_weights(tmp_path / "a" / WEIGHTS_FILE).state_dict(), load_weights(tmp_path / "b" / WEIGHTS_FILE).state_dict()
    start = load_weights(weights).state_dict()
    moved = max(float((wa[k] - start[k]).abs().max()) for k in wa if wa[k].is_floating_point())
    differ = max(float((wa[k] - wb[k]).abs().max()) for k in wa if wa[k].is_floating_point())
    assert moved > 5e-3 and differ < 0.01 * moved, (moved, differ)  # both adapted, and alike


# ------------------------------------------------------------------------------------------ losses
def test_photometric_loss_prefers_the_true_depth_to_a_mis_scaled_one(setup):
    _, _, _, data, gt = setup
    from monoprior.training.adapt import _s0

    t = data.tuples[2]
    b = data.batch(t)
    g = _s0(b, data.s0_hw)
    d = gt[t.index][None, None].clone()
    d = torch.where(torch.isfinite(d) & (d > 0), d, torch.full_like(d, 3.0))
    true, used = reprojection_loss(d, g["image"], g["src"], g["K"], g["src_K"], g["src_T_ref"], automask=False)
    wrong, _ = reprojection_loss(d * 1.3, g["image"], g["src"], g["K"], g["src_K"], g["src_T_ref"], automask=False)
    assert used.float().mean() > 0.5
    assert true < 0.8 * wrong


def test_ssim_is_monodepth2s_3x3_ssim_and_one_for_identical_images():
    g = torch.Generator().manual_seed(0)
    x, y = torch.rand(2, 3, 12, 15, generator=g, dtype=torch.float64), torch.rand(2, 3, 12, 15, generator=g, dtype=torch.float64)
    xp, yp = (torch.nn.functional.pad(t, (1, 1, 1, 1), mode="reflect") for t in (x, y))
    pool = lambda t: torch.nn.functional.avg_pool2d(t, 3, 1)  # noqa: E731 - Monodepth2's own formulation
    mx, my = pool(xp), pool(yp)
    sx, sy, sxy = pool(xp * xp) - mx**2, pool(yp * yp) - my**2, pool(xp * yp) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    ref = torch.clamp((1 - (2 * mx * my + c1) * (2 * sxy + c2) / ((mx**2 + my**2 + c1) * (sx + sy + c2))) / 2, 0, 1)
    assert torch.allclose(ssim_dissimilarity(x, y), ref, atol=1e-12)
    assert float(ssim_dissimilarity(x, x).abs().max()) < 1e-12


def test_a_precomputed_identity_error_gives_the_same_loss_and_mask(setup):
    _, _, _, data, gt = setup
    from monoprior.training.adapt import _s0

    t = data.tuples[2]
    g = _s0(data.batch(t), data.s0_hw)
    d = gt[t.index][None, None].clone()
    d = torch.where(torch.isfinite(d) & (d > 0), d, torch.full_like(d, 3.0)) * 1.1
    args = (d, g["image"], g["src"], g["K"], g["src_K"], g["src_T_ref"])
    loss, used = reprojection_loss(*args)
    ident = identity_error(g["image"], g["src"])
    loss2, used2 = reprojection_loss(*args, identity_b1hw=ident)
    assert float(loss) == float(loss2) and torch.equal(used, used2)
    assert 0 < used.float().mean() < 1  # the mask acts: some pixels are explained by the un-warped sources, not all


def test_automask_drops_pixels_a_still_camera_explains():
    # every source equals the keyframe: the un-warped error is 0 everywhere, so no pixel is used
    img = torch.rand(1, 3, 24, 32)
    K = torch.eye(4)[None]
    K[0, 0, 0] = K[0, 1, 1] = 30.0
    K[0, 0, 2], K[0, 1, 2] = 15.5, 11.5
    T = torch.eye(4)[None, None].repeat(1, 2, 1, 1)
    T[:, :, 0, 3] = 0.05
    loss, used = reprojection_loss(torch.full((1, 1, 24, 32), 2.0), img, img[:, None].repeat(1, 2, 1, 1, 1), K,
                                   K[:, None].repeat(1, 2, 1, 1), T)
    assert not used.any() and float(loss) == 0.0


def test_rejected_pixels_get_no_loss_and_no_gradient():
    label = torch.full((1, 1, 8, 8), 2.0)
    label[..., :4, :] = float("nan")  # the filter rejected the top half
    pred = torch.zeros(1, 1, 8, 8, requires_grad=True)
    loss, n = pseudo_label_loss(pred, label)
    loss.backward()
    assert n == 32
    assert torch.all(pred.grad[..., :4, :] == 0) and torch.all(pred.grad[..., 4:, :] != 0)
    # whatever the prediction is at rejected pixels, the loss is the same
    other = pred.detach().clone()
    other[..., :4, :] = 100.0
    assert float(pseudo_label_loss(other, label)[0]) == float(loss.detach())


def test_pseudo_labels_are_exactly_the_filter_output(setup):
    """Every labelled pixel passed the consistency filter; every pixel it rejected (or the plane
    sweep did not match) is NaN in the labels, and the training losses never read it."""
    _, _, _, data, _ = setup
    geo = GeometricDepthModel(GeometricConfig(image_width=data.width, image_height=data.height, num_sources=data.num_sources)).eval()
    frames, raws = [], []
    with torch.no_grad():
        for pos, t in enumerate(data.tuples):
            raw = _pseudo_raw(geo, data.batch(t)).numpy()
            raws.append(raw)
            frames.append((pos, raw, data.pseudo_K_33(t), data.frames[t.index][2]))
    filtered = filter_depth_sequence(frames, pseudo_label_filter_config())
    rejected_total = 0
    for (pos, f), raw, t in zip(filtered, raws, data.tuples):
        lab = t.pseudo_depth_b1hw[0, 0].float().numpy()
        kept = np.isfinite(f)
        assert np.array_equal(np.isfinite(lab), kept)  # labels exist exactly where the filter kept a pixel
        np.testing.assert_allclose(lab[kept], f[kept], rtol=1e-3)  # (float16 storage)
        rejected_total += int(((raw > 0) & ~kept).sum())
    assert rejected_total > 0, "the test needs pixels the filter rejected"
    assert data.label_stats()["labelled_share"] > 0.02
    # the adaptation loss of a tuple ignores the prediction at unlabelled pixels entirely
    torch.manual_seed(0)
    model = MPFModel(TINY).eval()
    cache = FeatureCache(model, data, "cpu")
    t = data.tuples[2]
    b = cache.batch(data, t)
    outs = model(b)
    ld = outs["log_depth_pred_s0_b1hw"].detach().clone().requires_grad_(True)
    cfg = AdaptConfig(photometric_weight=0.0, smoothness_weight=0.0, scales=1)
    adaptation_losses({"log_depth_pred_s0_b1hw": ld}, b, t.pseudo_depth_b1hw, cfg)["loss"].backward()
    unlabelled = ~torch.isfinite(t.pseudo_depth_b1hw.float())
    assert unlabelled.any() and torch.all(ld.grad[unlabelled] == 0)


def test_split_holds_out_inner_keyframes():
    assert split_tuples(4) == ([0, 1, 2, 3], [])
    train, held = split_tuples(20)
    assert len(held) == 2 and 0 not in held and 19 not in held and not set(train) & set(held)
    assert len(split_tuples(300)[1]) == 8


# ------------------------------------------------------------------------------------------ adaptation
def test_adaptation_lowers_the_photometric_loss(setup, tmp_path):
    _, weights, seq, *_ = setup
    card = _adapt(seq, weights, tmp_path / "out", lr=1e-3, max_epochs=4, holdout=0, pseudo_weight=0.0)
    assert card["complete"] and card["steps"] == 4 * card["training_tuples"]
    before, after = card["losses_before"]["photometric"], card["losses_after"]["photometric"]
    assert after < 0.9 * before, (before, after)
    m = load_weights(tmp_path / "out" / WEIGHTS_FILE)
    assert m.cfg == TINY


@pytest.fixture(scope="module")
def wrong_scale(setup):
    """A tiny model fitted to the sample's GT depth for a few steps (so its depth has the scene's
    shape), then made wrong by exactly 1.3 in scale: log(1.3 / its scale) added to every output
    head's bias (the output is exp of the heads, so every scale is multiplied by the same factor)."""
    root, _, _, data, gt = setup
    torch.manual_seed(0)
    model = MPFModel(TINY).eval()
    cache = FeatureCache(model, data, "cpu")
    params = trained_parameters(model)
    opt = torch.optim.Adam([p for _, p in params], 3e-3)
    for i in range(40):
        t = data.tuples[i % len(data.tuples)]
        out = model(cache.batch(data, t))
        g = gt[t.index][None, None]
        ok = torch.isfinite(g) & (g > 0.1)
        loss = (out["log_depth_pred_s0_b1hw"] - torch.log(torch.where(ok, g, torch.ones_like(g)))).abs()[ok].mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    s = _scale(model, data, gt)
    with torch.no_grad():
        for h in model.depth_decoder.heads:
            h.bias += math.log(1.3 / s)
    path = root / "wrong_scale.safetensors"
    save_weights(model, path)
    assert _scale(model, data, gt) == pytest.approx(1.3, rel=1e-3)
    return path


def test_a_small_held_out_gain_keeps_the_initial_weights(setup, wrong_scale, tmp_path):
    """The same adaptation as above, with a gain the held-out labels cannot show (min_gain 0.99): the
    initial weights are written, the card says so, and the held-out error reported is the initial one."""
    root, _, seq, *_ = setup
    card = _adapt(seq, wrong_scale, tmp_path / "kept", lr=5e-4, max_epochs=2, holdout=1, patience=100, eval_every=4,
                  min_gain=0.99)
    assert card["steps"] > 0 and card["chosen_step"] == 0 and "initial weights kept" in card["stop_reason"]
    assert card["held_out_pseudo_l1_after"] == card["held_out_pseudo_l1_before"]
    a, b = load_weights(wrong_scale), load_weights(tmp_path / "kept" / WEIGHTS_FILE)
    sa, sb = a.state_dict(), b.state_dict()
    assert all(torch.equal(sa[k].half(), sb[k].half()) for k in sa)
    with pytest.raises(InputError, match="min_gain"):
        AdaptConfig(min_gain=1.0).validate()


@pytest.mark.slow
def test_pseudo_labels_and_photometric_loss_recover_a_wrong_scale(setup, wrong_scale, tmp_path):
    """GT is used only to measure the scale. With the default losses (photometric + pseudo-labels)
    the scale where the plane sweep gives labels on the held-out keyframe (never trained on) returns
    from 1.3+ to within 10 % of 1. (On the unlabelled pixels this tiny model overshoots: docs/adapt.md.)"""
    root, _, seq, data, gt = setup
    _, held = split_tuples(len(data.tuples), 1)
    held_ids = {data.tuples[p].index for p in held}

    def labelled_held_out(t, ok):
        lab = t.pseudo_depth_b1hw[0, 0].float()
        return ok & torch.isfinite(lab) if t.index in held_ids else torch.zeros_like(ok)

    start = _scale(load_weights(wrong_scale), data, gt, labelled_held_out)
    assert start > 1.25
    card = _adapt(seq, wrong_scale, tmp_path / "both", lr=5e-4, max_epochs=6, holdout=1, patience=100, eval_every=4)
    assert card["held_out_pseudo_l1_after"] < card["held_out_pseudo_l1_before"]
    end = _scale(load_weights(tmp_path / "both" / WEIGHTS_FILE), data, gt, labelled_held_out)
    assert abs(math.log(end)) < 0.1, (start, end)


@pytest.mark.slow
def test_killed_adaptation_leaves_out_readable_and_resume_completes(setup, tmp_path):
    root, weights, seq, *_ = setup
    out = tmp_path / "out"

    def kill(step):
        if step == 5:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        _adapt(seq, weights, out, lr=1e-3, max_epochs=2, holdout=1, eval_every=3, checkpoint_every_s=0.0, step_hook=kill)
    assert not list(out.glob(".tmp-*"))
    assert not (out / CARD_FILE).exists() and not (out / WEIGHTS_FILE).exists()
    st = read_state(out)
    assert st is not None and st["step"] == 5
    # a write killed half-way leaves a temporary file behind: the next start removes it
    (out / f".tmp-{STATE_FILE}-x.pt").write_bytes(b"half")
    card = _adapt(seq, weights, out, lr=1e-3, max_epochs=2, holdout=1, eval_every=3, checkpoint_every_s=0.0, resume=True)
    assert card["complete"] and card["resumed_from_step"] == 5 and card["steps"] == 2 * card["training_tuples"]
    assert not list(out.glob(".tmp-*")) and not (out / STATE_FILE).exists()
    assert read_card(out)["sha256"] == card["sha256"]
    load_weights(out / WEIGHTS_FILE)
    # resuming a complete adaptation reuses it, also from the same weights file at another path (another
    # checkout or install); other options restart cleanly
    assert _adapt(seq, weights, out, lr=1e-3, max_epochs=2, holdout=1, eval_every=3, resume=True)["reused"]
    moved = tmp_path / "elsewhere" / weights.name
    moved.parent.mkdir()
    moved.write_bytes(weights.read_bytes())
    assert _adapt(seq, moved, out, lr=1e-3, max_epochs=2, holdout=1, eval_every=3, resume=True)["reused"]
    card2 = _adapt(seq, weights, out, lr=1e-3, max_epochs=1, holdout=1, eval_every=3, resume=True)
    assert not card2["reused"] and card2["resumed_from_step"] is None and card2["steps"] == card2["training_tuples"]


def test_run_adapt_records_the_adaptation(setup, tmp_path, capsys):
    from monoprior.cli.main import main

    root, weights, seq, *_ = setup
    out = tmp_path / "run"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc = main(["run", str(seq), "--out", str(out), "--weights", str(weights), "--prior", "none", "--adapt",
                   "--adapt-time", "10", "--no-fuse", "--no-progress", "--threads", "1"])
    assert rc == 0
    run_json = json.loads((out / "run.json").read_text())
    a = run_json["adaptation"]
    assert a["ran"] and a["steps"] >= 1 and a["seconds"] <= 10 + 5
    assert str(out / "adapt" / WEIGHTS_FILE) in run_json["fingerprint"]["weights"]
    assert run_json["fingerprint"]["hybrid_config"]["mode"] == "frame"  # run's default: the hybrid around the adapted network
    assert json.loads((out / "metrics.json").read_text())["adaptation"]["steps"] == a["steps"]
    assert "test-time adaptation" in (out / "report.html").read_text()


def test_run_adapts_by_default_from_two_tuples_and_checks_from_six(setup, tmp_path, capsys):
    """``monoprior run`` adapts by default when its network is trained and the sequence gives at least
    RUN_MIN_TUPLES keyframe tuples: from HOLDOUT_MIN_TUPLES with some held out (early stopping, the gate),
    below on every tuple, unchecked; with a single tuple it runs the network as given and says why
    (run.json, the report); --online (= --no-adapt) never adapts."""
    from monoprior.cli.main import main
    from monoprior.training.adapt import HOLDOUT_MIN_TUPLES, RUN_MIN_TUPLES

    root, weights, seq, data, _ = setup
    assert RUN_MIN_TUPLES <= len(data.tuples) < HOLDOUT_MIN_TUPLES  # the sample's keyframes
    common = ["--weights", str(weights), "--prior", "none", "--no-fuse", "--no-progress", "--threads", "1", "--adapt-time", "10"]
    from test_readers_helpers import write_dvmvs

    long_seq = tmp_path / "long"
    write_dvmvs(long_seq, n=12)  # every frame moves enough to be a keyframe
    # the sample up to its second keyframe tuple's frame: one tuple
    runs = {"one": (seq, ["--max-frames", str(data.tuples[1].index)]), "short": (seq, []), "online": (seq, ["--online"]),
            "many": (long_seq, [])}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for name, (s, extra) in runs.items():
            assert main(["run", str(s), "--out", str(tmp_path / name), *common, *extra]) == 0
    one = json.loads((tmp_path / "one" / "run.json").read_text())
    assert one["adaptation"]["ran"] is False and f"needs {RUN_MIN_TUPLES}" in one["adaptation"]["why"]
    assert str(weights) in one["fingerprint"]["weights"] and not (tmp_path / "one" / "adapt").exists()
    assert "test-time adaptation</td><td>none: " in (tmp_path / "one" / "report.html").read_text()
    err = capsys.readouterr().err
    assert "no test-time adaptation" in err and "no check of the adapted weights" in err  # the short clip's line
    short = json.loads((tmp_path / "short" / "run.json").read_text())["adaptation"]
    assert short["ran"] and short["tuples"] == len(data.tuples) and short["held_out_tuples"] == 0
    assert short["training_tuples"] == len(data.tuples)
    assert "none held out (too few tuples)" in (tmp_path / "short" / "report.html").read_text()
    online = json.loads((tmp_path / "online" / "run.json").read_text())
    assert online["adaptation"]["ran"] is False and online["config"]["adapt"]["enabled"] is False
    assert online["adaptation"]["why"].startswith("--online; without adaptation the hybrid combines as blend")
    assert online["config"]["estimator"]["hybrid"]["mode"] == "blend"
    # causal: no averaging over later keyframes, no pose smoothing (its fit looks 3 frames ahead)
    assert online["config"]["views"]["window"] == 0 and online["config"]["reader"]["smooth_poses"] == 0
    many = json.loads((tmp_path / "many" / "run.json").read_text())
    assert many["adaptation"]["ran"] and many["adaptation"]["tuples"] >= HOLDOUT_MIN_TUPLES
    assert many["adaptation"]["held_out_tuples"] >= 2 and "adapt" in many["fingerprint"]["weights"]


def test_an_unchecked_adaptation_with_scarce_pseudo_labels_is_refused_and_a_checked_one_is_not(setup, tmp_path):
    """``min_unchecked_labelled``: with no tuple held out and pseudo-labels on less than that share of the
    pixels, nothing to adapt (one line with the share, the tuples and the way round); the same share
    with a tuple held out (the check acts) adapts; a share below the sample's adapts unchecked."""
    from monoprior.cli.cmd_adapt import NothingToAdapt, run_adaptation

    root, weights, seq, data, _ = setup
    cfg = RunConfig.from_options(str(seq), str(tmp_path / "o"), model="mpf", weights=str(weights), prior="none", progress=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(NothingToAdapt) as e:
            run_adaptation(cfg, AdaptConfig(time_s=5.0, max_epochs=1), tmp_path / "a", progress=False, min_unchecked_labelled=1.0)
        checked = run_adaptation(cfg, AdaptConfig(time_s=30.0, max_epochs=1, holdout=1), tmp_path / "b", progress=False,
                                 min_unchecked_labelled=1.0)
        share = checked["pseudo_labels"]["labelled_share"]
        assert 0 < share < 1
        low = run_adaptation(cfg, AdaptConfig(time_s=30.0, max_epochs=1), tmp_path / "c", progress=False,
                             min_unchecked_labelled=0.9 * share)
    msg = e.value.problem
    assert f"{100 * share:.1f} % of the pixels of {len(data.tuples)} keyframe tuple(s), none held out" in msg
    assert "needs 100 %" in msg and "--adapt adapts anyway" in msg and not (tmp_path / "a" / WEIGHTS_FILE).exists()
    assert checked["held_out_tuples"] == 1 and checked["steps"] >= 1
    assert low["held_out_tuples"] == 0 and low["steps"] >= 1 and (tmp_path / "c" / WEIGHTS_FILE).is_file()


def test_adapt_holdout_sets_the_held_out_tuples_and_is_checked(setup, tmp_path, capsys):
    """``--adapt-holdout K`` holds K tuples out whatever the count (a short clip gets its check); a
    negative count is one line naming the option."""
    from monoprior.cli.main import main

    root, weights, seq, data, _ = setup
    common = ["--weights", str(weights), "--prior", "none", "--no-fuse", "--no-progress", "--threads", "1", "--adapt-time", "10"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["run", str(seq), "--out", str(tmp_path / "h1"), *common, "--adapt-holdout", "1"]) == 0
    a = json.loads((tmp_path / "h1" / "run.json").read_text())["adaptation"]
    assert a["ran"] and a["held_out_tuples"] == 1 and a["training_tuples"] == len(data.tuples) - 1
    assert a["held_out_pseudo_l1_before"] is not None  # the check ran
    capsys.readouterr()
    assert main(["run", str(seq), "--out", str(tmp_path / "bad"), *common, "--adapt-holdout", "-1"]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holdout" in err[0] and "Traceback" not in err[0]


def test_bad_adaptation_input_is_one_line(setup, tmp_path, capsys):
    from monoprior.cli.main import main

    _, _, seq, *_ = setup
    assert main(["adapt", str(seq), "--out", str(tmp_path / "o"), "--adapt-time", "-1"]) == 2
    assert "--adapt.time: must be a positive number of seconds" in capsys.readouterr().err
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["adapt", str(seq), "--out", str(tmp_path / "o"), "--weights", "untrained"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "trained MPF weights" in err


def test_adaptation_fits_the_network_itself_under_flip(setup, tmp_path, monkeypatch):
    """With --flip the adaptation still fits (and checks) the plain network: the flip average is the run's,
    applied to the adapted weights, never part of the adaptation's forward passes."""
    import monoprior.training.adapt as adapt_mod

    root, weights, seq, *_ = setup
    seen = []
    real = adapt_mod.adapt_model

    def spy(model, *a, **kw):
        seen.append(model.flip_average)
        return real(model, *a, **kw)

    monkeypatch.setattr(adapt_mod, "adapt_model", spy)
    cfg = RunConfig.from_options(str(seq), str(tmp_path / "o"), model="mpf", weights=str(weights), prior="none",
                                 progress=False, flip=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        card = run_adaptation(cfg, AdaptConfig(time_s=5.0, max_epochs=1, holdout=1), tmp_path / "o", progress=False)
    assert seen == [False] and card["steps"] >= 1


def test_mirrored_adaptation_tuples_are_the_mirror_images(setup, tmp_path):
    """With --flip half the adaptation steps see the tuple's mirror image: the cache's mirrored batch (its
    mirrored images' features cached) predicts what the network predicts on the mirrored tuple itself, and
    a --flip run's adaptation records mirror_share 0.5 and runs."""
    from monoprior.model.flip import flip_batch

    root, weights, seq, data, _ = setup
    model = load_weights(weights).eval()
    cache = FeatureCache(model, data, "cpu")
    t = data.tuples[2]
    with torch.no_grad():
        got = model(cache.batch(data, t, mirrored=True))["depth_pred_s0_b1hw"]
        want = model(flip_batch(data.batch(t)))["depth_pred_s0_b1hw"]
        plain = model(cache.batch(data, t))["depth_pred_s0_b1hw"]
    # equal up to the cache's float16 features, far closer than to the unmirrored prediction
    assert (got - want).abs().max() < 0.1 * (got - plain).abs().max()
    cfg = RunConfig.from_options(str(seq), str(tmp_path / "o"), model="mpf", weights=str(weights), prior="none",
                                 progress=False, flip=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        card = run_adaptation(cfg, AdaptConfig(time_s=20.0, max_epochs=2, holdout=1), tmp_path / "o", progress=False)
    assert card["steps"] >= 2 and card["config"]["mirror_share"] == 0.5
