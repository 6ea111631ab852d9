"""Prior registry, the `learned`, `precomputed` and `none` priors, and the disk cache."""

from __future__ import annotations

import threading
import warnings

import numpy as np
import pytest
import torch

from monoprior.geometry import K_33_to_44, backproject, camera_rays, invert_intrinsics
from monoprior.io.errors import InputError
from monoprior.priors import MonoPrior, PriorCache, PriorOutput, available_priors, canonical_name, get_prior
from monoprior.priors.learned import LearnedDepthNormalNet, LearnedPriorConfig, learned_prior_loss
from monoprior.priors.precomputed import write_precomputed


def _K(h, w, f=None, b=1):
    f = f or 0.9 * w
    return K_33_to_44(torch.tensor([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]]))[None].repeat(b, 1, 1)


def _plane_depth(h, w, K, n=(0.3, -0.2, -1.0), dist=2.0):
    """Depth of the plane {X : n_hat . X = -dist} (n facing the camera)."""
    n = torch.tensor(n) / torch.tensor(n).norm()
    rays = camera_rays(h, w, invert_intrinsics(K), normalise=False)  # z = 1
    denom = (rays * n.view(1, 3, 1, 1)).sum(1, keepdim=True)
    return (-dist / denom), n


def test_registry():
    assert set(available_priors()) == {"fastdepth", "fastdepth-tflite", "metric3d", "depth_anything_v2", "learned",
                                       "precomputed", "sensor", "none"}
    assert canonical_name("LiDAR") == "sensor"
    assert canonical_name("Depth-Anything-V2") == "depth_anything_v2" and canonical_name(None) == "none"
    with pytest.raises(InputError, match="unknown prior"):
        get_prior("midas")
    p = get_prior("none")
    assert isinstance(p, MonoPrior) and p.name == "none" and not p.needs_weights
    out = p.predict(torch.rand(2, 3, 20, 30), _K(20, 30, b=2))
    assert out.depth_b1hw.shape == (2, 1, 20, 30) and not out.depth_b1hw.any() and not out.normals_b3hw.any()
    assert out.confidence_b2hw.shape == (2, 2, 20, 30)
    assert set(out.as_batch()) == {"prior_depth_b1hw", "prior_normals_b3hw", "prior_confidence_b2hw"}
    with pytest.raises(ValueError):
        p.predict(torch.rand(2, 3, 20, 30), _K(20, 30, b=1))
    with pytest.raises(InputError):
        get_prior("none", weights="x")


@pytest.fixture(scope="module")
def learned():
    with pytest.warns(UserWarning, match="randomly initialised"):
        return get_prior("learned")


def test_learned_contract(learned):
    assert learned.name == "learned" and not learned.needs_weights
    assert learned.net.num_parameters < 3_000_000
    img = torch.rand(2, 3, 50, 70)  # not a multiple of 32
    K = _K(50, 70, b=2)
    out = learned.predict(img, K)
    assert out.depth_b1hw.shape == (2, 1, 50, 70) and out.normals_b3hw.shape == (2, 3, 50, 70)
    assert float(out.depth_b1hw.min()) >= 0.1 - 1e-5 and float(out.depth_b1hw.max()) <= 10.0 + 1e-4
    n = out.normals_b3hw
    assert torch.allclose(n.norm(dim=1), torch.ones(2, 50, 70), atol=1e-4)
    assert ((n * camera_rays(50, 70, invert_intrinsics(K))).sum(1) <= 1e-6).all()
    assert float(out.confidence_b2hw[:, 1].min()) > np.log(0.01)  # log kappa, kappa = elu + 1.01 > 0.01
    # deterministic random init (seeded) and no gradients through predict
    with pytest.warns(UserWarning):
        other = get_prior("learned")
    assert torch.equal(other.predict(img, K).depth_b1hw, out.depth_b1hw)
    assert not out.depth_b1hw.requires_grad


def test_learned_save_load_roundtrip(learned, tmp_path):
    path = tmp_path / "learned.safetensors"
    learned.save(path)
    loaded = get_prior("learned", weights=path)
    img, K = torch.rand(1, 3, 64, 64), _K(64, 64)
    assert torch.equal(loaded.predict(img, K).depth_b1hw, learned.predict(img, K).depth_b1hw)
    assert loaded.weights_id != learned.weights_id
    from safetensors.torch import save_file

    bad = tmp_path / "other.safetensors"
    save_file({"x": torch.zeros(2)}, str(bad))
    with pytest.raises(InputError, match="not a 'learned'"):
        get_prior("learned", weights=bad)
    (tmp_path / "junk.safetensors").write_bytes(b"junk")
    with pytest.raises(InputError):
        get_prior("learned", weights=tmp_path / "junk.safetensors")


