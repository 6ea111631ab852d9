"""The hybrid estimator: the plane sweep's matches where the views decide depth, the network's depth
rescaled to those matches everywhere else (``monoprior run --model hybrid``).

Neither estimator is good everywhere: the training-free plane sweep (:mod:`.geometric`) has its metric
scale from the poses and is exact where it matches, but has holes on textureless surfaces and small
baselines; the network fills every pixel with structure but takes its metric scale from appearance
learned on a few rooms. :class:`HybridDepthModel` runs both on the same tuple and gives the network's
depth to the plane sweep as the "prior" that fills its holes (:meth:`GeometricDepthModel.fill_holes`):
kept matches stay as they are; the network's depth fills the rest, multiplied per pixel by the local
geometric mean of the kept matches' sweep / network ratios (``prior_scale="local"``: a box of
``prior_scale_window`` pixels, shrunk towards the frame's median ratio). So the output's scale comes
from the geometry of the poses wherever some pixel of the frame matched, and its structure from the
network where nothing matched. With no kept match in a frame (scale factor 1) the output is the
network's depth.

Outputs: the sweep's depth keys (``depth_pred_s{i}_b1hw``, ``log_depth_pred_s{i}_b1hw``), its
``match_mask_b1hw`` and ``confidence_b1hw``, ``prior_scale_b`` (the frame's sweep / network median
ratio), ``network_depth_s0_b1hw`` (the network's own depth), and the network's cost volumes (for the
cost-volume metrics). Matching features for the online cache are the network's; the sweep computes
its own grey-level features from the images in the batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .geometric import GeometricConfig, GeometricDepthModel, depth_pyramid
from .mpf import MPFModel, _section

NETWORK_FEATURE_KEYS = ("matching_feats_bchw", "src_matching_feats_bschw")
HYBRID_MODES = ("fill", "local", "frame", "blend")


@dataclass(frozen=True)
class HybridConfig:
    """How the two depths combine. ``mode``: ``"fill"`` the kept matches, the network's depth scaled
    locally to them in the holes; ``"local"`` the network's depth scaled locally to the kept matches
    everywhere; ``"frame"`` the network's depth times the frame's median sweep / network ratio;
    ``"blend"`` as ``fill``, but on kept matches the log-depths mix with the match's confidence as its
    weight. The local scale is the sweep's (``GeometricConfig.prior_scale*``)."""

    mode: str = "fill"

    def __post_init__(self):
        if self.mode not in HYBRID_MODES:
            raise ValueError(f"hybrid mode must be one of {', '.join(HYBRID_MODES)}, got {self.mode!r}")


def hybrid_geometric_config(network_cfg, **overrides) -> GeometricConfig:
    """The plane sweep's settings for a network: its input size and number of sources."""
    return GeometricConfig(image_width=network_cfg.image_width, image_height=network_cfg.image_height,
                           num_sources=network_cfg.num_sources, **overrides)


class HybridDepthModel(nn.Module):
    """``HybridDepthModel(network, sweep=None, config=None)``: ``forward(batch) -> outputs`` (module
    docstring). ``sweep`` defaults to :func:`hybrid_geometric_config` of the network's config."""

    def __init__(self, network: MPFModel, sweep: GeometricDepthModel | None = None, config: HybridConfig | None = None):
        super().__init__()
        self.network = network
        self.sweep = sweep if sweep is not None else GeometricDepthModel(hybrid_geometric_config(network.cfg))
        self.hybrid_cfg = config or HybridConfig()
        scfg, ncfg = self.sweep.cfg, network.cfg
        if (scfg.image_width, scfg.image_height, scfg.num_sources) != (ncfg.image_width, ncfg.image_height, ncfg.num_sources):
            raise ValueError(f"the plane sweep runs at {scfg.image_width}x{scfg.image_height} with {scfg.num_sources} sources, "
                             f"the network at {ncfg.image_width}x{ncfg.image_height} with {ncfg.num_sources}")

    @property
    def cfg(self):
        """The network's config (input size, sources, prior use): what the online estimator reads."""
        return self.network.cfg

    def compute_matching_features(self, images_n3hw):
        return self.network.compute_matching_features(images_n3hw)

    def combine(self, network_b1hw, matched_b1hw, keep_b1hw, confidence_b1hw) -> tuple[torch.Tensor, torch.Tensor]:
        """``(depth_b1hw, scale_b)``: the network's depth and the sweep's kept matches combined by
        ``mode`` (:class:`HybridConfig`); ``scale_b`` the frame's median sweep / network ratio."""
        log_s, scale, net = self.sweep.prior_scale(matched_b1hw, keep_b1hw, network_b1hw)
        mode = self.hybrid_cfg.mode
        if mode == "frame":
            return net * scale[:, None, None, None], scale
        scaled = net * torch.exp(log_s)
        if mode == "local":
            return scaled, scale
        keep = keep_b1hw & (matched_b1hw > 0)
        if mode == "fill":
            return torch.where(keep, matched_b1hw, scaled), scale
        w = confidence_b1hw.clamp(0.0, 1.0)
        mixed = torch.exp(w * torch.log(matched_b1hw.clamp(min=1e-6)) + (1 - w) * torch.log(scaled.clamp(min=1e-6)))
        return torch.where(keep & (scaled > 0), mixed, torch.where(keep, matched_b1hw, scaled)), scale

    def forward(self, batch: dict, timings: dict | None = None) -> dict:
        net = self.network(batch, timings=timings)
        own = {k: v for k, v in batch.items() if k not in NETWORK_FEATURE_KEYS and not k.startswith("prior_")}
        with _section("plane_sweep", timings, batch["image_b3hw"].device):
            geo = self.sweep(own)
            net_d = net["depth_pred_s0_b1hw"].detach()
            depth, scale = self.combine(net_d, geo["matched_depth_b1hw"], geo["match_mask_b1hw"] > 0, geo["confidence_b1hw"])
        out = {k: v for k, v in net.items() if not k.startswith(("depth_pred_s", "log_depth_pred_s"))}
        out.update(depth_pyramid(depth))
        for k in ("match_mask_b1hw", "confidence_b1hw", "matched_depth_b1hw"):
            out[k] = geo[k]
        out["prior_scale_b"] = scale
        out["network_depth_s0_b1hw"] = net["depth_pred_s0_b1hw"]
        return out


__all__ = ["HYBRID_MODES", "HybridConfig", "HybridDepthModel", "hybrid_geometric_config"]
