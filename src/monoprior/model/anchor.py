"""The prior anchor (``ModelConfig.prior_anchor``): a frame whose own plane sweep cannot decide depth
takes its metric scale from the monocular prior, inside the network.

The paper's pathway (:class:`.fusion.PriorFusion`) adds a learned residual to every plane's score;
measured on the shipped weights it hardly moves the output (docs/geometric.md, prior runs 1-4), and
when trained to act it acts on decisive pixels as much as on ambiguous ones: the Fusion MLP sees one
plane at a time, and the decoder learns the rooms from appearance. The anchor makes the choice
explicit. Per pixel of the cost-volume grid, how far the views leave its depth open:

    a = sigmoid(w_p log(spread) + w_n log(local spread) + w_c c + b) * valid,

``spread`` the standard deviation of the raw matching scores over the planes (a volume whose planes
all score alike has none), ``local spread`` its geometric mean over a 5x5 neighbourhood, ``c`` the
Confidencer's rating of the prior, ``valid`` where the prior has a depth. Per frame, the share of its
prior pixels left open ``m = mean(a)``, the prior's log offset to the network's depth over them
``delta = sum(a (log D - log d)) / sum(a)`` (at s0, the prior D nearest-resized), and the frame's gate
``g = sigmoid(k (m - m0))``; every output scale becomes

    log d'_s = log d_s + g delta.

So only the prior's scale enters, never its shape (a pixel-wise pull towards the prior's depth was
tried first and trained itself shut: the learned prior's structure is worse than the network's even
where the views cannot decide), and only where most of the frame cannot decide: a frame of
identical views (g ~ 1) follows a prior x1.2 by x1.2; a frame that matches (g ~ 0) keeps its scale
from the poses. Its six numbers start as a threshold on the spread, ``prior_anchor_spread`` (the views
decide above it), of ``prior_anchor_sharpness`` per unit of log spread, and m0 = 0.5, k = 20; they are
trained (``optim.train_only: [prior_anchor.]`` trains them alone on a frozen network,
configs/experiments/prior_anchor.yaml). A frame without prior pixels is the network's as it is.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

ANCHOR_EPS = 1e-6


class PriorAnchor(nn.Module):
    """``forward(scores_bdhw, confidence_b1hw, valid_b1hw, prior_depth_b1hw, log_depths, depth_range) ->
    (log_depths shifted by the frame's offset, outputs)`` (module doc): :meth:`gate` per pixel, then
    :meth:`frame_offset` per frame, then :meth:`shift` on every scale."""

    def __init__(self, spread_threshold: float = 0.16, sharpness: float = 10.0, window: int = 5):
        super().__init__()
        if spread_threshold <= 0 or sharpness <= 0:
            raise ValueError(f"prior anchor needs a positive spread threshold and sharpness, got {spread_threshold}, {sharpness}")
        self.window = int(window)
        # weights on (log spread, log local spread, confidence), half the sharpness on each spread
        self.weight = nn.Parameter(torch.tensor([-0.5 * sharpness, -0.5 * sharpness, 0.0]))
        self.bias = nn.Parameter(torch.tensor(sharpness * math.log(spread_threshold)))
        # the frame gate: slope k and offset -k m0 on the share m of the frame's prior pixels left open
        self.frame_weight = nn.Parameter(torch.tensor(20.0))
        self.frame_bias = nn.Parameter(torch.tensor(-10.0))

    def features(self, scores_bdhw: torch.Tensor, confidence_b1hw: torch.Tensor) -> torch.Tensor:
        """(B, 3, h, w): log spread, log local spread, confidence (fp32)."""
        s = scores_bdhw.float()
        log_spread = torch.log(s.std(dim=1, keepdim=True) + ANCHOR_EPS)
        k = self.window
        local = F.avg_pool2d(F.pad(log_spread, (k // 2,) * 4, mode="replicate"), k, stride=1)
        return torch.cat([log_spread, local, confidence_b1hw.float()], 1)

    def gate(self, scores_bdhw: torch.Tensor, confidence_b1hw: torch.Tensor, valid_b1hw: torch.Tensor) -> torch.Tensor:
        """a (B, 1, h, w): how far the views leave each pixel's depth open (0 where the prior has none)."""
        x = self.features(scores_bdhw, confidence_b1hw)
        logit = torch.einsum("c,bchw->bhw", self.weight, x)[:, None] + self.bias
        return torch.sigmoid(logit) * valid_b1hw.float()

    def frame_offset(self, log_depth_b1hw: torch.Tensor, prior_depth_b1hw: torch.Tensor, gate_b1hw: torch.Tensor,
                     depth_range: tuple[float, float]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(g delta (B,), g (B,), delta (B,)) of a frame from its s0 log depth, the prior and the pixel gate."""
        h, w = log_depth_b1hw.shape[-2:]
        a = gate_b1hw if gate_b1hw.shape[-2:] == (h, w) else F.interpolate(gate_b1hw, size=(h, w), mode="bilinear", align_corners=False)
        p = prior_depth_b1hw if prior_depth_b1hw.shape[-2:] == (h, w) else F.interpolate(prior_depth_b1hw, size=(h, w), mode="nearest-exact")
        ok = torch.isfinite(p) & (p > 0)
        a = torch.where(ok, a.float(), torch.zeros_like(a, dtype=torch.float32))
        log_p = torch.log(torch.where(ok, p, torch.ones_like(p)).float().clamp(*depth_range))
        n_valid = ok.flatten(1).sum(1)
        mass = a.flatten(1).sum(1)
        share = mass / n_valid.clamp(min=1)
        delta = (a * (log_p - log_depth_b1hw.float())).flatten(1).sum(1) / mass.clamp(min=ANCHOR_EPS)
        g = torch.sigmoid(self.frame_weight * share + self.frame_bias) * (n_valid > 0)
        return g * delta, g, delta

    @staticmethod
    def shift(log_depths: list[torch.Tensor], offset_b: torch.Tensor, depth_range: tuple[float, float]) -> list[torch.Tensor]:
        """Every scale's log depth shifted by the frame's offset ``g delta``, kept inside the planes' range."""
        lo, hi = math.log(depth_range[0]), math.log(depth_range[1])
        return [(ld + offset_b.to(ld.dtype)[:, None, None, None]).clamp(lo, hi) for ld in log_depths]

    def forward(self, scores_bdhw: torch.Tensor, confidence_b1hw: torch.Tensor, valid_b1hw: torch.Tensor,
                prior_depth_b1hw: torch.Tensor, log_depths: list[torch.Tensor], depth_range: tuple[float, float]):
        """``scores_bdhw``, ``confidence_b1hw``, ``valid_b1hw`` at the cost-volume grid; ``prior_depth_b1hw`` at
        any size; ``log_depths`` the decoder's scales, s0 first. Returns the shifted scales and the outputs
        ``anchor_gate_b1hw`` (a), ``anchor_frame_gate_b`` (g) and ``anchor_log_offset_b`` (delta)."""
        a = self.gate(scores_bdhw, confidence_b1hw, valid_b1hw)
        offset, g, delta = self.frame_offset(log_depths[0], prior_depth_b1hw, a, depth_range)
        return self.shift(log_depths, offset, depth_range), {"anchor_gate_b1hw": a, "anchor_frame_gate_b": g,
                                                             "anchor_log_offset_b": delta}
