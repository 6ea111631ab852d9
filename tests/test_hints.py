"""Plane-sweep hints (monoprior.model.hints, ``ModelConfig.sweep_hints``): the sweep's kept matches as
a residual cue on the network's score volume. A hint model starts as the model it extends, gives
exactly the model without the encoder when it has no hint, and responds to the hint once trained;
the training data's hint failures do what they say."""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import pytest
import torch
from test_model import TINY, make_batch
from torch import nn

from monoprior.model import MPFModel, load_state_into, save_weights, with_ablation
from monoprior.model.hints import HintEncoder, hint_to_grid, sweep_hints
from monoprior.model.hybrid import HybridConfig, HybridDepthModel
from monoprior.training.augment import HintFailureConfig, hint_failure

HINTED = dataclasses.replace(with_ablation(TINY, "FM"), sweep_hints=True, hint_channels=4)


def _hints(batch, depth=2.0, share=1.0):
    """A hint of ``depth`` metres on the left ``share`` of the image, confidence 0.8."""
    b, _, h, w = batch["image_b3hw"].shape
    d = torch.zeros(b, 1, h, w)
    d[..., : int(round(share * w))] = depth
    return {"hint_depth_b1hw": d, "hint_confidence_b1hw": 0.8 * (d > 0).float()}


@torch.no_grad()
def test_hint_model_starts_as_the_model_it_extends_and_no_hint_is_exactly_it(tmp_path):
    torch.manual_seed(0)
    plain = MPFModel(with_ablation(TINY, "FM")).eval()
    save_weights(plain, tmp_path / "plain.safetensors")
    hinted = MPFModel(HINTED).eval()
    missing, unexpected = load_state_into(hinted, tmp_path / "plain.safetensors", strict=False)
    assert not unexpected and missing and all(k.startswith("hint_encoder.") for k in missing)
    batch = make_batch(TINY)
    ref = plain(batch)["depth_pred_s0_b1hw"]
    assert torch.equal(hinted({**batch, **_hints(batch)})["depth_pred_s0_b1hw"], ref)  # zero-initialised
    # a trained encoder (non-zero weights) responds to a hint ...
    for p in hinted.hint_encoder.parameters():
        p.normal_(0.0, 0.3)
    with_hint = hinted({**batch, **_hints(batch)})["depth_pred_s0_b1hw"]
    assert (with_hint - ref).abs().max() > 1e-3
    # ... and without one it is exactly the model without the encoder: keys absent, or all zero
    assert torch.equal(hinted(batch)["depth_pred_s0_b1hw"], ref)
    zero = {k: torch.zeros_like(v) for k, v in _hints(batch).items()}
    assert torch.equal(hinted({**batch, **zero})["depth_pred_s0_b1hw"], ref)
    # the residual stays near the hints: far from a hint on the left fifth the volume is unchanged
    hinted_vol = hinted({**batch, **_hints(batch, share=0.2)})["fusion_volume_bdhw"]
    plain_vol = plain(batch)["fusion_volume_bdhw"]
    w4 = hinted_vol.shape[-1]
    reach = int(round(0.2 * w4)) + HintEncoder.reach
    assert torch.equal(hinted_vol[..., reach:], plain_vol[..., reach:])
    assert not torch.equal(hinted_vol[..., :reach], plain_vol[..., :reach])


def test_hint_grid_and_volume_known_values():
    d = torch.zeros(1, 1, 4, 4)
    d[0, 0, 0, 0], d[0, 0, 0, 1] = 1.0, math.e  # two of the top-left cell's four pixels
    c = (d > 0).float() * 0.5
    logd, weight, has = hint_to_grid(d, c, 2, 2)
    assert logd[0, 0, 0, 0].item() == pytest.approx(0.5) and weight[0, 0, 0, 0].item() == pytest.approx(0.25)
    assert has[0, 0].tolist() == [[True, False], [False, False]] and float(weight[0, 0, 1, 1]) == 0.0
    planes = torch.exp(torch.linspace(math.log(0.25), math.log(5.0), 32))[None]
    vol = HintEncoder.hint_volume(planes, torch.full((1, 1, 1, 1), math.log(2.0)), torch.ones(1, 1, 1, 1))
    assert int(vol[0, :, 0, 0].argmax()) == int((planes[0] - 2.0).abs().argmin())
    assert vol.max() <= 1.0 and vol.min() >= 0.0
    assert torch.equal(HintEncoder.hint_volume(planes, torch.zeros(1, 1, 1, 1), torch.zeros(1, 1, 1, 1)), torch.zeros(1, 32, 1, 1))


def test_sweep_hints_are_the_kept_matches_only():
    matched = torch.tensor([[[[1.0, 2.0], [3.0, 4.0]]]])
    mask = torch.tensor([[[[1.0, 0.0], [1.0, 0.0]]]])
    conf = torch.tensor([[[[0.9, 0.8], [1.5, 0.1]]]])
    h = sweep_hints({"matched_depth_b1hw": matched, "match_mask_b1hw": mask, "confidence_b1hw": conf})
    assert h["hint_depth_b1hw"].flatten().tolist() == [1.0, 0.0, 3.0, 0.0]
    assert h["hint_confidence_b1hw"].flatten().tolist() == pytest.approx([0.9, 0.0, 1.0, 0.0])


