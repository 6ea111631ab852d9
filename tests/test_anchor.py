"""The prior anchor (monoprior.model.anchor, ``ModelConfig.prior_anchor``): the network's depth takes its
prior's scale where its own plane sweep cannot decide, and ignores the prior where the views decide."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from test_geometric import W, _batch, _plane_scene
from test_hybrid import _identical_sources

from monoprior.model import MPFModel, load_state_into
from monoprior.model.anchor import PriorAnchor
from monoprior.model.weights import read_config
from monoprior.evaluation.weights_registry import WEIGHTS_DIR

SHIPPED = WEIGHTS_DIR / "mpf-lite-learned.safetensors"  # the shipped default network


@torch.no_grad()
def test_gate_is_the_threshold_on_the_spread():
    """Scores whose spread over the planes is sigma everywhere: a = sigmoid(k log(s0 / sigma))."""
    anchor = PriorAnchor(spread_threshold=0.2, sharpness=8.0)
    planes = torch.linspace(-1.0, 1.0, 32)
    ones = torch.ones(1, 1, 6, 7)
    for sigma in (0.05, 0.2, 0.8):
        scores = (planes / planes.std() * sigma)[None, :, None, None].expand(1, 32, 6, 7)
        a = anchor.gate(scores, torch.zeros_like(ones), ones)
        assert torch.allclose(a, torch.full_like(a, 1 / (1 + math.exp(-8.0 * math.log(0.2 / sigma)))), atol=1e-5)
    a = anchor.gate(torch.zeros(1, 32, 6, 7), torch.zeros_like(ones), ones)  # a flat volume: the prior
    assert float(a.min()) > 0.999
    assert float(anchor.gate(torch.zeros(1, 32, 6, 7), torch.zeros_like(ones), torch.zeros_like(ones)).max()) == 0.0


def test_frame_offset_is_the_gated_prior_scale():
    """delta: the gate-weighted mean log ratio prior / network over the prior's pixels; g: sigmoid(k (m - m0))
    of the share m of them left open (k = 20, m0 = 0.5 at the start); no prior pixel: no offset."""
    anchor = PriorAnchor()
    ld = torch.log(torch.full((2, 1, 8, 8), 2.0))
    prior = torch.full((2, 1, 16, 16), 3.0)
    prior[:, :, :8, :] = 0.0  # no prior in the top half
    prior[1] = 0.0  # none at all in the second frame
    for a, m in ((0.25, 0.25), (0.9, 0.9)):
        with torch.no_grad():
            off, g, delta = anchor.frame_offset(ld, prior, torch.full((2, 1, 4, 4), a), (0.25, 5.0))
        want_g = 1 / (1 + math.exp(-20.0 * (m - 0.5)))
        assert g[0].item() == pytest.approx(want_g, rel=1e-5) and delta[0].item() == pytest.approx(math.log(1.5), rel=1e-5)
        assert off[0].item() == pytest.approx(want_g * math.log(1.5), rel=1e-5)
        assert off[1].item() == 0.0 and g[1].item() == 0.0
    (shifted,) = PriorAnchor.shift([ld], off, (0.25, 5.0))
    assert torch.allclose(shifted[0].exp(), torch.full((1, 8, 8), 2.0 * 1.5 ** want_g)) and torch.equal(shifted[1], ld[1])


def _shipped() -> MPFModel:
    model = MPFModel(read_config(SHIPPED))
    load_state_into(model, SHIPPED)
    return model.eval()


def _anchored(spread: float = 0.16) -> MPFModel:
    cfg = dataclasses.replace(read_config(SHIPPED), prior_anchor=True, prior_anchor_spread=spread)
    model = MPFModel(cfg)
    missing, unexpected = load_state_into(model, SHIPPED, strict=False)
    assert sorted(missing) == ["prior_anchor.bias", "prior_anchor.frame_bias", "prior_anchor.frame_weight", "prior_anchor.weight"]
    assert not unexpected
    return model.eval()


def _with_prior(batch: dict, depth_b1hw: torch.Tensor) -> dict:
    n = torch.zeros(1, 3, *depth_b1hw.shape[-2:])
    n[:, 2] = -1.0  # facing the camera
    return {**batch, "prior_depth_b1hw": depth_b1hw, "prior_normals_b3hw": n,
            "prior_confidence_b2hw": torch.zeros(1, 2, *depth_b1hw.shape[-2:])}


@pytest.fixture(scope="module")
def plane():
    """The textured plane at 2 m, seen from seven sources 12 cm around the keyframe."""
    return _batch(_plane_scene(0.0, depth=2.0), num_sources=7)


@torch.no_grad()
def test_the_prior_scales_the_output_only_where_the_views_cannot_decide(plane):
    """Identical sources: a prior x1.2 scales the network's depth by 1.2 +- 0.05 (without the anchor
    the same weights move by under 2 %). Seven sources with a 12 cm baseline on a textured plane: a
    prior off by 1.5x moves it by under 5 %."""
    batch, gt = plane
    full_gt = torch.nn.functional.interpolate(gt, scale_factor=2, mode="nearest")
    model = _anchored()
    plain = _shipped()
    d = lambda m, b, f: m(_with_prior(b, full_gt * f))["depth_pred_s0_b1hw"]  # noqa: E731
    amb = _identical_sources(batch)
    ratio = (d(model, amb, 1.2) / d(model, amb, 1.0)).median().item()
    assert ratio == pytest.approx(1.2, abs=0.05)
    assert (d(plain, amb, 1.2) / d(plain, amb, 1.0)).median().item() == pytest.approx(1.0, abs=0.02)
    gate_amb = model(_with_prior(amb, full_gt))["anchor_gate_b1hw"]
    gate_dec = model(_with_prior(batch, full_gt))["anchor_gate_b1hw"]
    assert float(gate_amb.median()) > 0.9 and float(gate_dec.median()) < 0.1
    frame = lambda b: model(_with_prior(b, full_gt))["anchor_frame_gate_b"].item()  # noqa: E731
    assert frame(amb) > 0.95 and frame(batch) < 0.01
    base = d(model, batch, 1.0)
    moved = ((d(model, batch, 1.5) - base).abs() / base).median().item()
    assert moved < 0.05


@torch.no_grad()
def test_no_prior_gives_the_network_without_the_anchor(plane):
    batch, gt = plane
    model = _anchored()
    plain = _shipped()
    none = _with_prior(batch, torch.zeros(1, 1, gt.shape[-2] * 2, W))
    a, b = model(none), plain(none)
    assert float(a["anchor_gate_b1hw"].max()) == 0.0
    for i in range(4):
        assert torch.equal(a[f"depth_pred_s{i}_b1hw"], b[f"depth_pred_s{i}_b1hw"])


def test_anchor_needs_the_prior_pathway():
    with pytest.raises(ValueError, match="prior_anchor needs prior_fusion"):
        dataclasses.replace(read_config(SHIPPED), prior_anchor=True, prior_fusion=False)
    with pytest.raises(ValueError, match="prior_anchor_spread"):
        dataclasses.replace(read_config(SHIPPED), prior_anchor=True, prior_anchor_spread=0.0)


def test_train_only_freezes_the_rest_of_the_network():
    """optim.train_only: only the named parameters get gradients and train; every other module, its
    normalisation and dropout included, stays in eval mode in training steps; a prefix that names nothing is an error."""
    from monoprior.training.config import TrainConfig
    from monoprior.training.module import MPFTrainingModule

    cfg = TrainConfig(model=dataclasses.replace(read_config(SHIPPED), prior_anchor=True))
    cfg.optim.train_only = ("prior_anchor.",)
    module = MPFTrainingModule(cfg)
    trained = [n for n, p in module.model.named_parameters() if p.requires_grad]
    assert trained == ["prior_anchor.weight", "prior_anchor.bias", "prior_anchor.frame_weight", "prior_anchor.frame_bias"]
    frozen = [m for n, m in module.model.named_modules() if not n.startswith("prior_anchor")]
    assert len(frozen) > 100 and not any(m.training for m in frozen) and module.model.prior_anchor.training
    module.eval()
    module.train()  # a later switch back to training keeps the frozen network in eval mode
    assert not any(m.training for m in frozen) and module.model.prior_anchor.training
    groups = module.configure_optimizers()[0][0].param_groups
    assert sum(len(g["params"]) for g in groups) == 4
    cfg.optim.train_only = ("no_such_module.",)
    with pytest.raises(ValueError, match="names no parameter"):
        MPFTrainingModule(cfg)
