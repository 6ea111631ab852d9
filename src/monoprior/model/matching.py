"""The matching encoder: 16-D features at 1/4 resolution for the plane sweep.

Two trunks, each followed by SimpleRecon's head (1x1 conv 128 - InstanceNorm - LReLU(0.2) - 3x3 conv
(replicate pad) to ``feat_dim`` - InstanceNorm):

* ``resnet18`` (SimpleRecon, the paper preset): anti-aliased ResNet-18 stem + layer1. SimpleRecon
  starts it from ImageNet ResNet-18; :meth:`MatchingEncoder.load_pretrained` takes a torchvision
  ``resnet18`` state dict (``conv1``, ``bn1``, ``layer1.*`` keep torchvision's names here).
* ``mobilenet_v2`` (the lite preset): MobileNetV2 1.0 blocks ``features.0``-``features.3`` (24
  channels at stride 4), the layout of the image encoder; :meth:`load_pretrained` dequantises them
  from the ImageNet TFLite file (``tf2_mobilenet_v2_1.0_224_ptq.tflite``), exactly as the image
  encoder does.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from torch import nn

from monoprior.io.errors import InputError

from .encoders import MobileNetV2Encoder, _load_state_dict_file, load_mobilenet_v2_tflite
from .layers import BlurPool2d, ResNetBasicBlock

MATCHING_TRUNKS = ("resnet18", "mobilenet_v2")


class _MobileNetStem(nn.Module):
    """MobileNetV2's input adapter and ``features.0``-``features.3`` (stride 4, 24 channels)."""

    def __init__(self, fold_bn: bool, tf_padding: bool):
        super().__init__()
        full = MobileNetV2Encoder(fold_bn=fold_bn, tf_padding=tf_padding)
        self.input_adapter = full.input_adapter
        self.features = nn.Sequential(*list(full.features)[:4])
        self.out_channels = 24
        self.fold_bn, self.tf_padding = fold_bn, tf_padding

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.features(self.input_adapter(x))


class MatchingEncoder(nn.Module):
    """``MatchingEncoder(feat_dim, stem_channels, trunk, fold_bn, tf_padding)``.

    Input: ImageNet-normalised images (N, 3, H, W). Output: (N, feat_dim, H/4, W/4).
    ``stem_channels`` (ResNet trunk only) is 64 for the ResNet-18 layout (paper). ``fold_bn`` /
    ``tf_padding`` (MobileNetV2 trunk only) lay it out for the TFLite weights.
    """

    def __init__(self, feat_dim: int = 16, stem_channels: int = 64, trunk: str = "resnet18",
                 fold_bn: bool = False, tf_padding: bool = False):
        super().__init__()
        if trunk not in MATCHING_TRUNKS:
            raise ValueError(f"unknown matching trunk {trunk!r}; choose from {', '.join(MATCHING_TRUNKS)}")
        self.trunk_name = trunk
        if trunk == "resnet18":
            # conv7x7/2 - BN - ReLU - maxpool(2, stride 1) + BlurPool/2 - layer1 (2 ResNet BasicBlocks);
            # top-level names as the first shipped weights and torchvision (conv1, bn1, layer1)
            c = stem_channels
            self.conv1 = nn.Conv2d(3, c, 7, stride=2, padding=3, bias=False)
            self.bn1 = nn.BatchNorm2d(c)
            self.maxpool = nn.MaxPool2d(2, stride=1)
            self.blur = BlurPool2d(c, stride=2)
            self.layer1 = nn.Sequential(ResNetBasicBlock(c), ResNetBasicBlock(c))
        else:
            self.mobilenet = _MobileNetStem(fold_bn, tf_padding)
            c = self.mobilenet.out_channels
        self.head = nn.Sequential(
            nn.Conv2d(c, 128, 1),
            nn.InstanceNorm2d(128),
            nn.LeakyReLU(0.2, inplace=True),
            nn.Conv2d(128, feat_dim, 3, padding=1, padding_mode="replicate"),
            nn.InstanceNorm2d(feat_dim),
        )
        self.feat_dim = feat_dim

    def trunk(self, x_n3hw: torch.Tensor) -> torch.Tensor:
        if self.trunk_name == "mobilenet_v2":
            return self.mobilenet(x_n3hw)
        x = torch.relu(self.bn1(self.conv1(x_n3hw)))
        # pad right/bottom by one so the stride-1 2x2 max pool keeps the size, then blur-subsample
        x = self.blur(self.maxpool(nn.functional.pad(x, (0, 1, 0, 1), mode="replicate")))
        return self.layer1(x)

    def forward(self, x_n3hw: torch.Tensor) -> torch.Tensor:
        return self.head(self.trunk(x_n3hw))

    def trunk_parameters(self) -> list[nn.Parameter]:
        """The parameters that :meth:`load_pretrained` initialises (everything but the head)."""
        head = {id(p) for p in self.head.parameters()}
        return [p for p in self.parameters() if id(p) not in head]

    def load_pretrained(self, path: str | os.PathLike) -> "MatchingEncoder":
        """Initialise the trunk from ImageNet weights: a torchvision ``resnet18`` state dict (``.pth``,
        ``.pt``, ``.safetensors``; only ``conv1``, ``bn1`` and ``layer1`` are used) for the ResNet
        trunk, the MobileNetV2 ``.tflite`` for the MobileNetV2 trunk. The head keeps its init.
        Raises :class:`InputError` for a missing or unfitting file."""
        path = Path(path)
        if not path.is_file():
            raise InputError(path, "matching-encoder weights file not found")
        if self.trunk_name == "mobilenet_v2":
            if path.suffix.lower() != ".tflite":
                raise InputError(path, "the MobileNetV2 matching trunk loads the ImageNet .tflite file")
            m = self.mobilenet
            full = MobileNetV2Encoder(fold_bn=m.fold_bn, tf_padding=m.tf_padding)
            load_mobilenet_v2_tflite(full, path)
            with torch.no_grad():
                m.input_adapter.load_state_dict(full.input_adapter.state_dict())
                m.features.load_state_dict(nn.Sequential(*list(full.features)[:4]).state_dict())
            return self
        if self.conv1.out_channels != 64:
            raise InputError(path, f"ResNet-18 weights need stem_channels=64, the model has {self.conv1.out_channels}")
        from .encoders import ResNet18Encoder

        full = ResNet18Encoder()
        _load_state_dict_file(full, path)
        sd = full.state_dict()
        own = {k: v for k, v in self.state_dict().items() if k.split(".")[0] in ("conv1", "bn1", "layer1")}
        missing = [k for k in own if k not in sd]
        if missing:
            raise InputError(path, f"ResNet-18 weights lack {missing[:3]} for the matching stem")
        with torch.no_grad():
            self.load_state_dict({k: sd[k] for k in own}, strict=False)
        return self
