"""``learned``: a small monocular depth-and-normal network of our own, trainable by the project.

Architecture (:class:`LearnedDepthNormalNet`, 1.5 M parameters with the default config):

* encoder: MobileNetV2-style inverted-residual stages at 1/2 .. 1/32 (BatchNorm, ReLU6);
* decoder: U-Net, nearest x2 upsampling + skip concatenation + two 3x3 conv-BN-ReLU per scale,
  down to 1/2 resolution; the heads' outputs are upsampled bilinearly to the input size;
* heads (1/2 res): log-sigmoid-bounded metric depth
  ``d = d_min (d_max / d_min) ** sigmoid(x)`` in [``min_depth``, ``max_depth``] (0.1-10 m default),
  a depth-confidence logit ``c`` (Laplace scale on log depth ``b = exp(-c)``), unit normals
  (turned to face the camera, the project convention) and a normal concentration
  ``kappa = elu(x) + 1 + 0.01`` (Metric3D's / Bae et al.'s parameterisation).

:class:`PriorOutput` confidence channels: ``tanh(c)`` and ``log kappa``, as for Metric3D.

Training (done by the training stage): call ``prior.net(image_b3hw, K_b44)`` (keeps gradients) and
:func:`learned_prior_loss` (``LearnedDepthNormalNet.loss``) with GT depth (NaN invalid); save with
:meth:`LearnedPrior.save` / :func:`save_learned_weights` (safetensors + config in its metadata) and
load with ``get_prior("learned", weights=path)``. With ``weights=None`` the network is randomly
initialised (seeded) and a warning is issued: its output is then meaningless.
"""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from dataclasses import dataclass, field

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..geometry import face_camera, invert_intrinsics, normals_from_depth, unit_vectors, valid_sobel_mask
from ..io.atomic import atomic_path
from ..io.errors import InputError
from .base import MonoPrior, PriorOutput, file_digest, require_weights

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class LearnedPriorConfig:
    # (expansion t, out channels c, repeats n, first stride s) per stage, MobileNetV2 notation
    stages: list[tuple[int, int, int, int]] = field(default_factory=lambda: [
        (1, 16, 1, 1), (6, 24, 2, 2), (6, 32, 3, 2), (6, 64, 3, 2), (6, 96, 2, 1), (6, 160, 2, 2)])
    stem_channels: int = 32
    decoder_channels: list[int] = field(default_factory=lambda: [128, 64, 48, 32])  # 1/16, 1/8, 1/4, 1/2
    min_depth: float = 0.1
    max_depth: float = 10.0

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self))

    @staticmethod
    def from_json(text: str) -> "LearnedPriorConfig":
        d = json.loads(text)
        d["stages"] = [tuple(s) for s in d["stages"]]
        return LearnedPriorConfig(**d)


