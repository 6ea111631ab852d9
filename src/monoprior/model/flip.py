"""The geometric left-right mirror of a tuple (docs/interfaces.md keys), and the flip average at test
time that uses it.

The mirror flips images, depths, prior and hint maps left-right, gives every intrinsics matrix
``cx' = W - 1 - cx`` (:func:`~monoprior.geometry.flip_intrinsics_horizontal`), every pose
``F world_T_cam F`` with ``F = diag(-1, 1, 1, 1)`` (:func:`~monoprior.geometry.flip_pose_horizontal`),
and negates the x component of camera-frame normals. Relative poses stay rigid (det +1) and the
mirrored tuple is exactly the mirror image of the original: a point that projects to ``u`` in a view
projects to ``W - 1 - u`` in the mirrored view at the same depth (tests/test_data.py checks this with
plane-sweep warps). Training mirrors half of its tuples (:mod:`monoprior.training.augment`), so a
trained network knows both halves of the world; :func:`flip_average` predicts both and averages them
(``--flip``).
"""

from __future__ import annotations

import torch

from monoprior.geometry import flip_intrinsics_horizontal, flip_pose_horizontal, invert_intrinsics, invert_pose

# keys holding (..., C, H, W) maps that flip left-right; normals additionally negate x
MAP_KEYS = ("image_b3hw", "src_images_bs3hw", "depth_b1hw", "src_depth_bs1hw", "prior_depth_b1hw",
            "prior_confidence_b2hw", "src_prior_depth_bs1hw", "src_prior_confidence_bs2hw",
            "hint_depth_b1hw", "hint_confidence_b1hw")
NORMAL_KEYS = ("prior_normals_b3hw", "normals_b3hw", "src_prior_normals_bs3hw")
K_KEYS = ("K_b44", "src_K_bs44")
POSE_KEYS = (("world_T_cam_b44", "cam_T_world_b44"), ("src_world_T_cam_bs44", "src_cam_T_world_bs44"))
# features computed from the unmirrored images: a mirrored tuple recomputes them, unless the batch caches
# those of the mirrored images too (MIRROR_FEATURE_KEYS: the online estimator keeps them per frame)
FEATURE_KEYS = ("matching_feats_bchw", "src_matching_feats_bschw", "image_feats")
MIRROR_FEATURE_KEYS = {"mirror_matching_feats_bchw": "matching_feats_bchw",
                       "mirror_src_matching_feats_bschw": "src_matching_feats_bschw", "mirror_image_feats": "image_feats"}


def flip_batch(sample: dict) -> dict:
    """Mirror a sample (one tuple, without the batch dimension, or a batch) left-right (module
    docstring). Works on both an unbatched sample (``image_b3hw`` of shape (3, H, W)) and a batch
    (B, 3, H, W): only the last axis of maps and the last two of matrices are used. Cached features
    of the unmirrored images are dropped; cached features of the mirrored images
    (:data:`MIRROR_FEATURE_KEYS`) take their place, and the mirror's mirror gets the originals back."""
    out = {k: v for k, v in sample.items() if k not in FEATURE_KEYS and k not in MIRROR_FEATURE_KEYS}
    for mk, k in MIRROR_FEATURE_KEYS.items():
        if sample.get(mk) is not None:
            out[k] = sample[mk]
        if sample.get(k) is not None:
            out[mk] = sample[k]
    width = None
    for k in MAP_KEYS + NORMAL_KEYS:
        if k in out and out[k] is not None:
            out[k] = torch.flip(out[k], dims=(-1,))
            width = out[k].shape[-1]
    for k in NORMAL_KEYS:
        if k in out and out[k] is not None:
            n = out[k].clone()
            n[..., 0, :, :] = -n[..., 0, :, :]
            out[k] = n
    if width is None:
        raise ValueError("flip_batch needs at least one image-like entry")
    for k in K_KEYS:
        if k in out:
            out[k] = flip_intrinsics_horizontal(out[k], width)
    if "invK_b44" in out and "K_b44" in out:
        out["invK_b44"] = invert_intrinsics(out["K_b44"].double()).to(out["K_b44"].dtype)
    for pose_key, inv_key in POSE_KEYS:
        if pose_key in out:
            shape = out[pose_key].shape
            flipped = flip_pose_horizontal(out[pose_key].reshape(-1, 4, 4)).reshape(shape)
            out[pose_key] = flipped
            out[inv_key] = invert_pose(flipped.double()).to(flipped.dtype)
    if "flipped" in out:
        out["flipped"] = torch.logical_not(torch.as_tensor(out["flipped"]))
    return out


def flip_average(network, batch: dict, timings: dict | None = None) -> dict:
    """``network(batch)`` with each depth output (``depth_pred_sK_b1hw``, ``log_depth_pred_sK_b1hw``)
    replaced by the mean, in log depth, of its own and that of the mirrored tuple mirrored back; every
    other output is the unmirrored pass's. Twice the network's time (the mirrored pass computes its
    own features)."""
    out = network(batch, timings=timings)
    own = None if timings is None else {}
    mirrored = network(flip_batch(batch), timings=own)
    if timings is not None:
        timings["flip"] = float(sum(own.values()))
    res = dict(out)
    for k, v in out.items():
        if k.startswith("depth_pred_s") and k in mirrored:
            log_mean = 0.5 * (torch.log(v.clamp_min(1e-6)) + torch.log(torch.flip(mirrored[k], dims=(-1,)).clamp_min(1e-6)))
            res[k] = torch.exp(log_mean)
            lk = "log_" + k
            if lk in out:
                res[lk] = log_mean
    return res


__all__ = ["FEATURE_KEYS", "K_KEYS", "MAP_KEYS", "MIRROR_FEATURE_KEYS", "NORMAL_KEYS", "POSE_KEYS", "flip_average", "flip_batch"]
