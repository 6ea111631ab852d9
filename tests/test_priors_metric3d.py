"""Metric3D adapter: real torch.hub/checkpoint loading code and pre/post-processing, exercised with a
stand-in network that has Metric3D's ``inference`` interface and documented outputs."""

from __future__ import annotations

import math
import textwrap

import pytest
import torch

from monoprior.geometry import K_33_to_44, camera_rays, invert_intrinsics
from monoprior.io.errors import InputError
from monoprior.priors import get_prior
from monoprior.priors.metric3d import PAD_MEAN, PAD_STD, resize_and_pad

# Source of the stand-in, used directly and as the hubconf.py of a fake local clone.
STANDIN_SRC = textwrap.dedent('''
    import math
    import torch
    import torch.nn as nn

    dependencies = ["torch"]

    class FakeRAFTDecoder(nn.Module):
        """Like RAFTDepthNormalDPTDecoder5: lazily builds its depth-bin anchors with device="cuda"
        for the first batch size it sees."""

        def __init__(self):
            super().__init__()
            self.min_val, self.max_val = 0.1, 200.0
            self.num_depth_regressor_anchor = 16
            self.proj = nn.Conv2d(3, 1, 1)

        def get_bins(self, bins_num):
            v = torch.linspace(math.log(self.min_val), math.log(self.max_val), bins_num, device="cuda")
            return torch.exp(v)

        def anchors(self, b):
            if "depth_expectation_anchor" not in self._buffers:
                self.register_buffer("depth_expectation_anchor",
                                     self.get_bins(self.num_depth_regressor_anchor).unsqueeze(0).repeat(b, 1),
                                     persistent=False)
            return self.depth_expectation_anchor[:b]

    class StandIn(nn.Module):
        """Canonical depth = c + k * (normalised red); confidence 0.5; constant camera-facing normals
        (or ``normal_sign`` times them); kappa = 2 + sigmoid(green). Padding (normalised pixels that
        are exactly 0 in all channels) gets absurd values so that any leftover padding shows."""

        def __init__(self, normal_sign=1.0):
            super().__init__()
            self.c = nn.Parameter(torch.tensor(5.0))
            self.k = nn.Parameter(torch.tensor(0.25))
            self.decode_heads = FakeRAFTDecoder()
            self.normal_sign = normal_sign
            self.inputs = []

        def inference(self, data):
            x = data["input"]
            b = x.shape[0]
            assert tuple(x.shape[-2:]) == (616, 1064)
            a = self.decode_heads.anchors(b)
            assert a.shape == (b, 16) and a.device == x.device
            self.inputs.append(x.detach().clone())
            pad = (x == 0).all(1, keepdim=True)
            depth = self.c + self.k * x[:, 0:1]
            depth = torch.where(pad, torch.full_like(depth, 1.0e4), depth)
            conf = torch.where(pad, torch.full_like(depth, -50.0), torch.full_like(depth, 0.5))
            n = torch.tensor([0.2, -0.3, -1.0], device=x.device)
            n = (n / n.norm()).view(1, 3, 1, 1).expand(b, 3, *x.shape[-2:]) * self.normal_sign
            n = torch.where(pad, -n, n)
            kappa = 2.0 + torch.sigmoid(x[:, 1:2])
            kappa = torch.where(pad, torch.full_like(kappa, 1.0e3), kappa)
            return depth, conf, {"prediction_normal": torch.cat([n, kappa], 1)}

    def metric3d_vit_small(pretrain=False, **kwargs):
        assert pretrain is False
        return StandIn()
''')


def _standin_module():
    ns: dict = {}
    exec(compile(STANDIN_SRC, "<standin>", "exec"), ns)
    return ns


def _image(h, w, b=1, seed=0):
    """Smooth test images whose red channel never equals the padding colour."""
    g = torch.Generator().manual_seed(seed)
    v = torch.linspace(0, 1, h).view(1, 1, h, 1)
    u = torch.linspace(0, 1, w).view(1, 1, 1, w)
    phase = torch.rand(b, 3, 1, 1, generator=g)
    img = 0.5 + 0.2 * torch.sin(3 * u + 2 * v + 6 * phase)
    img[:, 0] = 0.6 + 0.3 * u[:, 0] * v[:, 0] ** 0 * (0.5 + 0.5 * phase[:, 0])  # red in [0.6, 0.9]
    return img.clamp(0, 1)