def test_hint_failures():
    d = torch.full((1, 48, 64), 2.0)
    c = torch.full((1, 48, 64), 0.7)
    g = lambda s: torch.Generator().manual_seed(s)  # noqa: E731
    off = hint_failure(d, c, HintFailureConfig.off(), g(0), (0.25, 5.0))
    assert torch.equal(off[0], d) and torch.equal(off[1], c)
    gone = hint_failure(d, c, dataclasses.replace(HintFailureConfig.off(), missing_prob=1.0), g(0), (0.25, 5.0))
    assert not gone[0].any() and not gone[1].any()
    holes = hint_failure(d, c, dataclasses.replace(HintFailureConfig.off(), holes_prob=1.0), g(1), (0.25, 5.0))
    hole = holes[0] == 0
    assert 0.01 < hole.float().mean() < 0.9 and torch.equal(holes[1] == 0, hole)
    out = hint_failure(d, c, dataclasses.replace(HintFailureConfig.off(), outlier_prob=1.0, outlier_share=(0.1, 0.1)), g(2), (0.25, 5.0))
    moved = out[0] != 2.0
    assert 0.05 < moved.float().mean() < 0.15 and out[0].min() >= 0.25 and out[0].max() <= 5.0
    noisy = hint_failure(d, c, dataclasses.replace(HintFailureConfig.off(), noise_prob=1.0), g(3), (0.25, 5.0))[0]
    assert torch.log(noisy / 2.0).std().item() == pytest.approx(0.03, rel=0.1)


class _Recorder(nn.Module):
    """A stand-in hint network: records the batch keys it was given."""

    def __init__(self, hints: bool):
        super().__init__()
        self.cfg = SimpleNamespace(image_width=TINY.image_width, image_height=TINY.image_height, num_sources=TINY.num_sources,
                                   sweep_hints=hints)
        self.seen = None

    def forward(self, batch, timings=None):
        self.seen = batch
        d = torch.full((1, 1, TINY.image_height // 2, TINY.image_width // 2), 1.5)
        return {"depth_pred_s0_b1hw": d}


@torch.no_grad()
@pytest.mark.parametrize("hints", [True, False])
def test_hybrid_gives_a_hint_network_the_sweeps_matches(hints):
    net = _Recorder(hints)
    model = HybridDepthModel(net, config=HybridConfig(mode="network"))
    batch = make_batch(TINY)
    out = model(batch)
    assert ("hint_depth_b1hw" in net.seen) == hints
    if hints:
        keep = out["match_mask_b1hw"] > 0
        assert torch.equal(net.seen["hint_depth_b1hw"] > 0, keep & (out["matched_depth_b1hw"] > 0))
    assert torch.equal(out["depth_pred_s0_b1hw"], net(batch)["depth_pred_s0_b1hw"])  # mode "network": its depth as it is
    # --estimator.hybrid.hints False: a hint network inside the hybrid gets no hints
    off = _Recorder(hints)
    HybridDepthModel(off, config=HybridConfig(mode="network", hints=False))(batch)
    assert "hint_depth_b1hw" not in off.seen


def test_training_runs_the_sweep_and_fails_its_hints_reproducibly():
    """The training module adds the sweep's hints to a batch (failed in training, from a generator of
    the seed and the batch count, so a resumed run sees the same hints; as they are in validation)."""
    from monoprior.training.config import TrainConfig
    from monoprior.training.module import MPFTrainingModule

    from test_geometric import CFG, _batch, _plane_scene

    mcfg = dataclasses.replace(HINTED, image_width=CFG.image_width, image_height=CFG.image_height, num_sources=CFG.num_sources)
    cfg = TrainConfig(model=mcfg)
    cfg.data.hint_failures = dataclasses.replace(HintFailureConfig.off(), holes_prob=1.0)
    module = MPFTrainingModule(cfg)
    batch, gt = _batch(_plane_scene(0.0, depth=2.0))
    module.eval()
    clean = module.add_sweep_hints(batch)
    h = clean["hint_depth_b1hw"]
    assert h.shape[-2:] == (CFG.image_height // 2, CFG.image_width // 2) and (h > 0).float().mean() > 0.5
    assert ((h[h > 0] - 2.0).abs() / 2.0).median() < 0.02  # the plane's depth where it matched
    module.train()
    module.batches_seen = 7
    a = module.add_sweep_hints(batch)
    b = module.add_sweep_hints(batch)
    assert torch.equal(a["hint_depth_b1hw"], b["hint_depth_b1hw"])
    assert torch.equal(a["hint_depth_b1hw"][a["hint_depth_b1hw"] > 0], clean["hint_depth_b1hw"][a["hint_depth_b1hw"] > 0])
    module.batches_seen = 8
    assert not torch.equal(module.add_sweep_hints(batch)["hint_depth_b1hw"], a["hint_depth_b1hw"])
    assert module.add_sweep_hints({**batch, **_hints(batch)})["hint_depth_b1hw"].max() == 2.0  # given hints are kept
    plain = MPFTrainingModule(TrainConfig(model=dataclasses.replace(mcfg, sweep_hints=False)))
    assert "hint_depth_b1hw" not in plain.add_sweep_hints(batch)
