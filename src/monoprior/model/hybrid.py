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

How far the sweep's scale is trusted can follow the sweep's own evidence
(:attr:`HybridConfig.network_scale_sigma`): each source's matches alone give a depth, and their log ratios
to the combined match (``source_log_offsets_bs``) agree when the poses are right and the baselines long
enough for their error; pose error against a short baseline makes each source see the scene nearer or
farther. Their spread (``scale_spread_b``) is taken as the sweep's log-scale error, ``network_scale_sigma``
as the network's, and the frame's log scale is the inverse-variance mean of both (``sweep_weight_b``).

The sweep's planes end at 5 m, so a far wall can only "match" on one of its last planes: with
:attr:`HybridConfig.scale_far_fraction` the frame's scale is measured only on the kept matches where the
network's depth lies inside that fraction of the sweep's far plane (the rest are censored, not
measurements of the scale).

The network's planes (and its sigmoid output) end at its own far plane, so a surface beyond it is cut
there (and compressed before it). With a second network whose planes reach farther (``far_network``,
:attr:`HybridConfig.far_weights`) the output is extended beyond the cut (:meth:`HybridDepthModel.extend_far`):
where either network puts a pixel at or beyond :attr:`HybridConfig.far_fraction` of the network's far plane
(the network can say only "at least there"), the output takes the far network's depth, aligned per frame
to the output on the pixels that both put inside, and never nearer than the output was. Elsewhere the
output is unchanged to the bit: a room that both networks see inside the cut gets exactly the depth it
had without the far network.

So the output's metric scale comes from the geometry of the poses wherever the frame matched, and its
structure from the network where nothing matched. A frame whose views decide nothing (fewer kept
matches than ``min_scale_pixels``: a textureless wall, no baseline) takes the monocular prior's metric
scale (:attr:`HybridConfig.fallback_scale`): the network's depth times the median prior / network ratio.

