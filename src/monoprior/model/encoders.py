"""Image encoders in plain ``torch.nn``: ResNet-18, MobileNetV2 and EfficientNetV2-S.

timm and torchvision are not used (installing either replaces this machine's CPU torch), so the
three standard architectures are rebuilt here with the same layer structure, channel counts and
parameter names as torchvision's ``resnet18``, ``mobilenet_v2`` and ``efficientnet_v2_s`` (the
latter is the same network as timm's ``tf_efficientnetv2_s``). A torchvision state dict therefore
loads into them directly (``pretrained_path`` to a ``.pth``/``.pt``/``.safetensors`` file).

API (the model code builds against this)::

    enc = build_encoder("efficientnet_v2_s")          # or "resnet18", "mobilenet_v2", aliases
    feats = enc(x_b3hw)                               # x normalised with ImageNet mean/std
    # -> list of 5 maps at strides 2, 4, 8, 16, 32 with channels enc.num_ch_enc

Feature taps (the last block of each stride, as timm's ``features_only``):

=================  ===========================  ==========================================
encoder            ``num_ch_enc``               taps
=================  ===========================  ==========================================
resnet18           [64, 64, 128, 256, 512]      relu(bn1(conv1)), layer1..layer4
mobilenet_v2       [16, 24, 32, 96, 320]        features.1, .3, .6, .13, .17
efficientnet_v2_s  [24, 48, 64, 160, 256]       features.1, .2, .3, .5, .6 (stages 0,1,2,4,5)
=================  ===========================  ==========================================

EfficientNetV2-S taps give SimpleRecon's ``cur_feats`` channels: 48/64/160 at 1/4, 1/8, 1/16
(and 24 at 1/2, 256 at 1/32), as docs/method.md §1.1 states.

MobileNetV2 from TFLite
-----------------------
``build_encoder("mobilenet_v2", "tf2_mobilenet_v2_1.0_224_ptq.tflite")`` dequantises the int8
ImageNet weights (``scale * (q - zero_point)``, per-channel). That file has BatchNorm folded into the
convolutions, so the network is built with conv bias and identity norm (``fold_bn=True``), and with
TensorFlow's "SAME" padding (``tf_padding=True``; asymmetric for stride 2 on even sizes: the extra
row/column goes bottom/right), which the weights were trained with.

Normalisation: the API stays "ImageNet-normalised in". The TFLite model expects
``(pixel - 127) / 127.5`` (its uint8 input has scale 1/127.5, zero point 127), i.e. about
``2 * rgb - 1``. Every encoder starts with an :class:`InputAdapter`, a fixed per-channel affine map
(persistent buffers, so checkpoints keep it); it is the identity for torchvision-style weights and
maps ImageNet-normalised input to the TFLite input space when TFLite weights are loaded.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

import torch
import torch.nn.functional as F
from torch import nn

from monoprior.io.errors import InputError

__all__ = [
    "ENCODER_NAMES",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "Conv2dSame",
    "EfficientNetV2SEncoder",
    "InputAdapter",
    "MobileNetV2Encoder",
    "ResNet18Encoder",
    "build_encoder",
    "canonical_encoder_name",
    "load_mobilenet_v2_tflite",
]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

ENCODER_NAMES = ("resnet18", "mobilenet_v2", "efficientnet_v2_s")
_ALIASES = {
    "resnet18": "resnet18", "resnet_18": "resnet18", "resnet-18": "resnet18",
    "mobilenet_v2": "mobilenet_v2", "mobilenetv2": "mobilenet_v2", "mobilenet-v2": "mobilenet_v2",
    "mobilenetv2_100": "mobilenet_v2", "mobilenet_v2_100": "mobilenet_v2",
    "efficientnet_v2_s": "efficientnet_v2_s", "efficientnetv2_s": "efficientnet_v2_s",
    "efficientnet-v2-s": "efficientnet_v2_s", "efficientnetv2-s": "efficientnet_v2_s",
    "tf_efficientnetv2_s": "efficientnet_v2_s", "tf_efficientnetv2_s_in21ft1k": "efficientnet_v2_s",
    "tf_efficientnetv2_s.in21k_ft_in1k": "efficientnet_v2_s", "efficientnet": "efficientnet_v2_s",
}


def canonical_encoder_name(name: str) -> str:
    """Map a name or alias (case-insensitive) to one of :data:`ENCODER_NAMES`; ValueError if unknown."""
    key = str(name).strip().lower()
    if key not in _ALIASES:
        raise ValueError(f"unknown encoder {name!r}; valid names: {', '.join(ENCODER_NAMES)} "
                         f"(aliases: {', '.join(sorted(k for k in _ALIASES if k not in ENCODER_NAMES))})")
    return _ALIASES[key]


# ------------------------------------------------------------------------------------------------
# Building blocks


class InputAdapter(nn.Module):
    """Fixed per-channel affine ``x * scale_c + shift_c`` applied to the ImageNet-normalised input."""

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("scale_c", torch.ones(1, 3, 1, 1))
        self.register_buffer("shift_c", torch.zeros(1, 3, 1, 1))

    def set_affine(self, scale_c, shift_c) -> None:
        self.scale_c.copy_(torch.as_tensor(scale_c, dtype=torch.float32).view(1, 3, 1, 1))
        self.shift_c.copy_(torch.as_tensor(shift_c, dtype=torch.float32).view(1, 3, 1, 1))

    def set_tflite_input(self, q_scale: float, q_zero_point: float) -> None:
        """Map ImageNet-normalised x to a uint8-input TFLite model's real input ``s * (255 rgb - z)``."""
        mean = torch.tensor(IMAGENET_MEAN)
        std = torch.tensor(IMAGENET_STD)
        # rgb = x * std + mean;  real = q_scale * (255 * rgb - z)
        self.set_affine(q_scale * 255.0 * std, q_scale * (255.0 * mean - q_zero_point))

    def is_identity(self) -> bool:
        return bool(torch.all(self.scale_c == 1) and torch.all(self.shift_c == 0))

    def forward(self, x_b3hw: torch.Tensor) -> torch.Tensor:
        return x_b3hw * self.scale_c + self.shift_c  # exact (x * 1 + 0) when identity


