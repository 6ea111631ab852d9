"""Image encoders (monoprior.model.encoders): shapes, strides, channels, gradients, parameter counts
against the reference torchvision models, TF "SAME" padding, and agreement of the MobileNetV2 loaded
from the quantised TFLite file with the TFLite runtime on real frames."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from monoprior.io.errors import InputError
from monoprior.io.tflite import read_tflite
from monoprior.model.encoders import (
    ENCODER_NAMES,
    IMAGENET_MEAN,
    IMAGENET_STD,
    Conv2dSame,
    InputAdapter,
    build_encoder,
    canonical_encoder_name,
)

EXPECTED_CH = {
    "resnet18": [64, 64, 128, 256, 512],
    "mobilenet_v2": [16, 24, 32, 96, 320],
    "efficientnet_v2_s": [24, 48, 64, 160, 256],  # SimpleRecon's cur_feats: 48/64/160 at 1/4..1/16
}


def _imagenet_normalise(img_hw3_uint8: np.ndarray) -> torch.Tensor:
    x = torch.from_numpy(np.ascontiguousarray(img_hw3_uint8)).permute(2, 0, 1)[None].float() / 255.0
    return (x - torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)) / torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)


@pytest.fixture(scope="module")
def encoders():
    torch.manual_seed(0)
    return {n: build_encoder(n) for n in ENCODER_NAMES}


def test_names_aliases_and_unknown():
    assert canonical_encoder_name("EfficientNetV2_S") == "efficientnet_v2_s"
    assert canonical_encoder_name("tf_efficientnetv2_s") == "efficientnet_v2_s"
    assert canonical_encoder_name("mobilenetv2") == "mobilenet_v2"
    assert canonical_encoder_name("ResNet-18") == "resnet18"
    with pytest.raises(ValueError) as e:
        build_encoder("vgg16")
    for n in ENCODER_NAMES:
        assert n in str(e.value)


@pytest.mark.parametrize("hw", [(48, 64), (96, 128), (50, 70)])
def test_shapes_strides_channels(encoders, hw):
    h, w = hw
    x = torch.randn(2, 3, h, w)
    for name, enc in encoders.items():
        enc.eval()
        with torch.no_grad():
            feats = enc(x)
        assert enc.num_ch_enc == EXPECTED_CH[name]
        assert len(feats) == 5
        for f, c, s in zip(feats, enc.num_ch_enc, (2, 4, 8, 16, 32)):
            assert tuple(f.shape) == (2, c, -(-h // s), -(-w // s)), (name, s)
            assert torch.isfinite(f).all()


def test_tf_padding_variants_keep_strides():
    x = torch.randn(1, 3, 50, 70)
    for enc, ch in ((build_encoder("mobilenet_v2", fold_bn=True, tf_padding=True), EXPECTED_CH["mobilenet_v2"]),
                    (build_encoder("efficientnet_v2_s", tf_padding=True), EXPECTED_CH["efficientnet_v2_s"])):
        assert isinstance(enc.features[0][0], Conv2dSame)
        with torch.no_grad():
            feats = enc.eval()(x)
        assert [tuple(f.shape[1:]) for f in feats] == [(c, -(-50 // s), -(-70 // s))
                                                       for c, s in zip(ch, (2, 4, 8, 16, 32))]


def test_gradients_reach_every_parameter(encoders):
    x = torch.randn(2, 3, 48, 64, requires_grad=True)
    for name, enc in encoders.items():
        enc.train()
        enc.zero_grad(set_to_none=True)
        loss = sum(f.square().mean() for f in enc(x))
        loss.backward()
        params = list(enc.named_parameters())
        missing = [n for n, p in params if p.grad is None]
        assert not missing, (name, missing[:3])
        assert all(torch.isfinite(p.grad).all() for _, p in params)
        nonzero = sum(bool(p.grad.abs().sum() > 0) for _, p in params)
        assert nonzero == len(params), (name, nonzero, len(params))
        assert x.grad is not None and x.grad.abs().sum() > 0
        x.grad = None


def test_parameter_counts_match_torchvision():
    # torchvision: resnet18 11,689,512 with fc (512*1000+1000); mobilenet_v2 3,504,872 of which
    # `features` 2,223,872; efficientnet_v2_s 21,458,488 = body + head conv 256->1280 (330,240) + fc.
    def n(m):
        return sum(p.numel() for p in m.parameters())

    assert n(build_encoder("resnet18")) == 11_689_512 - 513_000
    mb = build_encoder("mobilenet_v2", with_classifier=True)
    assert n(mb.features) == 2_223_872 and n(mb) == 3_504_872
    assert mb.num_encoder_parameters() == 2_223_872 - (320 * 1280 + 2 * 1280)
    assert n(build_encoder("mobilenet_v2")) == mb.num_encoder_parameters()
    assert n(build_encoder("efficientnetv2_s")) == 21_458_488 - 1_281_000 - 330_240


def test_efficientnet_structure():
    enc = build_encoder("efficientnet_v2_s")
    stages = list(enc.features)[1:]
    assert [len(s) for s in stages] == [2, 4, 4, 6, 9, 15]
    assert [type(s[0]).__name__ for s in stages] == ["FusedMBConv"] * 3 + ["MBConv"] * 3
    se = stages[3][0].block[2]  # first MBConv: 64 in, 256 expanded, SE squeeze 64 / 4
    assert (se.fc1.in_channels, se.fc1.out_channels) == (256, 16)
    assert enc.features[0][0].out_channels == 24


def test_conv2d_same_padding():
    torch.manual_seed(1)
    for size, stride in [(8, 2), (9, 2), (8, 1), (7, 3)]:
        conv = Conv2dSame(2, 3, 3, stride=stride)
        x = torch.randn(1, 2, size, size)
        y = conv(x)
        assert y.shape[-1] == -(-size // stride)
        total = max((y.shape[-1] - 1) * stride + 3 - size, 0)
        lo, hi = total // 2, total - total // 2  # TF: extra pixel at the bottom/right
        ref = F.conv2d(F.pad(x, [lo, hi, lo, hi]), conv.weight, conv.bias, stride)
        torch.testing.assert_close(y, ref)
    conv = Conv2dSame(1, 1, 3, stride=2, bias=False)
    # even size, stride 2: no pad top/left, so the first output sees rows/cols 0..2
    with torch.no_grad():
        conv.weight.fill_(1.0)
    x = torch.zeros(1, 1, 4, 4)
    x[..., 0, 0] = 1.0
    assert conv(x)[0, 0, 0, 0] == 1.0
    x = torch.zeros(1, 1, 4, 4)
    x[..., 3, 3] = 1.0  # the padded bottom/right row still sees the last pixel
    assert conv(x)[0, 0, 1, 1] == 1.0


def test_input_adapter_maps_imagenet_to_tflite_space():
    ad = InputAdapter()
    img = np.arange(0, 256, dtype=np.uint8)[None, :, None].repeat(3, axis=2)
    x = _imagenet_normalise(img)
    assert torch.equal(ad(x), x)
    ad.set_tflite_input(1 / 127.5, 127)
    expect = (torch.arange(256, dtype=torch.float32) - 127) / 127.5
    torch.testing.assert_close(ad(x)[0, :, 0, :], expect.expand(3, 256), atol=1e-5, rtol=0)


def test_state_dict_file_round_trip_and_errors(tmp_path):
    from safetensors.torch import save_file

    torch.manual_seed(2)
    src = build_encoder("resnet18").eval()
    sd = {k: v.contiguous() for k, v in src.state_dict().items() if not k.startswith("input_adapter.")}
    sd["fc.weight"] = torch.zeros(1000, 512)  # torchvision checkpoints carry the head: ignored
    save_file(sd, str(tmp_path / "r18.safetensors"))
    torch.save(sd, tmp_path / "r18.pth")
    x = torch.randn(1, 3, 48, 64)
    with torch.no_grad():
        ref = src(x)
        for f in ("r18.safetensors", "r18.pth"):
            got = build_encoder("resnet18", tmp_path / f).eval()(x)
            for a, b in zip(got, ref):
                torch.testing.assert_close(a, b)
    with pytest.raises(InputError):
        build_encoder("mobilenet_v2", tmp_path / "r18.safetensors")  # wrong architecture
    with pytest.raises(InputError):
        build_encoder("resnet18", tmp_path / "absent.pth")
    (tmp_path / "bad.tflite").write_bytes(b"not a model")
    with pytest.raises(InputError):
        build_encoder("mobilenet_v2", tmp_path / "bad.tflite")
    with pytest.raises(InputError):
        build_encoder("resnet18", tmp_path / "bad.tflite")


# ------------------------------------------------------------------------------------------------
# MobileNetV2 from the quantised TFLite file against the TFLite runtime



@pytest.fixture(scope="module")
def tflite_run(mobilenet_tflite_path, icl_dir):
    """Run the TFLite interpreter on two ICL-NUIM frames (squashed to 224x224) keeping every
    activation: returns the parsed model and, per frame, (image, {tensor index: (real NCHW, step)})."""
    litert = pytest.importorskip("ai_edge_litert.interpreter")
    from PIL import Image

    tfm = read_tflite(mobilenet_tflite_path)
    produced = {t for op in tfm.operators for t in op.outputs}
    it = litert.Interpreter(str(mobilenet_tflite_path), experimental_preserve_all_tensors=True)
    it.allocate_tensors()
    det = {d["index"]: d for d in it.get_tensor_details()}
    runs = []
    for frame in ("0.jpg", "600.jpg"):
        img = np.asarray(Image.open(icl_dir / "rgb" / frame).convert("RGB").resize((224, 224), Image.BILINEAR))
        it.set_tensor(tfm.inputs[0], img[None])
        it.invoke()
        acts = {}
        for i in produced:
            s, z = det[i]["quantization"]
            a = torch.from_numpy((it.get_tensor(i).astype(np.float32) - z) * s)
            acts[i] = (a.permute(0, 3, 1, 2) if a.ndim == 4 else a, s, z)
        runs.append((img, acts))
    return tfm, runs


def _tensor_index(tfm, name: str) -> int:
    hits = [t.index for t in tfm.tensors if t.name.split(";")[0] == f"MobileNetV2/{name}" and t.data is None]
    assert len(hits) == 1, name
    return hits[0]


@pytest.mark.realdata
def test_tflite_every_conv_agrees_to_half_a_step(mobilenet_tflite_path, tflite_run):
    """Every one of the 53 convolutions, fed TFLite's own input activation, reproduces TFLite's int8
    output to rounding (half a step), once clipped to the output's int8 range (TFLite saturates there:
    e.g. block 8's projection reaches -18.6 where its range stops at -16.5). This pins weight layouts
    (OHWI, depthwise 1HWC), per-channel dequantisation, biases, strides and the "SAME" padding."""
    tfm, runs = tflite_run
    model = build_encoder("mobilenet_v2", mobilenet_tflite_path, with_classifier=True).eval()
    sym = build_encoder("mobilenet_v2", mobilenet_tflite_path, tf_padding=False).eval()
    convs = [op for op in tfm.operators if op.opcode in ("CONV_2D", "DEPTHWISE_CONV_2D")]
    mods = [m for m in model.features.modules() if isinstance(m, torch.nn.Conv2d)]
    mods_sym = [m for m in sym.features.modules() if isinstance(m, torch.nn.Conv2d)]
    assert len(convs) == 53 and len(mods) == 52
    _, acts = runs[1]
    worst = 0.0
    for k, op in enumerate(convs):
        x = acts[op.inputs[0]][0]
        y_ref, step, zp = acts[op.outputs[0]]
        lo, hi = (-128 - zp) * step, (127 - zp) * step  # int8 activations
        if op.options["fused_activation_function"] == "RELU6":
            lo, hi = max(lo, 0.0), min(hi, 6.0)
        with torch.no_grad():
            if k < 52:
                y = mods[k](x)
            else:  # classifier: 1x1 conv on the pooled 1280 vector == Linear
                y = model.classifier[1](x.flatten(1)).view_as(y_ref)
            err = ((y.clamp(lo, hi) - y_ref).abs().max() / step).item()
            worst = max(worst, err)
            if k < 51 and op.options["stride_h"] == 2:  # symmetric padding breaks stride-2 ops
                err_sym = ((mods_sym[k](x).clamp(lo, hi) - y_ref).abs().max() / step).item()
                assert err_sym > 10, (op.index, err_sym)
    assert worst <= 0.5 + 1e-3, worst


@pytest.mark.realdata
def test_tflite_network_agrees_within_quantisation_noise(mobilenet_tflite_path, tflite_run):
    """The whole float network against the int8 one on real frames, ImageNet-normalised input:
    same top-1 and top-5 set, logits correlated > 0.99, every feature tap within 15% relative error
    (measured: logits max 0.34-0.50 apart = 5-8 logit steps; taps 5-13%)."""
    tfm, runs = tflite_run
    model = build_encoder("mobilenet_v2", mobilenet_tflite_path, with_classifier=True).eval()
    taps = [_tensor_index(tfm, n) for n in (
        "expanded_conv_1/project/batch_norm/FusedBatchNormV3", "expanded_conv_3/add/add",
        "expanded_conv_6/add/add", "expanded_conv_13/add/add",
        "expanded_conv_17/project/batch_norm/FusedBatchNormV3")]
    logits_idx = _tensor_index(tfm, "top/SpatialSqueeze/Reshape")
    for img, acts in runs:
        x = _imagenet_normalise(img)
        with torch.no_grad():
            feats = model(x)
            logits = model.classify(x)[0]
        ref, step, _ = acts[logits_idx]
        ref = ref[0]
        assert int(logits.argmax()) == int(ref.argmax())
        assert set(logits.topk(5).indices.tolist()) == set(ref.topk(5).indices.tolist())
        assert np.corrcoef(logits.numpy(), ref.numpy())[0, 1] > 0.99
        assert (logits - ref).abs().max() < 12 * step
        for f, i in zip(feats, taps):
            a, s, _ = acts[i]
            assert f.shape == a.shape
            rel = ((f - a).norm() / a.norm()).item()
            assert rel < 0.15, (i, rel)
            assert (f - a).abs().mean() < 2.0 * s, i
