"""The MPF network: SimpleRecon backbone + pixel-wise prior fusion (F) + multi-scale fusion volumes (M).

Batch and output keys follow docs/interfaces.md. Optional batch keys for an online pipeline:
``matching_feats_bchw`` (keyframe) and ``src_matching_feats_bschw`` (sources), as returned by
:meth:`MPFModel.compute_matching_features`; when present the matching encoder is not run for them.
``hint_depth_b1hw`` / ``hint_confidence_b1hw`` (a model with ``sweep_hints``: the plane sweep's
matches, :mod:`.hints`; absent = no hint). ``image_feats`` (the keyframe's image-encoder features, as returned by
:meth:`MPFModel.compute_image_features`): when present the image encoder is not run (test-time
adaptation caches the frozen encoders' outputs, training/adapt.py).
"""

from __future__ import annotations

import math
import time
from contextlib import contextmanager
from pathlib import Path

import torch
from torch import nn
from torch.nn import functional as F

from monoprior.geometry import invert_intrinsics, invert_pose, log_depth_planes, relative_pose, resize_intrinsics

from .anchor import PriorAnchor
from .config import ModelConfig
from .cost_volume import CostVolumeGeometry, FeatureVolume
from .decoder import CVEncoder, DepthDecoderPP
from .encoders import IMAGENET_MEAN, IMAGENET_STD, build_encoder
from .fusion import MultiScaleFusion, PriorFusion, resize_prior_to_grid
from .hints import HintEncoder
from .matching import MatchingEncoder

PRIOR_KEYS = ("prior_depth_b1hw", "prior_normals_b3hw", "prior_confidence_b2hw")


@contextmanager
def _section(name: str, timings: dict | None, device: torch.device):
    """A named section: a ``torch.profiler.record_function`` range (visible in profiler traces) and,
    when ``timings`` is a dict, its wall time added to ``timings[name]`` (the device synchronised)."""
    with torch.profiler.record_function(name):
        if timings is None:
            yield
            return
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        t0 = time.perf_counter()
        yield
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        timings[name] = timings.get(name, 0.0) + time.perf_counter() - t0


