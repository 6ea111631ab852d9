"""The training objective (docs/method.md §4.5, Eq. 15): ``L = L_d + l_g L_grad + l_mv L_mv + l_n L_n + l_vp L_vp``.

:func:`compute_losses` follows the batch/outputs contract of docs/interfaces.md. All terms are
computed in float32. The depth term compares every decoder scale, nearest-upsampled, with the GT
keyframe depth (``depth_b1hw``, NaN invalid) at the GT's own (input) resolution, as SimpleRecon. The
other terms work at the resolution of ``depth_pred_s0_b1hw`` (the final output, 1/2 of the input for
the SimpleRecon decoder) with GT downsampled where the output's pixel centres are
(:func:`~monoprior.losses.common.downsample_depth_aligned`) and ``K_b44`` scaled with
``geometry.scale_intrinsics`` (the same pixel-centre convention). The source GT depths stay at their
own resolution (``src_K_bs44`` scaled to it).

Returned keys: ``loss`` (the weighted total) and the unweighted terms ``depth``, ``grad``,
``normal`` (MPF Sobel, Eq. 10), ``sr_normal`` (SimpleRecon's NormalGenerator loss), ``mv``, ``vp``.
A term whose weight is 0 (or ``vp`` with ``virtual_plane=False``) is neither computed nor returned
unless ``compute_all`` is set; then it is returned for logging but not added to ``loss``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Mapping

import torch

from ..geometry import scale_intrinsics
from .common import depth_valid_mask, downsample_depth_aligned
from .depth import DEPTH_LOSS_FORMS, multiscale_depth_loss, multiscale_gradient_loss
from .multiview import MV_SAMPLE_AT, multiview_depth_loss
from .normals import sobel_normal_loss, sr_normal_loss
from .virtual_plane import virtual_plane_loss


@dataclass
class LossConfig:
    """Every weight and switch of the objective. Defaults: the MPF paper's objective (docs/method.md §4.5):
    SimpleRecon's depth, gradient and multi-view terms with SimpleRecon's weights, MPF's Sobel normal
    loss in place of SimpleRecon's normal loss (weight 1; not both, to avoid double counting), and the
    virtual-plane loss with the chosen weight 0.5 (the paper's value is lost)."""

    # depth term: "log_l1" (SimpleRecon's code) or "inv_l1" (the MPF text, docs/method.md §4.1)
    depth_loss: str = "log_l1"
    depth_num_scales: int = 4  # SimpleRecon's ms_loss over s0..s3 (/2^i); 1 = s0 only (MPF's text)
    depth_weight: float = 1.0
    inv_min_depth: float = 0.1
    # gradient term (SimpleRecon MSGradientLoss)
    grad_weight: float = 1.0
    grad_num_scales: int = 4
    # MPF Sobel normal loss (Eq. 8-10)
    normal_weight: float = 1.0
    normal_exact: bool = False  # exact normal instead of the small-angle form
    # SimpleRecon's normals loss (NormalGenerator); off by default in the MPF objective
    sr_normal_weight: float = 0.0
    sr_normal_blur: bool = True
    # multi-view depth term (SimpleRecon MVDepthLoss): the source GT sampled where the keyframe's GT
    # point projects ("gt", SimpleRecon) or where the predicted point does ("prediction", our variant)
    mv_weight: float = 0.2
    mv_occlusion_ratio: float = 1.05
    mv_sample_mode: str = "nearest"
    mv_sample_at: str = "gt"
    # virtual-plane term (Eq. 11-14)
    virtual_plane: bool = True
    vp_weight: float = 0.5
    vp_sample_ratio: float = 0.15
    vp_cos_threshold: float = 0.867
    vp_distance_threshold: float = 0.005
    vp_proximity: str = "vnl"  # or "euclidean"
    vp_trim: bool = False  # drop the lowest 25% per-triplet losses (VNL's select=True)
    vp_trim_fraction: float = 0.25
    vp_seed: int | None = None  # fixed triplets (e.g. validation); None: the global RNG / a given generator
    # GT validity (SimpleRecon: 1e-3 < d < 10 m)
    min_depth: float = 1e-3
    max_depth: float = 10.0
    compute_all: bool = False

    def __post_init__(self):
        if self.depth_loss not in DEPTH_LOSS_FORMS:
            raise ValueError(f"depth_loss must be one of {DEPTH_LOSS_FORMS}, got {self.depth_loss!r}")
        if self.mv_sample_mode not in ("nearest", "bilinear"):
            raise ValueError(f"mv_sample_mode must be 'nearest' or 'bilinear', got {self.mv_sample_mode!r}")
        if self.mv_sample_at not in MV_SAMPLE_AT:
            raise ValueError(f"mv_sample_at must be one of {MV_SAMPLE_AT}, got {self.mv_sample_at!r}")
        if self.vp_proximity not in ("vnl", "euclidean"):
            raise ValueError(f"vp_proximity must be 'vnl' or 'euclidean', got {self.vp_proximity!r}")
        if self.depth_num_scales < 1 or self.grad_num_scales < 1:
            raise ValueError("depth_num_scales and grad_num_scales must be >= 1")
        if not 0.0 <= self.vp_trim_fraction < 1.0:
            raise ValueError("vp_trim_fraction must be in [0, 1)")

    @classmethod
    def simplerecon(cls, **kw) -> "LossConfig":
        """SimpleRecon's objective (the Table 6 base row and the campaign's shared stage): ms log-L1 +
        grad + SimpleRecon's normals loss + 0.2 SimpleRecon multi-view loss, no MPF Sobel normal loss,
        no virtual-plane loss."""
        base = cls(normal_weight=0.0, sr_normal_weight=1.0, virtual_plane=False)
        return replace(base, **kw)


def _input_hw(batch: Mapping[str, torch.Tensor]) -> tuple[int, int]:
    ref = batch["image_b3hw"] if "image_b3hw" in batch else batch["depth_b1hw"]
    return int(ref.shape[-2]), int(ref.shape[-1])


def compute_losses(outputs: Mapping[str, torch.Tensor], batch: Mapping[str, torch.Tensor],
                   cfg: LossConfig | None = None, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    """All loss terms and their weighted total (key ``loss``); see the module docstring."""
    cfg = cfg or LossConfig()
    pred0 = outputs["depth_pred_s0_b1hw"]
    with torch.autocast(device_type=pred0.device.type, enabled=False):
        return _compute(outputs, batch, cfg, generator)


def _compute(outputs, batch, cfg: LossConfig, generator) -> dict[str, torch.Tensor]:
    pred0 = outputs["depth_pred_s0_b1hw"].float()
    h, w = pred0.shape[-2:]
    in_h, in_w = _input_hw(batch)
    gt_full = batch["depth_b1hw"].float()
    valid_full = depth_valid_mask(gt_full, cfg.min_depth, cfg.max_depth)
    gt = downsample_depth_aligned(gt_full, (h, w), cfg.min_depth, cfg.max_depth)
    valid = depth_valid_mask(gt, cfg.min_depth, cfg.max_depth)
    K0 = scale_intrinsics(batch["K_b44"].float(), w / in_w, h / in_h)
    out: dict[str, torch.Tensor] = {}
    total = pred0.new_zeros(())

    def want(weight: float, enabled: bool = True) -> bool:
        return enabled and (weight != 0.0 or cfg.compute_all)

    def add(name: str, value: torch.Tensor, weight: float, enabled: bool = True):
        nonlocal total
        out[name] = value
        if enabled and weight != 0.0:
            total = total + weight * value

    if want(cfg.depth_weight):
        preds = []
        for i in range(cfg.depth_num_scales):
            key = f"depth_pred_s{i}_b1hw"
            if key not in outputs:
                break
            preds.append(outputs[key].float())
        add("depth", multiscale_depth_loss(preds, gt_full, valid_full, cfg.depth_loss), cfg.depth_weight)
    if want(cfg.grad_weight):
        add("grad", multiscale_gradient_loss(pred0, gt, valid, cfg.grad_num_scales), cfg.grad_weight)
    if want(cfg.normal_weight):
        add("normal", sobel_normal_loss(pred0, gt, valid, K0, exact=cfg.normal_exact), cfg.normal_weight)
    if want(cfg.sr_normal_weight):
        add("sr_normal", sr_normal_loss(pred0, gt, valid, K0, blur=cfg.sr_normal_blur), cfg.sr_normal_weight)
    if want(cfg.mv_weight):
        missing = [k for k in ("src_depth_bs1hw", "src_cam_T_world_bs44", "src_K_bs44", "world_T_cam_b44")
                   if k not in batch]
        if missing:
            raise ValueError(f"the multi-view loss needs batch keys {missing}; set mv_weight=0 to train without it")
        src_depth = batch["src_depth_bs1hw"].float()
        sh, sw = src_depth.shape[-2:]
        src_K = scale_intrinsics(batch["src_K_bs44"].float(), sw / in_w, sh / in_h)
        b, s = src_depth.shape[:2]
        mv = multiview_depth_loss(pred0, gt, valid, K0, batch["world_T_cam_b44"].float(),
                                  batch["src_cam_T_world_bs44"].float(), src_depth.reshape(b, s, 1, sh, sw),
                                  src_K, cfg.mv_occlusion_ratio, cfg.mv_sample_mode, cfg.mv_sample_at)
        add("mv", mv, cfg.mv_weight)
    if want(cfg.vp_weight, cfg.virtual_plane or cfg.compute_all):
        gen = generator
        if gen is None and cfg.vp_seed is not None:
            gen = torch.Generator(device=pred0.device).manual_seed(cfg.vp_seed)
        vp = virtual_plane_loss(pred0, gt, valid, K0, cfg.vp_sample_ratio, cfg.vp_cos_threshold,
                                cfg.vp_distance_threshold, cfg.vp_proximity, cfg.vp_trim, cfg.vp_trim_fraction, gen)
        add("vp", vp, cfg.vp_weight, cfg.virtual_plane)
    out["loss"] = total
    return out