Outputs: the sweep's depth keys (``depth_pred_s{i}_b1hw``, ``log_depth_pred_s{i}_b1hw``), its
``match_mask_b1hw`` and ``confidence_b1hw``, ``prior_scale_b`` (the frame's sweep / network median
ratio), ``scale_pixels_b`` (the kept matches it was measured on: :meth:`HybridDepthModel.scale_matches`) and ``scale_from_sweep_b`` (whether they
were enough, ``min_scale_pixels``; else the scale is the fallback's), the sweep's ``source_log_offsets_bs`` and
``scale_spread_b``, ``sweep_weight_b`` (with ``network_scale_sigma`` only), ``network_depth_s0_b1hw`` (the network's own depth), ``sweep_depth_s0_b1hw`` (the plane sweep's
depth with its holes filled from the prior as ``--model geometric`` fills them: the stream that
``--mesh-from both`` / ``sweep`` fuse), with a far network ``far_depth_s0_b1hw`` (its own depth),
``far_scale_b`` (its alignment to the output) and ``far_extended_b`` (the share of pixels it extended), ``fill_depth_s0_b1hw`` (the ``"fill"`` combination whatever the mode:
the kept matches, the network's depth locally rescaled to them in the holes; the stream of ``--mesh-from
matches``, the hybrid's default mesh), and the network's cost volumes (for the cost-volume metrics). Matching features for the online cache are the network's (with a
far network, its own concatenated after them); the sweep computes its own grey-level features from the
images in the batch.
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
    """fill, local, frame (default, chosen on the validation sets by the rule of docs/geometric.md: run's adapted
    network; a run without adaptation combines as blend unless this is given), blend or network"""
    fallback_scale: str = "prior"
    """a frame with too few kept matches to give a scale (GeometricConfig.min_scale_pixels): "prior" the
    monocular prior's metric scale (the network's own without a prior), "network" the network's own"""
    scale_window: int | None = None
    """the local scale's box side (pixels at s0); None: the plane sweep's (GeometricConfig.prior_scale_window)"""
    scale_shrink: float | None = None
    """the local scale's shrinkage (pseudo-matches at the frame's scale); None: the plane sweep's"""
    hints: bool = True
    """give a network trained with the sweep's hints (``sweep_hints``) the sweep's matches; False: none
    (the hint encoder then leaves the volume as the network without it has it)"""
    scale_far_fraction: float | None = None
    """the frame's scale measured only on kept matches where the network's depth lies below this fraction
    of the sweep's far plane (a surface the network puts beyond the sweep's planes is one the sweep
    cannot measure: its match is censored); None (default): on every kept match"""
    far_weights: str | None = None
    """weights of a second network whose planes reach beyond the network's (a path, a registered name, or
    "auto": the registered far-range network for the run's prior, resolved by ``build_model``):
    where either network puts a pixel beyond ``far_fraction`` of the network's far plane, the output takes
    that network's depth (:meth:`HybridDepthModel.extend_far`); None (default): the output stops at the network's planes"""
    far_fraction: float = 0.8
    """with ``far_weights``: the share of the network's far plane from which a pixel counts as cut (where
    either network puts it)"""
    network_scale_sigma: float | None = None
    """the network's own per-frame log-scale error: each frame's sweep scale is weighed against it by how
    far the sweep's sources disagree (inverse-variance, docs/geometric.md); None (default): the sweep's
    scale whenever it has enough matches"""

    def __post_init__(self):
        if isinstance(self.far_weights, str) and self.far_weights.strip().lower() in ("", "none", "null"):
            object.__setattr__(self, "far_weights", None)  # --estimator.hybrid.far-weights none: without
        if self.mode not in HYBRID_MODES:
            raise ValueError(f"hybrid mode must be one of {', '.join(HYBRID_MODES)}, got {self.mode!r}")
        if self.scale_far_fraction is not None and not 0 < self.scale_far_fraction <= 1:
            raise ValueError(f"hybrid scale_far_fraction must be in (0, 1] or None, got {self.scale_far_fraction!r}")
        if not 0 < self.far_fraction <= 1:
            raise ValueError(f"hybrid far_fraction must be in (0, 1], got {self.far_fraction!r}")
        if self.network_scale_sigma is not None and not self.network_scale_sigma > 0:
            raise ValueError(f"hybrid network_scale_sigma must be positive or None, got {self.network_scale_sigma!r}")
        if self.fallback_scale not in ("prior", "network"):
            raise ValueError(f"hybrid fallback_scale must be 'prior' or 'network', got {self.fallback_scale!r}")


def hybrid_geometric_config(network_cfg, base: GeometricConfig | None = None, **overrides) -> GeometricConfig:
    """The plane sweep's settings beside a network: ``base`` (the run's ``--estimator.geometric.*``;
    default :class:`GeometricConfig`) at the network's input size and number of sources."""
    return dataclasses.replace(base or GeometricConfig(), image_width=network_cfg.image_width,
                               image_height=network_cfg.image_height, num_sources=network_cfg.num_sources, **overrides)


class HybridDepthModel(nn.Module):
    """``HybridDepthModel(network, sweep=None, config=None, far_network=None, far_weights_path=None)``:
    ``forward(batch) -> outputs`` (module docstring). ``sweep`` defaults to :func:`hybrid_geometric_config`
    of the network's config; ``far_network`` (the network that ``config.far_weights`` names, loaded by the
    caller from ``far_weights_path``, which the run records) extends the output beyond the network's
    planes; ValueError when it does not fit the network."""

    def __init__(self, network: MPFModel, sweep: GeometricDepthModel | None = None, config: HybridConfig | None = None,
                 far_network: MPFModel | None = None, far_weights_path=None):
        super().__init__()
        self.network = network
        if far_network is not None:
            fc, nc = far_network.cfg, network.cfg
            if (fc.image_width, fc.image_height, fc.num_sources) != (nc.image_width, nc.image_height, nc.num_sources):
                raise ValueError(f"the far network runs at {fc.image_width}x{fc.image_height} with {fc.num_sources} sources, "
                                 f"the network at {nc.image_width}x{nc.image_height} with {nc.num_sources}")
            if not fc.max_depth > nc.max_depth:
                raise ValueError(f"the far network's planes end at {fc.max_depth:g} m, no farther than the network's ({nc.max_depth:g} m)")
        self.far_network = far_network
        self.far_weights_path = far_weights_path if far_network is not None else None
        self.hybrid_cfg = config or HybridConfig()
        over = {k: v for k, v in (("prior_scale_window", self.hybrid_cfg.scale_window),
                                  ("prior_scale_shrink", self.hybrid_cfg.scale_shrink)) if v is not None}
        if sweep is None:
            sweep = GeometricDepthModel(hybrid_geometric_config(network.cfg, **over))
        elif over:
            sweep = GeometricDepthModel(dataclasses.replace(sweep.cfg, **over))
        sweep.source_offsets = True  # each source's agreement: frames.json's source_spread, network_scale_sigma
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
        """The network's matching features (the online cache's), with a far network's concatenated after
        them on the channels (:meth:`split_features` parts them again)."""
        feats = self.network.compute_matching_features(images_n3hw)
        if self.far_network is None:
            return feats
        return torch.cat([feats, self.far_network.compute_matching_features(images_n3hw)], dim=1)

    def split_features(self, batch: dict) -> tuple[dict, dict]:
        """``(network_batch, far_batch)``: ``batch`` with each cached matching-feature key (``*matching_feats*``,
        the flip average's mirrored ones too) parted into the network's and the far network's channels, as
        :meth:`compute_matching_features` joined them; features of the network alone go to the network, and the
        far network computes its own."""
        c = getattr(self.network.cfg, "matching_feat_dim", None)
        net, far = dict(batch), dict(batch)
        for k, v in batch.items():
            if "matching_feats" not in k:
                continue
            if c is not None and v.shape[-3] > c:
                net[k], far[k] = v[..., :c, :, :], v[..., c:, :, :]
            else:
                del far[k]
        return net, far

    def combine(self, network_b1hw, matched_b1hw, keep_b1hw, confidence_b1hw, prior_b1hw=None,
                modes: tuple[str, ...] | None = None, spread_b=None) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
        """``({mode: depth_b1hw}, scale_b, weight_b)``: the network's depth and the sweep's kept matches
        combined by each of ``modes`` (default: the configured :attr:`HybridConfig.mode`); ``scale_b`` the
        frame's metric scale: the median sweep / network ratio, weighed by ``weight_b`` against the
        network's own (:meth:`sweep_weight` of the sweep's ``spread_b``; 1 without
        ``network_scale_sigma``); in a frame without enough matches (weight 0) the ``fallback_scale``'s
        (``prior_b1hw``: the monocular prior's depth)."""
        measure = self.scale_matches(keep_b1hw, network_b1hw)
        log_s, scale, net = self.sweep.prior_scale(matched_b1hw, measure, network_b1hw)
        keep = keep_b1hw & (matched_b1hw > 0)
        weight = self.sweep_weight(spread_b, scale) * self.scale_from_sweep(measure & (matched_b1hw > 0), net).to(scale.dtype)
        if bool((weight < 1).any()):  # a frame that takes (part of) its scale elsewhere
            # without enough matches (weight 0): the fallback's; a matched frame whose sources disagree leans
            # on the network's own scale (log 1: the learned prior's was far worse, docs/geometric.md)
            other = torch.where(weight > 0, torch.ones_like(scale), self._fallback(net, prior_b1hw, weight == 0))
            log_frame = weight * torch.log(scale) + (1 - weight) * torch.log(other)
            shift = (log_frame - torch.log(scale))[:, None, None, None]
            log_s = torch.where(weight[:, None, None, None] > 0, log_s + shift, log_frame[:, None, None, None].expand_as(log_s))
            scale = torch.exp(log_frame)
        scaled = net * torch.exp(log_s)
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
        return out, scale, weight

    def extend_far(self, depth_b1hw, network_b1hw, far_b1hw, scale_b) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(depth_b1hw, far_scale_b, extended_b)``: ``depth_b1hw`` (the combination, from the network's
        depth ``network_b1hw``) extended by the far network's ``far_b1hw`` where the network's depth is cut:
        where either network's depth lies at or beyond :attr:`HybridConfig.far_fraction` of the network's far
        plane (the network's depth is cut at its far plane and compressed before it; the far network sees
        past it). There the output is the larger of itself and the far depth times the frame's
        ``far_scale_b``, the median output / far ratio over the pixels that both networks put inside (at
        least ``min_scale_pixels`` of them; else the frame's metric scale ``scale_b``, which multiplies the
        network's depth); ``extended_b`` the share of cut pixels."""
        frac = self.hybrid_cfg.far_fraction
        reach = frac * self.network.cfg.max_depth
        cut = (network_b1hw >= reach) | (far_b1hw >= reach)
        inside = (~cut) & (far_b1hw > 0) & (depth_b1hw > 0)
        far_scale = scale_b.to(depth_b1hw.dtype).clone()
        for i in range(depth_b1hw.shape[0]):
            if int(inside[i].sum()) >= self.sweep.cfg.min_scale_pixels:
                far_scale[i] = (depth_b1hw[i][inside[i]] / far_b1hw[i][inside[i]]).median()
        far = far_b1hw * far_scale[:, None, None, None]
        out = torch.where(cut, torch.maximum(depth_b1hw, far), depth_b1hw)
        return out, far_scale, cut.flatten(1).float().mean(1)

    def scale_matches(self, keep_b1hw, network_b1hw) -> torch.Tensor:
        """The kept matches that measure the frame's scale: all of them, or with ``scale_far_fraction``
        those where the network's depth lies below that fraction of the sweep's far plane."""
        frac = self.hybrid_cfg.scale_far_fraction
        if frac is None:
            return keep_b1hw
        n = network_b1hw
        if n.shape[-2:] != keep_b1hw.shape[-2:]:
            n = torch.nn.functional.interpolate(n, size=keep_b1hw.shape[-2:], mode="nearest-exact")
        return keep_b1hw & (n < frac * self.sweep.cfg.max_depth)

    @staticmethod
    def scale_pixels(keep_b1hw, net_b1hw) -> torch.Tensor:
        """``(B,)`` the kept matches with a network depth: what the frame's scale is measured on."""
        return (keep_b1hw & (net_b1hw > 0)).flatten(1).sum(1)

    def scale_from_sweep(self, keep_b1hw, net_b1hw) -> torch.Tensor:
        """``(B,)`` bool: enough of them (``min_scale_pixels``) for the sweep to give the frame's scale."""
        return self.scale_pixels(keep_b1hw, net_b1hw) >= self.sweep.cfg.min_scale_pixels

    def sweep_weight(self, spread_b, scale_b) -> torch.Tensor:
        """``(B,)`` the weight of the sweep's scale against the network's own: ``sigma^2 / (sigma^2 +
        spread^2)`` with ``sigma`` = :attr:`HybridConfig.network_scale_sigma` (inverse-variance weights:
        the sweep's log-scale error taken as the sources' spread, the network's as sigma); 1 without
        sigma or spread, or where the spread is unknown."""
        one = torch.ones_like(scale_b)
        sigma = self.hybrid_cfg.network_scale_sigma
        if sigma is None or spread_b is None:
            return one
        sp = spread_b.to(scale_b.dtype)
        w = sigma ** 2 / (sigma ** 2 + sp ** 2)
        return torch.where(torch.isfinite(sp), w, one)

    def _fallback(self, net_b1hw, prior_b1hw, frames_b) -> torch.Tensor:
        """``(B,)`` the scale of the frames ``frames_b`` without the sweep's (:attr:`HybridConfig.fallback_scale`):
        "prior" the median prior / network ratio over the pixels both have (1 where none, or without a
        prior), "network" 1 (the network's own metric depth); 1 for the other frames."""
        scale = torch.ones((net_b1hw.shape[0],), dtype=net_b1hw.dtype, device=net_b1hw.device)
        if self.hybrid_cfg.fallback_scale != "prior" or prior_b1hw is None:
            return scale
        p = prior_b1hw.to(net_b1hw.dtype)
        if p.shape[-2:] != net_b1hw.shape[-2:]:
            p = torch.nn.functional.interpolate(p, size=net_b1hw.shape[-2:], mode="nearest-exact")
        both_p = torch.isfinite(p) & (p > 0) & (net_b1hw > 0)
        for i in range(net_b1hw.shape[0]):
            if bool(frames_b[i]) and bool(both_p[i].any()):
                scale[i] = (p[i][both_p[i]] / net_b1hw[i][both_p[i]]).median()
        return scale

    def forward(self, batch: dict, timings: dict | None = None) -> dict:
        # the sweep's matches come from the views alone; the prior depth only fills its holes (its depth
        # output: what --model geometric predicts on this tuple, the --fuse-geometric stream)
        own = {k: v for k, v in batch.items() if k not in NETWORK_FEATURE_KEYS and (k == "prior_depth_b1hw" or not k.startswith("prior_"))}
        with _section("plane_sweep", timings, batch["image_b3hw"].device):
            geo = self.sweep(own)
        nets = [m for m in (self.network, self.far_network) if m is not None]
        # a network trained with the sweep's hints gets its matches
        hints = sweep_hints(geo) if self.hybrid_cfg.hints and any(getattr(m.cfg, "sweep_hints", False) for m in nets) else {}

        def with_hints(model, b):
            return {**b, **hints} if getattr(model.cfg, "sweep_hints", False) else b

        net_batch, far_batch = self.split_features(batch) if self.far_network is not None else (batch, None)
        net = self.network(with_hints(self.network, net_batch), timings=timings)
        far = None
        if self.far_network is not None:
            with _section("far_network", timings, batch["image_b3hw"].device):
                far = self.far_network(with_hints(self.far_network, far_batch))["depth_pred_s0_b1hw"].detach()
        with _section("combine", timings, batch["image_b3hw"].device):
            net_d = net["depth_pred_s0_b1hw"].detach()
            mode = self.hybrid_cfg.mode
            depths, scale, weight = self.combine(net_d, geo["matched_depth_b1hw"], geo["match_mask_b1hw"] > 0, geo["confidence_b1hw"],
                                                 batch.get("prior_depth_b1hw"), modes=tuple(dict.fromkeys((mode, "fill"))),
                                                 spread_b=geo.get("scale_spread_b"))
            depth = depths[mode]
            if far is not None:
                depth, far_scale, extended = self.extend_far(depth, net_d, far, scale)
        out = {k: v for k, v in net.items() if not k.startswith(("depth_pred_s", "log_depth_pred_s"))}
        out.update(depth_pyramid(depth))
        for k in ("match_mask_b1hw", "confidence_b1hw", "matched_depth_b1hw", "scale_spread_b", "source_log_offsets_bs"):
            out[k] = geo[k]
        out["prior_scale_b"] = scale
        if self.hybrid_cfg.network_scale_sigma is not None:  # the frame's scale was weighed (else the sweep's alone)
            out["sweep_weight_b"] = weight
        keep = self.scale_matches((geo["match_mask_b1hw"] > 0) & (geo["matched_depth_b1hw"] > 0), net_d)
        out["scale_pixels_b"] = self.scale_pixels(keep, net_d)
        out["scale_from_sweep_b"] = self.scale_from_sweep(keep, net_d)
        out["network_depth_s0_b1hw"] = net["depth_pred_s0_b1hw"]
        out["sweep_depth_s0_b1hw"] = geo["depth_pred_s0_b1hw"]
        out["fill_depth_s0_b1hw"] = depths["fill"]
        if far is not None:
            out["far_depth_s0_b1hw"], out["far_scale_b"], out["far_extended_b"] = far, far_scale, extended
        return out


__all__ = ["HYBRID_MODES", "HybridConfig", "HybridDepthModel", "hybrid_geometric_config"]
