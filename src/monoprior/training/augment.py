"""Training augmentation as SimpleRecon (method.md Part B 1.5): colour jitter drawn independently for
every frame of a tuple, and a geometric horizontal flip of the whole tuple.

The flip mirrors the world: images, depths and prior maps are flipped left-right, every intrinsics
matrix gets ``cx' = W - 1 - cx`` (:func:`~monoprior.geometry.flip_intrinsics_horizontal`), every
pose becomes ``F world_T_cam F`` with ``F = diag(-1, 1, 1, 1)``
(:func:`~monoprior.geometry.flip_pose_horizontal`), and camera-frame normals get their x component
negated. Relative poses stay rigid (det +1) and the flipped tuple is exactly the mirror image of the
original one: a point that projects to ``u`` in a view projects to ``W - 1 - u`` in the flipped view
at the same depth (tests/test_data.py checks this with plane-sweep warps).

All randomness comes from an explicit ``torch.Generator`` so a sample's augmentation depends only on
its seed (exact resume, any number of DataLoader workers). No torchvision: written with torch and
kornia colour conversions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from monoprior.geometry import flip_intrinsics_horizontal, flip_pose_horizontal, invert_intrinsics, invert_pose


@dataclass
class AugmentConfig:
    flip_prob: float = 0.5
    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.2  # fraction of the colour circle, as torchvision's ColorJitter (max 0.5)


def _uniform(gen: torch.Generator, lo: float, hi: float) -> float:
    return float(lo + (hi - lo) * torch.rand((), generator=gen).item())


def _gray(img_3hw: torch.Tensor) -> torch.Tensor:
    r, g, b = img_3hw[0], img_3hw[1], img_3hw[2]
    return (0.299 * r + 0.587 * g + 0.114 * b).unsqueeze(0)


def adjust_hue(img_3hw: torch.Tensor, shift: float) -> torch.Tensor:
    """Rotate the hue by ``shift`` (fraction of the colour circle)."""
    import kornia

    hsv = kornia.color.rgb_to_hsv(img_3hw.unsqueeze(0))
    h = torch.remainder(hsv[:, 0:1] + shift * 2.0 * math.pi, 2.0 * math.pi)
    return kornia.color.hsv_to_rgb(torch.cat([h, hsv[:, 1:]], 1))[0]


def color_jitter(img_3hw: torch.Tensor, cfg: AugmentConfig, gen: torch.Generator) -> torch.Tensor:
    """torchvision-style ColorJitter on one RGB image in [0, 1]: brightness, contrast, saturation and
    hue factors drawn uniformly, applied in a random order, clamped to [0, 1] after each step."""
    ops = []
    if cfg.brightness > 0:
        f = _uniform(gen, max(0.0, 1 - cfg.brightness), 1 + cfg.brightness)
        ops.append(lambda x, f=f: (x * f).clamp(0, 1))
    if cfg.contrast > 0:
        f = _uniform(gen, max(0.0, 1 - cfg.contrast), 1 + cfg.contrast)
        ops.append(lambda x, f=f: (f * x + (1 - f) * _gray(x).mean()).clamp(0, 1))
    if cfg.saturation > 0:
        f = _uniform(gen, max(0.0, 1 - cfg.saturation), 1 + cfg.saturation)
        ops.append(lambda x, f=f: (f * x + (1 - f) * _gray(x)).clamp(0, 1))
    if cfg.hue > 0:
        f = _uniform(gen, -min(cfg.hue, 0.5), min(cfg.hue, 0.5))
        ops.append(lambda x, f=f: adjust_hue(x, f).clamp(0, 1))
    order = torch.randperm(len(ops), generator=gen).tolist()
    for i in order:
        img_3hw = ops[i](img_3hw)
    return img_3hw


# keys holding (..., C, H, W) maps that flip left-right; normals additionally negate x
_MAP_KEYS = ("image_b3hw", "src_images_bs3hw", "depth_b1hw", "src_depth_bs1hw", "prior_depth_b1hw",
             "prior_confidence_b2hw", "src_prior_depth_bs1hw", "src_prior_confidence_bs2hw")
_NORMAL_KEYS = ("prior_normals_b3hw", "normals_b3hw", "src_prior_normals_bs3hw")
_K_KEYS = ("K_b44", "src_K_bs44")
_POSE_KEYS = (("world_T_cam_b44", "cam_T_world_b44"), ("src_world_T_cam_bs44", "src_cam_T_world_bs44"))


def flip_sample(sample: dict) -> dict:
    """Mirror a sample (one tuple, without the batch dimension, or a batch) left-right.

    Works on both an unbatched sample (``image_b3hw`` of shape (3, H, W)) and a batch (B, 3, H, W):
    only the last axis of maps and the last two of matrices are used.
    """
    out = dict(sample)
    width = None
    for k in _MAP_KEYS + _NORMAL_KEYS:
        if k in out and out[k] is not None:
            out[k] = torch.flip(out[k], dims=(-1,))
            width = out[k].shape[-1]
    for k in _NORMAL_KEYS:
        if k in out and out[k] is not None:
            n = out[k].clone()
            n[..., 0, :, :] = -n[..., 0, :, :]
            out[k] = n
    if width is None:
        raise ValueError("flip_sample needs at least one image-like entry")
    for k in _K_KEYS:
        if k in out:
            out[k] = flip_intrinsics_horizontal(out[k], width)
    if "invK_b44" in out and "K_b44" in out:
        out["invK_b44"] = invert_intrinsics(out["K_b44"].double()).to(out["K_b44"].dtype)
    for pose_key, inv_key in _POSE_KEYS:
        if pose_key in out:
            shape = out[pose_key].shape
            flipped = flip_pose_horizontal(out[pose_key].reshape(-1, 4, 4)).reshape(shape)
            out[pose_key] = flipped
            out[inv_key] = invert_pose(flipped.double()).to(flipped.dtype)
    if "flipped" in out:
        out["flipped"] = torch.logical_not(torch.as_tensor(out["flipped"]))
    return out


def augment_sample(sample: dict, cfg: AugmentConfig, gen: torch.Generator) -> dict:
    """SimpleRecon's training augmentation of one unbatched sample: per-frame colour jitter of the
    keyframe and each source image, then a flip of the whole tuple with probability ``flip_prob``."""
    out = dict(sample)
    out["image_b3hw"] = color_jitter(out["image_b3hw"], cfg, gen)
    out["src_images_bs3hw"] = torch.stack([color_jitter(im, cfg, gen) for im in out["src_images_bs3hw"]])
    if cfg.flip_prob > 0 and torch.rand((), generator=gen).item() < cfg.flip_prob:
        out = flip_sample(out)
    return out