class MPFModel(nn.Module):
    """``MPFModel(cfg)``; ``forward(batch) -> outputs`` (see module docstring and docs/interfaces.md).

    ``image_encoder_weights``: optional path of pretrained image-encoder weights (torchvision-style
    state dict, or the MobileNetV2 .tflite, which needs ``image_encoder_fold_bn`` and
    ``image_encoder_tf_padding`` set in the config). ``matching_encoder_weights``: ImageNet weights
    of the matching trunk (:meth:`MatchingEncoder.load_pretrained`: a torchvision ResNet-18 state dict
    or the MobileNetV2 .tflite); when omitted and both encoders are MobileNetV2 with a .tflite image
    encoder file, that file initialises both. They only initialise; they are not part of the config.
    """

    def __init__(self, cfg: ModelConfig, image_encoder_weights: str | Path | None = None,
                 matching_encoder_weights: str | Path | None = None):
        super().__init__()
        self.cfg = cfg
        if image_encoder_weights is not None and str(image_encoder_weights).lower().endswith(".tflite"):
            if not (cfg.image_encoder_fold_bn and cfg.image_encoder_tf_padding):
                raise ValueError("TFLite encoder weights need image_encoder_fold_bn=True and image_encoder_tf_padding=True in the ModelConfig")
        kw = {}
        if "mobilenet" in cfg.image_encoder.lower():
            kw = dict(fold_bn=cfg.image_encoder_fold_bn, tf_padding=cfg.image_encoder_tf_padding)
        elif "efficientnet" in cfg.image_encoder.lower():
            kw = dict(tf_padding=cfg.image_encoder_tf_padding)
        self.encoder = build_encoder(cfg.image_encoder, image_encoder_weights, **kw)
        enc_ch = list(self.encoder.num_ch_enc)
        self.matching_encoder = MatchingEncoder(cfg.matching_feat_dim, cfg.matching_stem_channels, cfg.matching_encoder,
                                                fold_bn=cfg.image_encoder_fold_bn, tf_padding=cfg.image_encoder_tf_padding)
        if matching_encoder_weights is None and cfg.matching_encoder == "mobilenet_v2" and image_encoder_weights is not None \
                and str(image_encoder_weights).lower().endswith(".tflite"):
            matching_encoder_weights = image_encoder_weights
        if matching_encoder_weights is not None:
            self.matching_encoder.load_pretrained(matching_encoder_weights)
        self.cost_volume = FeatureVolume(
            cfg.num_sources, cfg.matching_feat_dim, cfg.matching_mlp_channels, cfg.cost_volume_path, cfg.cost_volume_memory_mb
        )
        D = cfg.num_depth_planes
        self.prior_fusion = (
            PriorFusion(cfg.fusion_mlp_channels, cfg.confidencer_channels, cfg.fusion_residual, cfg.prior_discrepancy,
                        cfg.confidencer_validity, cfg.fusion_decisiveness)
            if cfg.prior_fusion
            else None
        )
        self.multiscale_fusion = (
            MultiScaleFusion(D, cfg.matching_feat_dim, tuple(enc_ch[1:4]), cfg.multiscale_residual) if cfg.multiscale_fusion else None
        )
        self.hint_encoder = HintEncoder(D, cfg.hint_channels) if cfg.sweep_hints else None
        self.prior_anchor = PriorAnchor(cfg.prior_anchor_spread, cfg.prior_anchor_sharpness) if cfg.prior_anchor else None
        self.cv_encoder = CVEncoder(D, tuple(enc_ch[1:5]), cfg.cv_encoder_channels)
        self.depth_decoder = DepthDecoderPP((enc_ch[0], *cfg.cv_encoder_channels), cfg.decoder_channels)
        self.register_buffer("depth_planes_d", log_depth_planes(cfg.min_depth, cfg.max_depth, D), persistent=False)
        self.register_buffer("img_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("img_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    # ------------------------------------------------------------------------------------------
    def normalise(self, images_n3hw: torch.Tensor) -> torch.Tensor:
        """RGB in [0, 1] -> ImageNet-normalised."""
        return (images_n3hw - self.img_mean.to(images_n3hw.dtype)) / self.img_std.to(images_n3hw.dtype)

    def compute_matching_features(self, images_n3hw: torch.Tensor) -> torch.Tensor:
        """Matching features (N, C, H/4, W/4) of RGB images in [0, 1]; cache these per frame online."""
        self._check_size(images_n3hw, "images")
        return self.matching_encoder(self.normalise(images_n3hw))

    def compute_image_features(self, image_b3hw: torch.Tensor) -> list[torch.Tensor]:
        """The image encoder's five feature maps (1/2 ... 1/32) of RGB images in [0, 1]."""
        self._check_size(image_b3hw, "images")
        return list(self.encoder(self.normalise(image_b3hw)))

    def set_input_size(self, width: int, height: int) -> "MPFModel":
        """Run at ``width x height`` (positive multiples of 32) instead of the size it was built or trained
        at: every layer is convolutional or per pixel, so the weights do not depend on it; only the
        config's size (what inputs are checked against) changes. Returns the model."""
        import dataclasses

        self.cfg = dataclasses.replace(self.cfg, image_width=int(width), image_height=int(height))
        return self

    def _check_size(self, img, name):
        h, w = img.shape[-2:]
        if (w, h) != (self.cfg.image_width, self.cfg.image_height):
            raise ValueError(f"{name} are {w}x{h}, but the model config expects {self.cfg.image_width}x{self.cfg.image_height}")

    def plane_sweep_geometry(self, batch: dict) -> tuple[CostVolumeGeometry, torch.Tensor]:
        """The plane sweep's geometry at 1/4 of the input (fp32, outside autocast) and the depth planes
        ``(B, D)`` of a batch (docs/interfaces.md keys)."""
        cfg = self.cfg
        b, _, H, W = batch["image_b3hw"].shape
        s = cfg.num_sources
        h4, w4 = H // 4, W // 4
        with torch.autocast(device_type=batch["image_b3hw"].device.type, enabled=False):
            if "src_cam_T_world_bs44" in batch:
                src_cam_T_world = batch["src_cam_T_world_bs44"].float()
            else:
                src_cam_T_world = invert_pose(batch["src_world_T_cam_bs44"].float())
            src_T_ref = relative_pose(src_cam_T_world, batch["world_T_cam_b44"].float()[:, None])
            if src_T_ref.shape[1] != s:
                raise ValueError(f"batch has {src_T_ref.shape[1]} source views, the model config expects {s}")
            K4 = resize_intrinsics(batch["K_b44"].float(), (W, H), (w4, h4))
            srcK4 = resize_intrinsics(batch["src_K_bs44"].float(), (W, H), (w4, h4))
            geo = CostVolumeGeometry(src_T_ref, invert_intrinsics(K4), srcK4, h4, w4)
        return geo, self.depth_planes_d[None].expand(b, -1)

    # ------------------------------------------------------------------------------------------
    # test-time flip average (``--flip``): in eval mode, each depth output is the mean in log depth of this
    # tuple's and of its mirror image's (:func:`.flip.flip_average`); a run option, never stored with weights
    flip_average: bool = False

    def forward(self, batch: dict, timings: dict | None = None) -> dict:
        """``timings`` (optional dict) receives seconds per section: matching_features, cost_volume,
        prior_fusion, multiscale_fusion, image_encoder, cv_encoder_decoder, prior_anchor (and ``flip``, the mirrored
        pass, with :attr:`flip_average`). (The flip augmentation is the data's: model.flip.flip_batch
        mirrors the whole tuple.)"""
        if self.flip_average and not self.training:
            from .flip import flip_average

            return flip_average(self._forward, batch, timings)
        return self._forward(batch, timings)

    def _forward(self, batch: dict, timings: dict | None = None) -> dict:
        cfg = self.cfg
        image = batch["image_b3hw"]
        self._check_size(image, "image_b3hw")
        b, _, H, W = image.shape
        s = cfg.num_sources
        h4, w4 = H // 4, W // 4
        dev = image.device
        if cfg.prior_fusion:
            missing = [k for k in PRIOR_KEYS if k not in batch]
            if missing:
                raise KeyError(f"prior fusion is on but the batch lacks {', '.join(missing)} (use prior 'none' only with the base ablation)")

        geo, depths_bd = self.plane_sweep_geometry(batch)

        with _section("matching_features", timings, dev):
            ref_match = batch.get("matching_feats_bchw")
            if ref_match is None:
                ref_match = self.compute_matching_features(image)
            src_match = batch.get("src_matching_feats_bschw")
            if src_match is None:
                src_imgs = batch["src_images_bs3hw"]
                src_match = self.compute_matching_features(src_imgs.flatten(0, 1)).unflatten(0, (b, s))

        with _section("cost_volume", timings, dev):
            cost_volume = self.cost_volume(ref_match, src_match, depths_bd, geo)  # (B, D, h4, w4)

        out = {}
        fused = cost_volume
        if self.prior_fusion is not None:
            with _section("prior_fusion", timings, dev):
                pd, pn, pc = resize_prior_to_grid(
                    batch["prior_depth_b1hw"], batch["prior_normals_b3hw"], batch["prior_confidence_b2hw"], h4, w4
                )
                rgb4 = F.interpolate(image, size=(h4, w4), mode="area")
                fused, conf = self.prior_fusion(cost_volume, depths_bd, pd, pn, pc, rgb4, geo.unit_rays_b3hw)
                out["confidence_b1hw"] = conf

        with _section("image_encoder", timings, dev):
            enc = batch.get("image_feats")
            if enc is None:
                enc = self.encoder(self.normalise(image))

        volume = fused
        if self.hint_encoder is not None and batch.get("hint_depth_b1hw") is not None:
            with _section("hints", timings, dev):
                conf = batch.get("hint_confidence_b1hw")
                hint = batch["hint_depth_b1hw"]
                volume = self.hint_encoder(volume, depths_bd, hint, conf if conf is not None else (hint > 0).to(hint.dtype))
        if self.multiscale_fusion is not None:
            with _section("multiscale_fusion", timings, dev):
                volume = self.multiscale_fusion(volume, ref_match, enc[1:4])

        with _section("cv_encoder_decoder", timings, dev):
            cv_feats = self.cv_encoder(volume, enc[1:5])
            log_depths = self.depth_decoder([enc[0], *cv_feats])

        lo, hi = math.log(cfg.min_depth), math.log(cfg.max_depth)
        if cfg.depth_output == "sigmoid":
            log_depths = [lo + (hi - lo) * torch.sigmoid(ld) for ld in log_depths]
        if self.prior_anchor is not None:
            with _section("prior_anchor", timings, dev):
                log_depths, anchored = self.prior_anchor(cost_volume, out["confidence_b1hw"], torch.isfinite(pd) & (pd > 0),
                                                         batch["prior_depth_b1hw"], log_depths, (cfg.min_depth, cfg.max_depth))
                out.update(anchored)
        for i, ld in enumerate(log_depths):
            out[f"log_depth_pred_s{i}_b1hw"] = ld
            out[f"depth_pred_s{i}_b1hw"] = torch.exp(ld)
        out["cost_volume_bdhw"] = cost_volume
        out["fused_cost_volume_bdhw"] = fused
        out["fusion_volume_bdhw"] = volume  # what the CV encoder receives (after F, the hints and M)
        out["depth_planes_bdhw"] = depths_bd[:, :, None, None].expand(b, -1, h4, w4)
        return out