def _K(fx, fy, cx, cy, b=1):
    return K_33_to_44(torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]))[None].repeat(b, 1, 1)


def _red_normalised(img):
    return (img[:, 0:1] * 255.0 - PAD_MEAN[0]) / PAD_STD[0]


def test_resize_and_pad_geometry():
    img = _image(480, 640)
    x, s, pad = resize_and_pad(img)
    assert x.shape == (1, 3, 616, 1064)
    assert s == pytest.approx(616 / 480)  # 1.2833: height-limited
    nh, nw = int(480 * s), int(640 * s)
    assert (nh, nw) == (616, 821)
    assert pad == (0, 0, (1064 - 821) // 2, 1064 - 821 - (1064 - 821) // 2)
    # padding is the mean colour, i.e. exactly 0 after normalisation; content never is
    assert (x[..., :, : pad[2]] == 0).all() and (x[..., :, 1064 - pad[3]:] == 0).all()
    assert not (x[..., :, pad[2]: 1064 - pad[3]] == 0).all(1).any()
    # a tall frame is width-limited and padded top/bottom
    x2, s2, pad2 = resize_and_pad(_image(400, 300))
    assert s2 == pytest.approx(min(616 / 400, 1064 / 300)) and pad2[2] + pad2[3] == 1064 - int(300 * s2)
    assert pad2[0] + pad2[1] == 616 - int(400 * s2)


@pytest.mark.parametrize("hw", [(480, 640), (400, 300)])
def test_postprocessing_with_standin(hw):
    ns = _standin_module()
    net = ns["StandIn"]()
    prior = get_prior("metric3d", model=net)
    h, w = hw
    b = 2
    img = _image(h, w, b=b)
    K = _K(577.9, 578.5, (w - 1) / 2, (h - 1) / 2, b=b)
    K[1, 0, 0] = 400.0  # per-image focal
    out = prior.predict(img, K)
    assert out.depth_b1hw.shape == (b, 1, h, w) and out.normals_b3hw.shape == (b, 3, h, w)
    assert out.confidence_b2hw.shape == (b, 2, h, w)
    s = min(616 / h, 1064 / w)
    canonical = 5.0 + 0.25 * _red_normalised(img)
    expected = canonical * (K[:, 0, 0].view(-1, 1, 1, 1) * s / 1000.0)
    # padding removed exactly: a leftover padded pixel (canonical 1e4) would show as metres of error
    err = (out.depth_b1hw - expected).abs() / expected
    assert float(err.max()) < 0.01, float(err.max())
    assert float(err.mean()) < 1e-3
    # canonical-focal scaling: a constant canonical depth comes back as c * fx * s / 1000
    ratio = (out.depth_b1hw / canonical).flatten(1).median(1).values
    assert float((ratio / (K[:, 0, 0] * s / 1000.0) - 1).abs().max()) < 2e-3
    # confidence channels: tanh(conf), log(kappa)
    assert float((out.confidence_b2hw[:, 0] - math.tanh(0.5)).abs().max()) < 1e-5
    kappa = 2.0 + torch.sigmoid((img[:, 1] * 255.0 - PAD_MEAN[1]) / PAD_STD[1])
    assert float((out.confidence_b2hw[:, 1] - torch.log(kappa)).abs().max()) < 2e-3
    # normals: unit, the stand-in's camera-facing vector, facing the camera
    n_ref = torch.tensor([0.2, -0.3, -1.0])
    n_ref = n_ref / n_ref.norm()
    assert float((out.normals_b3hw - n_ref.view(1, 3, 1, 1)).abs().max()) < 1e-5
    rays = camera_rays(h, w, invert_intrinsics(K))
    assert ((out.normals_b3hw * rays).sum(1) < 0).float().mean() > 0.9


def test_canonical_clamp_and_batch_growth():
    ns = _standin_module()
    net = ns["StandIn"]()
    with torch.no_grad():
        net.c.fill_(1.0e6)  # absurd canonical depth -> clamped to 300 m
    prior = get_prior("metric3d", model=net)
    out1 = prior.predict(_image(48, 64), _K(60, 60, 31.5, 23.5))
    assert float(out1.depth_b1hw.max()) == pytest.approx(300.0)
    # the decoder's anchors were built for batch 1; a larger batch must still work (and on the CPU)
    out3 = prior.predict(_image(48, 64, b=3), _K(60, 60, 31.5, 23.5, b=3))
    assert out3.depth_b1hw.shape == (3, 1, 48, 64)


def test_without_the_patch_the_decoder_needs_cuda():
    if torch.cuda.is_available():
        pytest.skip("CUDA present: the unpatched decoder works")
    ns = _standin_module()
    x, _, _ = resize_and_pad(_image(48, 64))
    with pytest.raises((RuntimeError, AssertionError, AttributeError)):
        ns["StandIn"]().inference({"input": x})


def test_flipped_normals_warn():
    ns = _standin_module()
    prior = get_prior("metric3d", model=ns["StandIn"](normal_sign=-1.0))
    with pytest.warns(UserWarning, match="face away"):
        prior.predict(_image(48, 64), _K(60, 60, 31.5, 23.5))
    # normal_sign=-1 converts such a checkpoint to the project convention
    prior2 = get_prior("metric3d", model=ns["StandIn"](normal_sign=-1.0), normal_sign=-1)
    out = prior2.predict(_image(48, 64), _K(60, 60, 31.5, 23.5))
    assert float(out.normals_b3hw[:, 2].max()) < 0


def _fake_clone(tmp_path):
    repo = tmp_path / "Metric3D"
    repo.mkdir()
    (repo / "hubconf.py").write_text(STANDIN_SRC)
    return repo


def test_hub_loading_from_local_clone_and_checkpoint(tmp_path):
    repo = _fake_clone(tmp_path)
    ns = _standin_module()
    ref = ns["StandIn"]()
    state = ref.state_dict()
    state["c"] = torch.tensor(7.0)
    ckpt = tmp_path / "metric_depth_vit_small_800k.pth"
    torch.save({"model_state_dict": state}, ckpt)
    prior = get_prior("metric3d", weights=ckpt, repo=repo)
    assert prior.load_report == {"missing": [], "unexpected": []}
    assert prior.weights_id.startswith("metric3d_vit_small-")
    img, K = _image(96, 128), _K(100.0, 100.0, 63.5, 47.5)
    out = prior.predict(img, K)
    s = min(616 / 96, 1064 / 128)
    expected = (7.0 + 0.25 * _red_normalised(img)) * 100.0 * s / 1000.0
    assert float(((out.depth_b1hw - expected).abs() / expected).max()) < 0.01
    # a folder holding the clone and one checkpoint also works
    (repo / ckpt.name).write_bytes(ckpt.read_bytes())
    assert get_prior("metric3d", weights=repo).load_report["missing"] == []


def test_checkpoint_key_checking(tmp_path):
    repo = _fake_clone(tmp_path)
    ns = _standin_module()
    state = ns["StandIn"]().state_dict()
    partial = {k: v for k, v in state.items() if k != "c"}
    bad = tmp_path / "partial.pth"
    torch.save({"model_state_dict": partial}, bad)
    with pytest.raises(InputError, match="missing"):
        get_prior("metric3d", weights=bad, repo=repo)
    extra = dict(state, **{"unused.weight": torch.zeros(2)})
    ok = tmp_path / "extra.pth"
    torch.save({"model_state_dict": extra}, ok)
    with pytest.warns(UserWarning, match="unexpected"):
        prior = get_prior("metric3d", weights=ok, repo=repo)
    assert prior.load_report["unexpected"] == ["unused.weight"]
    with pytest.raises(InputError, match="hubconf"):
        get_prior("metric3d", weights=ok, repo=tmp_path / "nowhere")
    with pytest.raises(InputError):
        get_prior("metric3d", weights=None)