def _same_pad(size: int, k: int, s: int, d: int) -> int:
    """Total TensorFlow 'SAME' padding along one axis."""
    out = -(-size // s)
    return max((out - 1) * s + (k - 1) * d + 1 - size, 0)


class Conv2dSame(nn.Conv2d):
    """``nn.Conv2d`` with TensorFlow "SAME" padding: total pad split with the extra pixel at the
    bottom/right (what TF does for stride 2 on even sizes). Same parameters as ``nn.Conv2d``."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs["padding"] = 0
        super().__init__(*args, **kwargs)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        ih, iw = x.shape[-2:]
        ph = _same_pad(ih, self.kernel_size[0], self.stride[0], self.dilation[0])
        pw = _same_pad(iw, self.kernel_size[1], self.stride[1], self.dilation[1])
        if ph or pw:
            x = F.pad(x, [pw // 2, pw - pw // 2, ph // 2, ph - ph // 2])
        return F.conv2d(x, self.weight, self.bias, self.stride, 0, self.dilation, self.groups)


def _conv(cin: int, cout: int, k: int, stride: int = 1, groups: int = 1, bias: bool = False,
          tf_padding: bool = False) -> nn.Conv2d:
    if tf_padding:
        return Conv2dSame(cin, cout, k, stride=stride, groups=groups, bias=bias)
    return nn.Conv2d(cin, cout, k, stride=stride, padding=(k - 1) // 2, groups=groups, bias=bias)


def _norm(c: int, fold_bn: bool, eps: float) -> nn.Module:
    return nn.Identity() if fold_bn else nn.BatchNorm2d(c, eps=eps)


class ConvNormAct(nn.Sequential):
    """conv -> BatchNorm (or Identity when BN is folded into the conv bias) -> activation.
    Children are named 0, 1, 2 like torchvision's ``Conv2dNormActivation``."""

    def __init__(self, cin: int, cout: int, k: int, stride: int = 1, groups: int = 1,
                 act: Callable[[], nn.Module] | None = None, fold_bn: bool = False,
                 tf_padding: bool = False, eps: float = 1e-5) -> None:
        layers: list[nn.Module] = [_conv(cin, cout, k, stride, groups, bias=fold_bn, tf_padding=tf_padding),
                                   _norm(cout, fold_bn, eps)]
        if act is not None:
            layers.append(act())
        super().__init__(*layers)


def _drop_path(x: torch.Tensor, p: float, training: bool) -> torch.Tensor:
    """Stochastic depth on the residual branch (one keep/drop per sample)."""
    if p <= 0.0 or not training:
        return x
    keep = 1.0 - p
    mask = x.new_empty((x.shape[0],) + (1,) * (x.ndim - 1)).bernoulli_(keep)
    return x * mask / keep


class _EncoderBase(nn.Module):
    num_ch_enc: list[int]
    strides: tuple[int, ...] = (2, 4, 8, 16, 32)

    def num_encoder_parameters(self) -> int:
        """Parameters used by :meth:`forward` (excludes optional heads)."""
        head = {id(p) for p in self.head_parameters()}
        return sum(p.numel() for p in self.parameters() if id(p) not in head)

    def head_parameters(self) -> list[nn.Parameter]:
        return []


# ------------------------------------------------------------------------------------------------
# ResNet-18


class BasicBlock(nn.Module):
    """ResNet basic block (torchvision layout: conv1, bn1, relu, conv2, bn2, downsample)."""

    def __init__(self, cin: int, cout: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet18Encoder(_EncoderBase):
    """torchvision ``resnet18`` without avgpool/fc (11,176,512 parameters)."""

    def __init__(self) -> None:
        super().__init__()
        self.input_adapter = InputAdapter()
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        chans = [64, 64, 128, 256, 512]
        for i in range(1, 5):
            stride = 1 if i == 1 else 2
            setattr(self, f"layer{i}", nn.Sequential(BasicBlock(chans[i - 1], chans[i], stride),
                                                     BasicBlock(chans[i], chans[i], 1)))
        self.num_ch_enc = chans
        _init_weights(self)

    def forward(self, x_b3hw: torch.Tensor) -> list[torch.Tensor]:
        x = self.relu(self.bn1(self.conv1(self.input_adapter(x_b3hw))))
        feats = [x]
        x = self.layer1(self.maxpool(x))
        feats.append(x)
        for layer in (self.layer2, self.layer3, self.layer4):
            x = layer(x)
            feats.append(x)
        return feats


# ------------------------------------------------------------------------------------------------
# MobileNetV2

# (expansion t, channels c, repeats n, first stride s), Sandler et al. 2018, Table 2
_MBV2_CFG = ((1, 16, 1, 1), (6, 24, 2, 2), (6, 32, 3, 2), (6, 64, 4, 2), (6, 96, 3, 1), (6, 160, 3, 2),
             (6, 320, 1, 1))
_MBV2_TAPS = (1, 3, 6, 13, 17)


class InvertedResidual(nn.Module):
    """MobileNetV2 block: [1x1 expand] -> 3x3 depthwise -> 1x1 linear project (+ identity skip)."""

    def __init__(self, cin: int, cout: int, stride: int, t: int, fold_bn: bool, tf_padding: bool) -> None:
        super().__init__()
        mid = cin * t
        self.use_res_connect = stride == 1 and cin == cout
        layers: list[nn.Module] = []
        if t != 1:
            layers.append(ConvNormAct(cin, mid, 1, act=nn.ReLU6, fold_bn=fold_bn, tf_padding=tf_padding))
        layers += [
            ConvNormAct(mid, mid, 3, stride, groups=mid, act=nn.ReLU6, fold_bn=fold_bn, tf_padding=tf_padding),
            _conv(mid, cout, 1, bias=fold_bn, tf_padding=tf_padding),
            _norm(cout, fold_bn, 1e-5),
        ]
        self.conv = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.conv(x)
        return x + y if self.use_res_connect else y


class MobileNetV2Encoder(_EncoderBase):
    """MobileNetV2 1.0 (torchvision ``mobilenet_v2`` layout).

    ``fold_bn``: conv bias + identity norm (for weights with BatchNorm folded in, e.g. TFLite).
    ``tf_padding``: TensorFlow "SAME" padding. ``with_classifier``: also build ``features.18``
    (1x1 conv to 1280) and ``classifier`` (dropout + linear to ``num_classes``) for :meth:`classify`;
    :meth:`forward` never uses them.
    """

    def __init__(self, fold_bn: bool = False, tf_padding: bool = False, with_classifier: bool = False,
                 num_classes: int = 1000) -> None:
        super().__init__()
        self.fold_bn, self.tf_padding = fold_bn, tf_padding
        self.input_adapter = InputAdapter()
        layers: list[nn.Module] = [ConvNormAct(3, 32, 3, 2, act=nn.ReLU6, fold_bn=fold_bn, tf_padding=tf_padding)]
        cin = 32
        for t, c, n, s in _MBV2_CFG:
            for i in range(n):
                layers.append(InvertedResidual(cin, c, s if i == 0 else 1, t, fold_bn, tf_padding))
                cin = c
        self.with_classifier = with_classifier
        if with_classifier:
            layers.append(ConvNormAct(cin, 1280, 1, act=nn.ReLU6, fold_bn=fold_bn, tf_padding=tf_padding))
            self.classifier = nn.Sequential(nn.Dropout(0.2), nn.Linear(1280, num_classes))
        self.features = nn.Sequential(*layers)
        self.num_ch_enc = [16, 24, 32, 96, 320]
        _init_weights(self)

    def head_parameters(self) -> list[nn.Parameter]:
        if not self.with_classifier:
            return []
        return list(self.features[18].parameters()) + list(self.classifier.parameters())

    def forward(self, x_b3hw: torch.Tensor) -> list[torch.Tensor]:
        x = self.input_adapter(x_b3hw)
        feats = []
        for i in range(_MBV2_TAPS[-1] + 1):
            x = self.features[i](x)
            if i in _MBV2_TAPS:
                feats.append(x)
        return feats

    def classify(self, x_b3hw: torch.Tensor) -> torch.Tensor:
        """Class logits ``(B, num_classes)`` (needs ``with_classifier=True``)."""
        if not self.with_classifier:
            raise RuntimeError("MobileNetV2Encoder was built without a classifier (with_classifier=False)")
        x = self.features[18](self.forward(x_b3hw)[-1])
        return self.classifier(x.mean(dim=(2, 3)))


# ------------------------------------------------------------------------------------------------
# EfficientNetV2-S

# (block, expansion, first stride, cin, cout, repeats): Tan & Le 2021 Table 4 (= timm
# tf_efficientnetv2_s arch_def: cn_r2_k3_s1_e1_c24, er_r4_k3_s2_e4_c48, er_r4_k3_s2_e4_c64,
# ir_r6_k3_s2_e4_c128_se0.25, ir_r9_k3_s1_e6_c160_se0.25, ir_r15_k3_s2_e6_c256_se0.25)
_EFFV2S_CFG = (("fused", 1, 1, 24, 24, 2), ("fused", 4, 2, 24, 48, 4), ("fused", 4, 2, 48, 64, 4),
               ("mb", 4, 2, 64, 128, 6), ("mb", 6, 1, 128, 160, 9), ("mb", 6, 2, 160, 256, 15))
_EFFV2S_TAPS = (1, 2, 3, 5, 6)
_EFF_EPS = 1e-3


class SqueezeExcitation(nn.Module):
    """SE: global mean -> 1x1 conv (fc1) -> SiLU -> 1x1 conv (fc2) -> sigmoid gate."""

    def __init__(self, c: int, squeeze: int) -> None:
        super().__init__()
        self.fc1 = nn.Conv2d(c, squeeze, 1)
        self.fc2 = nn.Conv2d(squeeze, c, 1)
        self.activation = nn.SiLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s = self.fc2(self.activation(self.fc1(x.mean(dim=(2, 3), keepdim=True))))
        return x * torch.sigmoid(s)


class FusedMBConv(nn.Module):
    """3x3 conv expand (stride) -> 1x1 project; with expansion 1 a single 3x3 conv-BN-SiLU."""

    def __init__(self, cin: int, cout: int, stride: int, e: int, drop_path: float, tf_padding: bool) -> None:
        super().__init__()
        self.use_res_connect = stride == 1 and cin == cout
        self.drop_path = drop_path
        kw = dict(tf_padding=tf_padding, eps=_EFF_EPS)
        if e == 1:
            layers = [ConvNormAct(cin, cout, 3, stride, act=nn.SiLU, **kw)]
        else:
            layers = [ConvNormAct(cin, cin * e, 3, stride, act=nn.SiLU, **kw),
                      ConvNormAct(cin * e, cout, 1, act=None, **kw)]
        self.block = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.block(x)
        if self.use_res_connect:
            return x + _drop_path(y, self.drop_path, self.training)
        return y


class MBConv(nn.Module):
    """1x1 expand -> 3x3 depthwise (stride) -> SE (squeeze = cin / 4) -> 1x1 project."""

    def __init__(self, cin: int, cout: int, stride: int, e: int, drop_path: float, tf_padding: bool) -> None:
        super().__init__()
        self.use_res_connect = stride == 1 and cin == cout
        self.drop_path = drop_path
        mid = cin * e
        kw = dict(tf_padding=tf_padding, eps=_EFF_EPS)
        self.block = nn.Sequential(
            ConvNormAct(cin, mid, 1, act=nn.SiLU, **kw),
            ConvNormAct(mid, mid, 3, stride, groups=mid, act=nn.SiLU, **kw),
            SqueezeExcitation(mid, max(1, cin // 4)),
            ConvNormAct(mid, cout, 1, act=None, **kw),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.block(x)
        if self.use_res_connect:
            return x + _drop_path(y, self.drop_path, self.training)
        return y


class EfficientNetV2SEncoder(_EncoderBase):
    """EfficientNetV2-S (torchvision ``efficientnet_v2_s`` layout = timm ``tf_efficientnetv2_s``) without
    the 1280-channel head conv and classifier (19,847,248 parameters). BN eps 1e-3 as both.

    ``drop_path_rate``: stochastic depth, rising linearly over the 40 blocks (torchvision trains
    with 0.2; timm ``features_only`` defaults to 0). ``tf_padding``: TF "SAME" padding as timm's
    ``tf_`` variants (needed only for weights ported from TensorFlow).
    """

    def __init__(self, drop_path_rate: float = 0.0, tf_padding: bool = False) -> None:
        super().__init__()
        self.input_adapter = InputAdapter()
        layers: list[nn.Module] = [ConvNormAct(3, 24, 3, 2, act=nn.SiLU, tf_padding=tf_padding, eps=_EFF_EPS)]
        total = sum(c[-1] for c in _EFFV2S_CFG)
        k = 0
        for kind, e, s, cin, cout, n in _EFFV2S_CFG:
            blocks = []
            for i in range(n):
                cls = FusedMBConv if kind == "fused" else MBConv
                blocks.append(cls(cin if i == 0 else cout, cout, s if i == 0 else 1, e,
                                  drop_path_rate * k / total, tf_padding))
                k += 1
            layers.append(nn.Sequential(*blocks))
        self.features = nn.Sequential(*layers)
        self.num_ch_enc = [24, 48, 64, 160, 256]
        _init_weights(self)

    def forward(self, x_b3hw: torch.Tensor) -> list[torch.Tensor]:
        x = self.input_adapter(x_b3hw)
        feats = []
        for i, layer in enumerate(self.features):
            x = layer(x)
            if i in _EFFV2S_TAPS:
                feats.append(x)
        return feats


# ------------------------------------------------------------------------------------------------
# Initialisation and loading


def _init_weights(model: nn.Module) -> None:
    """He (fan-out) init for convs, BN to (1, 0), small-normal linear: torchvision's defaults."""
    for m in model.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, 0, 0.01)
            nn.init.zeros_(m.bias)


def _conv_modules(model: nn.Module) -> list[nn.Conv2d]:
    return [m for m in model.modules() if isinstance(m, nn.Conv2d)]


def load_mobilenet_v2_tflite(model: MobileNetV2Encoder, path: str | os.PathLike) -> MobileNetV2Encoder:
    """Load ImageNet weights dequantised from a TFLite MobileNetV2 1.0 (BN folded, e.g.
    ``tf2_mobilenet_v2_1.0_224_ptq.tflite``) into ``model`` (built with ``fold_bn=True``).

    The file's CONV_2D / DEPTHWISE_CONV_2D ops, in execution order, map one-to-one onto the model's
    convolutions in registration order (stem, 17 blocks, then -- with a classifier -- the 1280 conv
    and the 1x1-conv classifier). Shapes, strides and padding are checked; the input adapter is set
    from the file's input quantisation. Raises :class:`InputError` for a file that does not fit.
    """
    from monoprior.io.tflite import conv_weight_to_torch, depthwise_weight_to_torch, read_tflite

    if not model.fold_bn:
        raise ValueError("load_mobilenet_v2_tflite needs a MobileNetV2Encoder built with fold_bn=True")
    tfm = read_tflite(path)
    convs = [op for op in tfm.operators if op.opcode in ("CONV_2D", "DEPTHWISE_CONV_2D")]
    targets = _conv_modules(model.features)
    n_body = 51  # stem + block 1 (dw, project) + 16 blocks x 3
    if len(convs) != 53:
        raise InputError(path, f"expected a MobileNetV2 1.0 with 53 convolutions, found {len(convs)}")
    pairs = list(zip(convs[:n_body], targets[:n_body]))
    if model.with_classifier:
        pairs.append((convs[51], targets[51]))
    for op, conv in pairs:
        w = tfm.tensor(op.inputs[1]).dequantised()
        b_t = tfm.tensor(op.inputs[2]) if len(op.inputs) > 2 and op.inputs[2] >= 0 else None
        w = depthwise_weight_to_torch(w) if op.opcode == "DEPTHWISE_CONV_2D" else conv_weight_to_torch(w)
        stride = (op.options.get("stride_h", 1), op.options.get("stride_w", 1))
        if tuple(w.shape) != tuple(conv.weight.shape) or stride != tuple(conv.stride):
            raise InputError(path, f"op {op.index} ({op.opcode}) has weights {tuple(w.shape)}, stride {stride}; "
                                   f"the model expects {tuple(conv.weight.shape)}, stride {tuple(conv.stride)}")
        if op.options.get("padding") != "SAME":
            raise InputError(path, f"op {op.index} uses {op.options.get('padding')} padding, expected SAME")
        with torch.no_grad():
            conv.weight.copy_(torch.from_numpy(w))
            conv.bias.copy_(torch.from_numpy(b_t.dequantised()) if b_t is not None else torch.zeros_like(conv.bias))
    if model.with_classifier:
        op = convs[52]
        w = tfm.tensor(op.inputs[1]).dequantised()  # (classes, 1, 1, 1280)
        lin = model.classifier[1]
        if w.shape[0] != lin.out_features or w.shape[-1] != lin.in_features:
            raise InputError(path, f"classifier weights {w.shape} do not fit Linear({lin.in_features}, "
                                   f"{lin.out_features}); build with num_classes={w.shape[0]}")
        with torch.no_grad():
            lin.weight.copy_(torch.from_numpy(w.reshape(w.shape[0], -1)))
            lin.bias.copy_(torch.from_numpy(tfm.tensor(op.inputs[2]).dequantised()))
    inp = tfm.tensor(tfm.inputs[0])
    with torch.no_grad():
        if inp.dtype == "uint8" and inp.quantization is not None:
            model.input_adapter.set_tflite_input(inp.quantization.scale, inp.quantization.zero_point)
        else:  # float input: assume the usual [-1, 1] scaling, 2 * rgb - 1
            model.input_adapter.set_tflite_input(1.0 / 127.5, 127.5)
    return model


_HEAD_PREFIXES = ("fc.", "classifier.", "features.18.", "features.7.")


def _load_state_dict_file(model: nn.Module, path: Path) -> None:
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            sd = load_file(str(path))
        else:
            sd = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as e:
        raise InputError(path, f"cannot read weights ({type(e).__name__}: {e})") from None
    if isinstance(sd, dict) and "state_dict" in sd and isinstance(sd["state_dict"], dict):
        sd = sd["state_dict"]
    if not isinstance(sd, dict):
        raise InputError(path, "weights file does not hold a state dict")
    own = model.state_dict()
    sd = {k: v for k, v in sd.items() if not (k not in own and k.startswith(_HEAD_PREFIXES))}
    missing = [k for k in own if k not in sd and not k.startswith("input_adapter.")]
    unexpected = [k for k in sd if k not in own]
    if missing or unexpected:
        raise InputError(path, f"weights do not fit the {type(model).__name__}: missing {missing[:3]} "
                               f"({len(missing)}), unexpected {unexpected[:3]} ({len(unexpected)})")
    bad = [k for k in sd if tuple(sd[k].shape) != tuple(own[k].shape)]
    if bad:
        raise InputError(path, f"shape mismatch for {bad[0]}: {tuple(sd[bad[0]].shape)} vs "
                               f"{tuple(own[bad[0]].shape)}")
    model.load_state_dict(sd, strict=False)


def build_encoder(name: str, pretrained_path: str | os.PathLike | None = None, *,
                  fold_bn: bool | None = None, tf_padding: bool | None = None,
                  with_classifier: bool = False, num_classes: int | None = None,
                  drop_path_rate: float = 0.0) -> nn.Module:
    """Build an image encoder: ``forward(x_b3hw ImageNet-normalised) -> [f_s2, f_s4, f_s8, f_s16, f_s32]``
    with channels ``.num_ch_enc``.

    ``name``: "resnet18", "mobilenet_v2", "efficientnet_v2_s" or an alias (ValueError otherwise).
    ``pretrained_path``: a ``.tflite`` MobileNetV2 (sets ``fold_bn`` and ``tf_padding``, input adapter
    from the file), or a state dict (``.safetensors``, ``.pt``, ``.pth``) with torchvision parameter
    names (head/classifier entries are ignored). Missing or unfitting files raise InputError.
    The keyword options only concern MobileNetV2 (``fold_bn``, ``with_classifier``, ``num_classes``),
    MobileNetV2/EfficientNetV2 (``tf_padding``) and EfficientNetV2 (``drop_path_rate``).
    """
    canon = canonical_encoder_name(name)
    path = None if pretrained_path is None else Path(pretrained_path)
    if path is not None and not path.is_file():
        raise InputError(path, "encoder weights file not found")
    is_tflite = path is not None and path.suffix.lower() == ".tflite"
    if is_tflite and canon != "mobilenet_v2":
        raise InputError(path, f"TFLite weights are supported for mobilenet_v2 only, not {canon}")
    if canon == "resnet18":
        model: nn.Module = ResNet18Encoder()
    elif canon == "mobilenet_v2":
        fb = is_tflite if fold_bn is None else fold_bn
        tp = is_tflite if tf_padding is None else tf_padding
        if is_tflite and not fb:
            raise ValueError("TFLite MobileNetV2 weights have BatchNorm folded in: fold_bn must be True")
        nc = num_classes if num_classes is not None else (1001 if is_tflite else 1000)
        model = MobileNetV2Encoder(fold_bn=fb, tf_padding=tp, with_classifier=with_classifier, num_classes=nc)
    else:
        model = EfficientNetV2SEncoder(drop_path_rate=drop_path_rate, tf_padding=bool(tf_padding))
    if is_tflite:
        load_mobilenet_v2_tflite(model, path)
    elif path is not None:
        _load_state_dict_file(model, path)
    return model

