"""The hybrid estimator: the plane sweep's matches where the views decide depth, the network's depth
rescaled to those matches everywhere else (``monoprior run --model hybrid``).

Neither estimator is good everywhere: the training-free plane sweep (:mod:`.geometric`) has its metric
scale from the poses and is exact where it matches, but has holes on textureless surfaces and small
baselines; the network fills every pixel with structure but takes its metric scale from appearance
learned on a few rooms. :class:`HybridDepthModel` runs both on the same tuple (the sweep on its own
grey-level features; the prior only fills its holes, never its matches) and combines them (:attr:`HybridConfig.mode`):

* the network's depth is rescaled to the sweep's kept matches (:meth:`GeometricDepthModel.prior_scale`):
  per pixel by the local geometric mean of the matches' sweep / network ratios (a box of
  ``prior_scale_window`` pixels shrunk towards the frame's median ratio), or per frame (``"frame"``);
* ``"frame"`` (the default, by the selection rule on the validation sets) keeps the network's depth
  times the frame's median sweep / network ratio: the structure of the network, the scale of the poses;
* ``"blend"`` mixes, on each kept match, the log of the match and of the rescaled
  network depth with the match's peak-ratio confidence as weight; ``"fill"`` keeps the matches as
  they are; ``"local"`` and ``"frame"`` keep the rescaled network depth everywhere.

So the output's metric scale comes from the geometry of the poses wherever the frame matched, and its
structure from the network where nothing matched. A frame whose views decide nothing (fewer kept
matches than ``min_scale_pixels``: a textureless wall, no baseline) takes the monocular prior's metric
scale (:attr:`HybridConfig.fallback_scale`): the network's depth times the median prior / network ratio.

Outputs: the sweep's depth keys (``depth_pred_s{i}_b1hw``, ``log_depth_pred_s{i}_b1hw``), its
``match_mask_b1hw`` and ``confidence_b1hw``, ``prior_scale_b`` (the frame's sweep / network median
ratio), ``scale_pixels_b`` (the kept matches it was measured on) and ``scale_from_sweep_b`` (whether they
were enough, ``min_scale_pixels``; else the scale is the fallback's), ``network_depth_s0_b1hw`` (the network's own depth), ``sweep_depth_s0_b1hw`` (the plane sweep's
depth with its holes filled from the prior as ``--model geometric`` fills them: the stream that
``--mesh-from both`` / ``sweep`` fuse), ``fill_depth_s0_b1hw`` (the ``"fill"`` combination whatever the mode:
the kept matches, the network's depth locally rescaled to them in the holes; the stream of ``--mesh-from
matches``, the hybrid's default mesh), and the network's cost volumes (for the cost-volume metrics). Matching features for the online cache are the network's; the sweep computes
its own grey-level features from the images in the batch.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import nn

from .geometric import GeometricConfig, GeometricDepthModel, depth_pyramid
from .hints import sweep_hints
from .mpf import MPFModel, _section

NETWORK_FEATURE_KEYS = ("matching_feats_bchw", "src_matching_feats_bschw")
HYBRID_MODES = ("fill", "local", "frame", "blend", "network")


@dataclass(frozen=True)
class HybridConfig:
    """How the two depths combine. ``mode``: ``"fill"`` the kept matches, the network's depth scaled
    locally to them in the holes; ``"local"`` the network's depth scaled locally to the kept matches
    everywhere; ``"frame"`` the network's depth times the frame's median sweep / network ratio;
    ``"blend"`` as ``fill``, but on kept matches the log-depths mix with the match's confidence as its
    weight; ``"network"`` the network's depth as it is (for a network with ``sweep_hints``, which
    then receives the sweep's matches as its hints). The local scale is the sweep's (``GeometricConfig.prior_scale*``)."""

    mode: str = "frame"
    """fill, local, frame (default, chosen on the validation sets by the rule of docs/geometric.md), blend or network"""
    fallback_scale: str = "prior"
    """a frame with too few kept matches to give a scale (GeometricConfig.min_scale_pixels): "prior" the
    monocular prior's metric scale (the network's own without a prior), "network" the network's own"""
    scale_window: int | None = None
    """the local scale's box side (pixels at s0); None: the plane sweep's (GeometricConfig.prior_scale_window)"""
    scale_shrink: float | None = None
    """the local scale's shrinkage (pseudo-matches at the frame's scale); None: the plane sweep's"""

    def __post_init__(self):
        if self.mode not in HYBRID_MODES:
            raise ValueError(f"hybrid mode must be one of {', '.join(HYBRID_MODES)}, got {self.mode!r}")
        if self.fallback_scale not in ("prior", "network"):
            raise ValueError(f"hybrid fallback_scale must be 'prior' or 'network', got {self.fallback_scale!r}")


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
        self.hybrid_cfg = config or HybridConfig()
        over = {k: v for k, v in (("prior_scale_window", self.hybrid_cfg.scale_window),
                                  ("prior_scale_shrink", self.hybrid_cfg.scale_shrink)) if v is not None}
        if sweep is None:
            sweep = GeometricDepthModel(hybrid_geometric_config(network.cfg, **over))
        elif over:
            sweep = GeometricDepthModel(dataclasses.replace(sweep.cfg, **over))
        self.sweep = sweep
        scfg, ncfg = self.sweep.cfg, network.cfg
        if (scfg.image_width, scfg.image_height, scfg.num_sources) != (ncfg.image_width, ncfg.image_height, ncfg.num_sources):
            raise ValueError(f"the plane sweep runs at {scfg.image_width}x{scfg.image_height} with {scfg.num_sources} sources, "
                             f"the network at {ncfg.image_width}x{ncfg.image_height} with {ncfg.num_sources}")

    @property
    def cfg(self):
        """The network's config (input size, sources, prior use): what the online estimator reads."""
        return self.network.cfg

    @property
    def flip_average(self) -> bool:
        """Whether the network predicts with the test-time flip average (``MPFModel.flip_average``)."""
        return bool(getattr(self.network, "flip_average", False))

    def compute_matching_features(self, images_n3hw):
        return self.network.compute_matching_features(images_n3hw)

    def combine(self, network_b1hw, matched_b1hw, keep_b1hw, confidence_b1hw, prior_b1hw=None,
                modes: tuple[str, ...] | None = None) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """``({mode: depth_b1hw}, scale_b)``: the network's depth and the sweep's kept matches combined by
        each of ``modes`` (default: the configured :attr:`HybridConfig.mode`); ``scale_b`` the frame's
        median sweep / network ratio, or in a frame without enough matches the fallback's
        (``prior_b1hw``: the monocular prior's depth)."""
        log_s, scale, net = self.sweep.prior_scale(matched_b1hw, keep_b1hw, network_b1hw)
        if self.hybrid_cfg.fallback_scale == "prior" and prior_b1hw is not None:
            log_s, scale = self._prior_fallback(log_s, scale, net, keep_b1hw & (matched_b1hw > 0), prior_b1hw)
        scaled = net * torch.exp(log_s)
        keep = keep_b1hw & (matched_b1hw > 0)
        out = {}
        for mode in modes or (self.hybrid_cfg.mode,):
            if mode == "network":
                out[mode] = network_b1hw
            elif mode == "frame":
                out[mode] = net * scale[:, None, None, None]
            elif mode == "local":
                out[mode] = scaled
            elif mode == "fill":
                out[mode] = torch.where(keep, matched_b1hw, scaled)
            else:
                w = confidence_b1hw.clamp(0.0, 1.0)
                mixed = torch.exp(w * torch.log(matched_b1hw.clamp(min=1e-6)) + (1 - w) * torch.log(scaled.clamp(min=1e-6)))
                out[mode] = torch.where(keep & (scaled > 0), mixed, torch.where(keep, matched_b1hw, scaled))
        return out, scale

    @staticmethod
    def scale_pixels(keep_b1hw, net_b1hw) -> torch.Tensor:
        """``(B,)`` the kept matches with a network depth: what the frame's scale is measured on."""
        return (keep_b1hw & (net_b1hw > 0)).flatten(1).sum(1)

    def scale_from_sweep(self, keep_b1hw, net_b1hw) -> torch.Tensor:
        """``(B,)`` bool: enough of them (``min_scale_pixels``) for the sweep to give the frame's scale."""
        return self.scale_pixels(keep_b1hw, net_b1hw) >= self.sweep.cfg.min_scale_pixels

    def _prior_fallback(self, log_s, scale, net_b1hw, keep_b1hw, prior_b1hw):
        """In frames with fewer than ``min_scale_pixels`` kept matches on the network's depth, the
        scale is the prior's: the median prior / network ratio over the pixels both have."""
        p = prior_b1hw.to(net_b1hw.dtype)
        if p.shape[-2:] != net_b1hw.shape[-2:]:
            p = torch.nn.functional.interpolate(p, size=net_b1hw.shape[-2:], mode="nearest-exact")
        both_p = torch.isfinite(p) & (p > 0) & (net_b1hw > 0)
        log_s, scale = log_s.clone(), scale.clone()
        from_sweep = self.scale_from_sweep(keep_b1hw, net_b1hw)
        for i in range(net_b1hw.shape[0]):
            if bool(from_sweep[i]) or not bool(both_p[i].any()):
                continue
            scale[i] = (p[i][both_p[i]] / net_b1hw[i][both_p[i]]).median()
            log_s[i] = torch.log(scale[i])
        return log_s, scale

    def forward(self, batch: dict, timings: dict | None = None) -> dict:
        # the sweep's matches come from the views alone; the prior depth only fills its holes (its depth
        # output: what --model geometric predicts on this tuple, the --fuse-geometric stream)
        own = {k: v for k, v in batch.items() if k not in NETWORK_FEATURE_KEYS and (k == "prior_depth_b1hw" or not k.startswith("prior_"))}
        with _section("plane_sweep", timings, batch["image_b3hw"].device):
            geo = self.sweep(own)
        if getattr(self.network.cfg, "sweep_hints", False):  # a network trained with the sweep's matches as hints gets them
            batch = {**batch, **sweep_hints(geo)}
        net = self.network(batch, timings=timings)
        with _section("combine", timings, batch["image_b3hw"].device):
            net_d = net["depth_pred_s0_b1hw"].detach()
            mode = self.hybrid_cfg.mode
            depths, scale = self.combine(net_d, geo["matched_depth_b1hw"], geo["match_mask_b1hw"] > 0, geo["confidence_b1hw"],
                                         batch.get("prior_depth_b1hw"), modes=tuple(dict.fromkeys((mode, "fill"))))
            depth = depths[mode]
        out = {k: v for k, v in net.items() if not k.startswith(("depth_pred_s", "log_depth_pred_s"))}
        out.update(depth_pyramid(depth))
        for k in ("match_mask_b1hw", "confidence_b1hw", "matched_depth_b1hw"):
            out[k] = geo[k]
        out["prior_scale_b"] = scale
        keep = (geo["match_mask_b1hw"] > 0) & (geo["matched_depth_b1hw"] > 0)
        out["scale_pixels_b"] = self.scale_pixels(keep, net_d)
        out["scale_from_sweep_b"] = self.scale_from_sweep(keep, net_d)
        out["network_depth_s0_b1hw"] = net["depth_pred_s0_b1hw"]
        out["sweep_depth_s0_b1hw"] = geo["depth_pred_s0_b1hw"]
        out["fill_depth_s0_b1hw"] = depths["fill"]
        return out


__all__ = ["HYBRID_MODES", "HybridConfig", "HybridDepthModel", "hybrid_geometric_config"]
