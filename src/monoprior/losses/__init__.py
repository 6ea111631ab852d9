"""Training losses (docs/method.md §4): :class:`LossConfig` and :func:`compute_losses`,
plus each term as a function of depth maps."""

from .common import depth_valid_mask, masked_mean, resize_nearest
from .depth import depth_l1, multiscale_depth_loss, multiscale_gradient_loss
from .multiview import multiview_depth_loss
from .normals import cosine_loss, sobel_normal_loss, sr_normal_loss, sr_normals
from .total import LossConfig, compute_losses
from .virtual_plane import (
    gather_points,
    non_degenerate,
    sample_triplets,
    virtual_normals,
    virtual_plane_loss,
    virtual_plane_loss_from_points,
)

__all__ = [name for name in dir() if not name.startswith("_")]