def test_learned_trains(tmp_path):
    """A few optimiser steps on one plane reduce the loss (gradients reach every head)."""
    torch.manual_seed(0)
    net = LearnedDepthNormalNet(LearnedPriorConfig(decoder_channels=[32, 24, 16, 16]))
    h, w = 32, 48
    K = _K(h, w)
    gt, _ = _plane_depth(h, w, K)
    gt[..., :2, :] = float("nan")  # invalid GT is ignored
    img = torch.rand(1, 3, h, w)
    params = [p for p in net.parameters() if p.requires_grad]
    losses = []
    for _ in range(8):
        out = net(img, K)
        loss = learned_prior_loss(out, gt, K)
        net.zero_grad()
        loss["loss"].backward()
        with torch.no_grad():  # RMS-normalised gradient steps (torch.optim's first use costs ~1.5 s here)
            for p in params:
                if p.grad is not None:
                    p -= 3e-3 * p.grad / (p.grad.pow(2).mean().sqrt() + 1e-12)
        losses.append(float(loss["loss"].detach()))
    assert np.isfinite(losses).all() and losses[-1] < losses[0] - 0.1
    assert net.head.weight.grad is not None and net.head.weight.grad[:, :].abs().sum(dim=(1, 2, 3)).gt(0).all()
    assert set(loss) >= {"loss", "depth_loss", "normal_loss", "absrel"}


def test_precomputed_roundtrip(tmp_path):
    h, w = 60, 80
    K = _K(h, w)
    depth, n = _plane_depth(h, w, K)
    depth[..., :5, :5] = 0.0
    normals = n.view(1, 3, 1, 1).expand(1, 3, h, w).clone()
    conf = torch.stack([torch.full((h, w), 0.25), torch.linspace(0, 2, w).expand(h, w)])[None]
    write_precomputed(tmp_path, "frame-000007", PriorOutput(depth, normals, conf))
    assert not list(tmp_path.glob(".tmp-*"))
    prior = get_prior("precomputed", tmp_path)
    img = torch.rand(1, 3, h, w)
    out = prior.predict(img, K, frame_ids=["frame-000007"])
    assert float((out.depth_b1hw - depth).abs().max()) <= 0.0005 + 1e-6  # 1 mm quantisation
    assert not out.depth_b1hw[..., :5, :5].any()
    valid = out.depth_b1hw > 0
    assert float((out.normals_b3hw * valid - normals * valid).abs().max()) < 1e-5
    assert float((out.confidence_b2hw - conf).abs().max()) < 1e-6
    # at another image resolution: nearest depth, same plane normal
    out2 = prior.predict(torch.rand(1, 3, 30, 40), _K(30, 40, f=0.45 * 80), frame_ids=["frame-000007"])
    assert out2.depth_b1hw.shape == (1, 1, 30, 40)
    assert float((out2.depth_b1hw[0, 0, 10, 10] - depth[0, 0, 21, 21]).abs()) < 0.01
    with pytest.raises(ValueError):
        prior.predict(img, K)
    with pytest.raises(InputError, match="no precomputed depth"):
        prior.predict(img, K, frame_ids=["missing"])


def test_precomputed_normals_from_depth(tmp_path):
    """Without a normals file, normals come from the depth: a tilted plane gives its analytic normal."""
    h, w = 96, 128
    K = _K(h, w)
    depth, n = _plane_depth(h, w, K, n=(0.4, 0.3, -1.0), dist=1.5)
    write_precomputed(tmp_path, "a", PriorOutput(depth, torch.zeros(1, 3, h, w), torch.zeros(1, 2, h, w)),
                      normals=False, confidence=False)
    out = get_prior("precomputed", tmp_path).predict(torch.rand(1, 3, h, w), K, frame_ids=["a"])
    cos = (out.normals_b3hw * n.view(1, 3, 1, 1)).sum(1)[..., 8:-8, 8:-8]
    assert float(torch.rad2deg(torch.acos(cos.clamp(-1, 1))).max()) < 2.0
    assert not out.confidence_b2hw.any()
    pts = backproject(out.depth_b1hw, invert_intrinsics(K))  # the stored depth is the same plane
    dist = -(pts * n.view(1, 3, 1, 1)).sum(1)
    assert float((dist - 1.5).abs().max()) < 0.002


