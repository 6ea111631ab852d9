"""Depth Anything V2 adapter on the real transformers architecture (built from a config, saved by the
test itself: nothing is downloaded)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from monoprior.geometry import K_33_to_44
from monoprior.io.errors import InputError
from monoprior.priors import get_prior
from monoprior.priors.depth_anything import multiple_of_14_size

transformers = pytest.importorskip("transformers")


@pytest.fixture(scope="module")
def da_folder(tmp_path_factory):
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation

    torch.manual_seed(0)
    cfg = DepthAnythingConfig(depth_estimation_type="metric", max_depth=20)  # int field: not 20.0
    model = DepthAnythingForDepthEstimation(cfg).eval()
    folder = tmp_path_factory.mktemp("da_v2_metric")
    model.save_pretrained(folder)
    return folder


def _K(h, w, b=1):
    return K_33_to_44(torch.tensor([[0.9 * w, 0, (w - 1) / 2], [0, 0.9 * w, (h - 1) / 2], [0, 0, 1.0]]))[None].repeat(b, 1, 1)


def test_adapter_shapes_range_determinism(da_folder):
    prior = get_prior("depth_anything_v2", da_folder, input_size=140)
    assert prior.needs_weights and prior.max_depth == 20.0
    g = torch.Generator().manual_seed(1)
    img = torch.rand(2, 3, 96, 128, generator=g)
    x = prior.network_input(img)
    assert x.shape == (2, 3, 112, 140)  # 96 x 1.094 = 105 -> 7.5 patches -> 8 (as the DPT processor)
    out = prior.predict(img, _K(96, 128, 2))
    assert out.depth_b1hw.shape == (2, 1, 96, 128) and out.normals_b3hw.shape == (2, 3, 96, 128)
    assert out.confidence_b2hw.shape == (2, 2, 96, 128) and not out.confidence_b2hw.any()
    d = out.depth_b1hw
    assert torch.isfinite(d).all() and float(d.min()) > 0 and float(d.max()) <= 20.0 + 1e-4
    norm = out.normals_b3hw.norm(dim=1)
    assert torch.allclose(norm, torch.ones_like(norm), atol=1e-4)
    again = prior.predict(img, _K(96, 128, 2))
    assert torch.equal(again.depth_b1hw, out.depth_b1hw)
    # batched == one at a time
    single = prior.predict(img[1:], _K(96, 128))
    assert float((single.depth_b1hw - out.depth_b1hw[1:]).abs().max()) < 1e-4
    # the adapter's depth is the model's predicted_depth (metres), resized back
    with torch.no_grad():
        raw = prior.model(pixel_values=x).predicted_depth
    assert raw.shape[-2:] == (112, 140)
    assert float(raw.mean()) == pytest.approx(float(d.mean()), rel=0.02)


def test_preprocessing_matches_transformers_processor(da_folder):
    """Our torch resize/normalise reproduces the DPT processor's sizes and values (PIL backend)."""
    from transformers import DPTImageProcessor

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        proc = DPTImageProcessor(do_resize=True, size={"height": 518, "width": 518}, keep_aspect_ratio=True,
                                 ensure_multiple_of=14, resample=3, do_rescale=True, do_normalize=True,
                                 image_mean=[0.485, 0.456, 0.406], image_std=[0.229, 0.224, 0.225], do_pad=False)
    for h, w, size in [(480, 640, 518), (96, 128, 518), (968, 1296, 518), (400, 300, 518), (96, 128, 140)]:
        nh, nw = multiple_of_14_size(h, w, size)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ref_shape = proc(images=np.zeros((h, w, 3), np.uint8), size={"height": size, "width": size},
                             return_tensors="np")["pixel_values"].shape
        assert (nh, nw) == tuple(ref_shape[-2:]), (h, w, size)
    prior = get_prior("depth_anything_v2", da_folder)
    yy, xx = np.mgrid[0:120, 0:160]
    img = np.stack([128 + 100 * np.sin(xx / 9.0), 128 + 100 * np.cos(yy / 7.0), 60 + xx + 0 * yy], -1)
    img = np.clip(img, 0, 255).astype(np.uint8)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = torch.from_numpy(proc(images=img, return_tensors="np")["pixel_values"])
    ours = prior.network_input(torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255.0)
    assert ours.shape == ref.shape
    assert float((ours - ref).abs().mean()) < 0.03


def test_relative_model_is_refused(tmp_path):
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation

    cfg = DepthAnythingConfig(depth_estimation_type="relative", fusion_hidden_size=16, head_hidden_size=8,
                              neck_hidden_sizes=[8, 16, 32, 64],
                              backbone_config={"model_type": "dinov2", "hidden_size": 48, "num_hidden_layers": 4,
                                               "num_attention_heads": 2, "out_indices": [1, 2, 3, 4],
                                               "reshape_hidden_states": False, "image_size": 56,
                                               "patch_size": 14},
                              reassemble_hidden_size=48)
    DepthAnythingForDepthEstimation(cfg).save_pretrained(tmp_path / "rel")
    with pytest.raises(InputError, match="relative"):
        get_prior("depth_anything_v2", tmp_path / "rel")
    with pytest.raises(InputError):
        get_prior("depth_anything_v2", tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="config.json"):
        get_prior("depth_anything_v2", tmp_path / "empty")