def _cbr(cin: int, cout: int, k: int = 3, stride: int = 1, groups: int = 1, act: bool = True) -> nn.Sequential:
    layers = [nn.Conv2d(cin, cout, k, stride, k // 2, groups=groups, bias=False), nn.BatchNorm2d(cout)]
    if act:
        layers.append(nn.ReLU6(inplace=True))
    return nn.Sequential(*layers)


class _InvertedResidual(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int, expand: int):
        super().__init__()
        hidden = cin * expand
        layers = [] if expand == 1 else [_cbr(cin, hidden, 1)]
        layers += [_cbr(hidden, hidden, 3, stride, groups=hidden), _cbr(hidden, cout, 1, act=False)]
        self.block = nn.Sequential(*layers)
        self.residual = stride == 1 and cin == cout

    def forward(self, x):
        y = self.block(x)
        return x + y if self.residual else y


class LearnedDepthNormalNet(nn.Module):
    """Encoder-decoder predicting metric depth, depth confidence, normals and kappa."""

    def __init__(self, cfg: LearnedPriorConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or LearnedPriorConfig()
        if not 0 < cfg.min_depth < cfg.max_depth:
            raise ValueError("need 0 < min_depth < max_depth")
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.stem = _cbr(3, cfg.stem_channels, 3, 2)
        stages, cin, skips = [], cfg.stem_channels, []
        for t, c, n, s in cfg.stages:
            blocks = [_InvertedResidual(cin if i == 0 else c, c, s if i == 0 else 1, t) for i in range(n)]
            stages.append(nn.Sequential(*blocks))
            cin = c
        self.stages = nn.ModuleList(stages)
        # channels at strides 2, 4, 8, 16, 32 (the last stage of each stride)
        strides, ch, st = [], [], 2
        for t, c, n, s in cfg.stages:
            st *= s
            strides.append(st)
            ch.append(c)
        self._stage_stride = strides
        by_stride = {s: c for s, c in zip(strides, ch)}
        by_stride[2] = by_stride.get(2, cfg.stem_channels)
        if sorted(by_stride) != [2, 4, 8, 16, 32]:
            raise ValueError(f"stages must reach strides 2..32, got {sorted(by_stride)}")
        dec, cprev = [], by_stride[32]
        for s, cd in zip((16, 8, 4, 2), cfg.decoder_channels):
            dec.append(nn.Sequential(_cbr(cprev + by_stride[s], cd), _cbr(cd, cd)))
            cprev = cd
        self.decoder = nn.ModuleList(dec)
        self.head = nn.Conv2d(cprev, 1 + 1 + 3 + 1, 3, 1, 1)
        nn.init.zeros_(self.head.bias)
        with torch.no_grad():
            self.head.bias[4] = -1.0  # normals start pointing at the camera (n_z < 0)

    @property
    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def forward(self, image_b3hw: torch.Tensor, K_b44: torch.Tensor) -> dict[str, torch.Tensor]:
        """Differentiable forward pass. Returns ``depth_b1hw`` (metres), ``log_depth_b1hw``,
        ``depth_confidence_b1hw`` (logit c), ``normals_b3hw`` (unit, facing the camera),
        ``kappa_b1hw`` (> 0.01: elu >= -1), all at the input resolution."""
        b, _, h, w = image_b3hw.shape
        ph, pw = (-h) % 32, (-w) % 32
        x = (image_b3hw - self.mean) / self.std
        if ph or pw:
            x = F.pad(x, (0, pw, 0, ph), mode="replicate")
        feats = {}
        y = self.stem(x)
        feats[2] = y
        for s, stage in zip(self._stage_stride, self.stages):
            y = stage(y)
            feats[s] = y
        y = feats[32]
        for s, block in zip((16, 8, 4, 2), self.decoder):
            y = F.interpolate(y, size=feats[s].shape[-2:], mode="nearest")
            y = block(torch.cat([y, feats[s]], 1))
        out = self.head(y)
        out = F.interpolate(out, size=x.shape[-2:], mode="bilinear", align_corners=False)[..., :h, :w]
        lo, hi = math.log(self.cfg.min_depth), math.log(self.cfg.max_depth)
        log_depth = lo + (hi - lo) * torch.sigmoid(out[:, 0:1])
        n = out[:, 2:5]
        n = unit_vectors(n)
        n = face_camera(n, invert_intrinsics(K_b44))
        return {
            "log_depth_b1hw": log_depth,
            "depth_b1hw": torch.exp(log_depth),
            "depth_confidence_b1hw": out[:, 1:2],
            "normals_b3hw": n,
            "kappa_b1hw": F.elu(out[:, 5:6]) + 1.0 + 0.01,
        }

    @staticmethod
    def loss(outputs, depth_gt_b1hw, K_b44, **kwargs) -> dict[str, torch.Tensor]:
        """See :func:`learned_prior_loss`."""
        return learned_prior_loss(outputs, depth_gt_b1hw, K_b44, **kwargs)


def learned_prior_loss(outputs: dict[str, torch.Tensor], depth_gt_b1hw: torch.Tensor, K_b44: torch.Tensor,
                       normals_gt_b3hw: torch.Tensor | None = None, w_depth: float = 1.0, w_normal: float = 1.0,
                       uncertainty: bool = True) -> dict[str, torch.Tensor]:
    """Training loss for :class:`LearnedDepthNormalNet` (GT at the prediction's resolution).

    * depth: L1 on log depth over valid GT (finite and > 0); with ``uncertainty`` the Laplace negative
      log-likelihood ``|e| exp(c) - c`` with the predicted confidence logit ``c``;
    * normals (GT from ``normals_gt_b3hw`` or from the GT depth via Sobel, where its 3x3 support is
      valid): ``1 - cos``; with ``uncertainty`` the von Mises-Fisher NLL
      ``-log k + log(1 - exp(-2k)) + k (1 - cos)`` (constant ``log 2 pi`` dropped).

    Returns a dict with ``loss`` (weighted sum) and its terms.
    """
    valid = torch.isfinite(depth_gt_b1hw) & (depth_gt_b1hw > 0)
    gt = torch.where(valid, depth_gt_b1hw, torch.ones_like(depth_gt_b1hw))
    err = (outputs["log_depth_b1hw"] - torch.log(gt)).abs()
    if uncertainty:
        c = outputs["depth_confidence_b1hw"].clamp(-10, 10)
        depth_term = err * torch.exp(c) - c
    else:
        depth_term = err
    nvalid = valid.sum().clamp(min=1)
    l_depth = (depth_term * valid).sum() / nvalid
    if normals_gt_b3hw is None:
        normals_gt_b3hw = normals_from_depth(gt, K_b44)
        nmask = valid_sobel_mask(valid)
    else:
        nmask = valid & torch.isfinite(normals_gt_b3hw).all(1, keepdim=True)
        normals_gt_b3hw = torch.nan_to_num(normals_gt_b3hw)
    cos = (outputs["normals_b3hw"] * normals_gt_b3hw).sum(1, keepdim=True).clamp(-1.0, 1.0)
    if uncertainty:
        k = outputs["kappa_b1hw"]
        normal_term = -torch.log(k) + torch.log1p(-torch.exp(-2.0 * k)) + k * (1.0 - cos)
    else:
        normal_term = 1.0 - cos
    l_normal = (normal_term * nmask).sum() / nmask.sum().clamp(min=1)
    with torch.no_grad():
        absrel = (((outputs["depth_b1hw"] - gt).abs() / gt) * valid).sum() / nvalid
    return {"loss": w_depth * l_depth + w_normal * l_normal, "depth_loss": l_depth, "normal_loss": l_normal,
            "absrel": absrel}


def save_learned_weights(net: LearnedDepthNormalNet, path) -> None:
    """Write the network's weights (safetensors) with its config in the metadata, atomically."""
    from safetensors.torch import save_file

    state = {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    with atomic_path(path) as tmp:
        save_file(state, str(tmp), metadata={"format": "pt", "monoprior_prior": "learned",
                                              "config": net.cfg.to_json()})


def load_learned_weights(path, device="cpu") -> LearnedDepthNormalNet:
    from safetensors import safe_open
    from safetensors.torch import load_file

    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
        state = load_file(str(path), device="cpu")
    except Exception as e:
        raise InputError(path, f"cannot read safetensors weights ({type(e).__name__}: {e})") from None
    if meta.get("monoprior_prior") != "learned" or "config" not in meta:
        raise InputError(path, "not a 'learned' prior checkpoint (its metadata has no learned-prior config)")
    try:
        net = LearnedDepthNormalNet(LearnedPriorConfig.from_json(meta["config"]))
    except Exception as e:
        raise InputError(path, f"bad learned-prior config in metadata ({e})") from None
    res = net.load_state_dict(state, strict=False)
    if res.missing_keys or res.unexpected_keys:
        raise InputError(path, f"weights do not match the network: {len(res.missing_keys)} missing "
                               f"(e.g. {res.missing_keys[:3]}), {len(res.unexpected_keys)} unexpected "
                               f"(e.g. {res.unexpected_keys[:3]})")
    return net.to(device)


class LearnedPrior(MonoPrior):
    name = "learned"
    needs_weights = False

    def __init__(self, weights=None, device="cpu", config: LearnedPriorConfig | None = None, seed: int = 0):
        super().__init__(device)
        if weights is None:
            warnings.warn("prior 'learned' has no weights: using a randomly initialised network "
                          "(its depth and normals are meaningless until it is trained)", stacklevel=2)
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(seed)
                self.net = LearnedDepthNormalNet(config)
            self.weights_id = f"random{seed}"
        else:
            path = require_weights(self.name, weights)
            self.net = load_learned_weights(path)
            self.weights_id = file_digest(path)
        self.net.to(self.device).eval()

    def modules(self):
        return [self.net]

    def save(self, path) -> None:
        save_learned_weights(self.net, path)

    def _predict(self, image_b3hw, K_b44):
        was_training = self.net.training
        self.net.eval()
        try:
            o = self.net(image_b3hw, K_b44)
        finally:
            self.net.train(was_training)
        conf = torch.cat([torch.tanh(o["depth_confidence_b1hw"]), torch.log(o["kappa_b1hw"])], 1)
        return PriorOutput(o["depth_b1hw"], o["normals_b3hw"], conf)