class _Counting(MonoPrior):
    name = "counting"
    weights_id = "v1"

    def __init__(self):
        super().__init__("cpu")
        self.calls = []

    def _predict(self, image_b3hw, K_b44):
        self.calls.append(image_b3hw.shape[0])
        b, _, h, w = image_b3hw.shape
        d = image_b3hw.mean(1, keepdim=True) * 5 + 0.5
        n = torch.zeros(b, 3, h, w)
        n[:, 2] = -1
        return PriorOutput(d, n, torch.stack([d[:, 0] * 0.1, d[:, 0] * 0.2], 1))


def test_cache_get_put_and_batched_misses(tmp_path):
    cache = PriorCache(tmp_path / "cache")
    prior = _Counting()
    imgs = torch.rand(3, 3, 24, 32)
    K = _K(24, 32, b=3)
    assert cache.get("seqA", "0", prior, (24, 32), K[0]) is None
    first = cache.get_or_compute(prior, imgs[:2], K[:2], "seqA", ["0", "1"])
    assert prior.calls == [2]
    both = cache.get_or_compute(prior, imgs, K, "seqA", ["0", "1", "2"])
    assert prior.calls == [2, 1]  # only the miss was computed
    assert torch.equal(both.depth_b1hw[:2], first.depth_b1hw)
    again = cache.get_or_compute(prior, imgs, K, "seqA", ["0", "1", "2"])
    assert prior.calls == [2, 1] and torch.equal(again.depth_b1hw, both.depth_b1hw)
    direct = prior.predict(imgs, K)
    assert float((again.depth_b1hw - direct.depth_b1hw).abs().max()) < 5.5 * 2 ** -10  # float16
    # different sequence / resolution / intrinsics / prior weights are different entries
    keys = {cache.path("seqA", "0", prior, (24, 32), K[0]), cache.path("seqB", "0", prior, (24, 32), K[0]),
            cache.path("seqA", "0", prior, (12, 16), K[0]), cache.path("seqA", "0", prior, (24, 32), K[0] * 2),
            cache.path("seqA", "0", "counting-v2", (24, 32), K[0])}
    assert len(keys) == 5
    f = cache.path("seqA", "1", prior, (24, 32), K[1])
    from safetensors import safe_open

    with safe_open(str(f), "pt") as fh:
        assert fh.get_tensor("depth").dtype == torch.float16 and fh.metadata()["frame_id"] == "1"


def test_cache_corrupt_entry_is_a_miss(tmp_path):
    cache = PriorCache(tmp_path)
    prior = _Counting()
    img, K = torch.rand(1, 3, 8, 8), _K(8, 8)
    cache.get_or_compute(prior, img, K, "s", ["f"])
    p = cache.path("s", "f", prior, (8, 8), K[0])
    p.write_bytes(b"truncated")
    with pytest.warns(UserWarning, match="unreadable"):
        out = cache.get_or_compute(prior, img, K, "s", ["f"])
    assert prior.calls == [1, 1] and out.depth_b1hw.shape == (1, 1, 8, 8)
    assert cache.get("s", "f", prior, (8, 8), K[0]) is not None


def test_cache_concurrent_writers(tmp_path):
    """Writers racing on one key (as DataLoader workers do) leave a complete, readable file."""
    cache = PriorCache(tmp_path)
    prior = _Counting()
    img, K = torch.rand(1, 3, 64, 64), _K(64, 64)
    out = prior.predict(img, K)
    errors = []

    def work():
        try:
            for _ in range(5):
                cache.put("s", "f", prior, out, K_44=K[0])
                got = cache.get("s", "f", prior, (64, 64), K[0])
                assert got is not None
        except Exception as e:  # pragma: no cover - reported below
            errors.append(e)

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        threads = [threading.Thread(target=work) for _ in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    assert not errors
    assert not list(cache.path("s", "f", prior, (64, 64), K[0]).parent.glob(".tmp-*"))


def test_file_digest(tmp_path):
    from monoprior.priors import file_digest

    d = tmp_path / "w"
    d.mkdir()
    (d / "a.bin").write_bytes(b"1234")
    first = file_digest(d)
    assert first == file_digest(d) and len(first) == 16
    (d / "a.bin").write_bytes(b"1235")
    assert file_digest(d) != first
    assert file_digest(d / "a.bin") != file_digest(d)
    with pytest.raises(InputError):
        file_digest(tmp_path / "missing")
