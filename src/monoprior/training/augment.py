"""Training augmentation as SimpleRecon (docs/method.md §5.2): colour jitter drawn independently for
every frame of a tuple, and a geometric horizontal flip of the whole tuple.

The flip mirrors the world (:func:`monoprior.model.flip.flip_batch`, also the test-time flip
average's): images, depths and prior maps left-right, every ``cx' = W - 1 - cx``, every pose
``F world_T_cam F`` with ``F = diag(-1, 1, 1, 1)``, camera-frame normals' x negated; the flipped
tuple is exactly the mirror image of the original one (tests/test_data.py checks this with
plane-sweep warps).

**Camera realism** (:func:`camera_realism`, per frame, after the jitter): exposure and white-balance
changes, motion blur along the camera's image-space motion (towards the nearest other camera of the
tuple, a few pixels long), vignetting around the principal point, shot + read sensor noise, and JPEG
re-compression (PIL, in memory). Each has a probability and a strength in
:class:`CameraRealismConfig` (``AugmentConfig.camera``).

**Prior failures** (:func:`prior_failure`, on a share ``prior_failure.prob`` of the tuples, before the
flip): the prior maps are perturbed the way real monocular priors fail, so that the Confidencer and
the Fusion MLP learn when to distrust the prior: a global scale error (log-uniform in
``scale_range``), wrong depth in whole regions (boxes scaled by a wrong factor, or replaced by
a wrong fronto-parallel plane), blur, and missing areas (depth 0 = invalid, normals and confidence
0). Normals stay consistent with the perturbed depth: a scale about the camera centre keeps them;
where depth is replaced or blurred they are recomputed from it (``normals_from_depth``, facing the
camera). The prior's own confidence is left as it was (a failing prior does not know it fails),
except in missing areas.

All randomness comes from an explicit ``torch.Generator`` so a sample's augmentation depends only on
its seed (exact resume, any number of DataLoader workers). No torchvision: written with torch and
kornia colour conversions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import torch

from monoprior.model.flip import flip_batch as flip_sample  # the mirror of a whole tuple (monoprior.model.flip)


@dataclass
class CameraRealismConfig:
    """Per-frame camera effects: the probability of each, then its strength (drawn per frame)."""

    exposure_prob: float = 0.3
    exposure_stops: float = 0.5  # gain 2^U(-s, s)
    white_balance_prob: float = 0.3
    white_balance: float = 0.1  # red and blue gains exp(U(-w, w)) relative to green
    motion_blur_prob: float = 0.2
    motion_blur_px: tuple[float, float] = (2.0, 5.0)  # blur length in pixels, along the image-space motion
    vignetting_prob: float = 0.3
    vignetting: float = 0.3  # darkening 1 - U(0, v) r^2, r = 1 in the corners of a centred camera
    noise_prob: float = 0.5
    shot_noise: float = 2e-3  # variance gain of the shot noise U(0, a): var = a x + b^2 (x in [0, 1])
    read_noise: float = 0.01  # read noise std U(0, b)
    jpeg_prob: float = 0.3
    jpeg_quality: tuple[int, int] = (30, 90)

    @classmethod
    def off(cls) -> "CameraRealismConfig":
        """Every effect's probability 0."""
        return cls(**{f.name: 0.0 for f in fields(cls) if f.name.endswith("_prob")})


@dataclass
class PriorFailureConfig:
    """Share of tuples whose prior maps are perturbed, then each kind's probability and strength."""

    prob: float = 0.3
    scale_prob: float = 0.5
    scale_range: tuple[float, float] = (0.5, 2.0)  # log-uniform global scale error (also the regions' factors)
    region_prob: float = 0.5
    regions: tuple[int, int] = (1, 3)  # boxes with a wrong depth (a wrong factor or a wrong plane)
    region_size: tuple[float, float] = (0.15, 0.5)  # box side as a share of the image side
    blur_prob: float = 0.3
    blur_sigma: tuple[float, float] = (2.0, 8.0)  # pixels
    missing_prob: float = 0.3
    missing_regions: tuple[int, int] = (1, 3)  # boxes where the prior has no depth (0)

    @classmethod
    def off(cls) -> "PriorFailureConfig":
        return cls(prob=0.0)


@dataclass
class HintFailureConfig:
    """How the plane sweep's hints (model/hints.py) fail in training, per tuple, beside the sweep's own
    real failures: no hint at all (``missing_prob``: the network must still work alone), boxes
    without hints (``holes_prob``), outliers (a share of the hinted pixels at a log-uniform random
    depth in the planes' range) and multiplicative log-normal noise."""

    missing_prob: float = 0.2
    holes_prob: float = 0.5
    holes: tuple[int, int] = (1, 3)
    hole_size: tuple[float, float] = (0.15, 0.5)  # box side as a share of the image side
    outlier_prob: float = 0.3
    outlier_share: tuple[float, float] = (0.01, 0.1)
    noise_prob: float = 0.3
    noise_sigma: float = 0.03  # of log depth

    @classmethod
    def off(cls) -> "HintFailureConfig":
        return cls(missing_prob=0.0, holes_prob=0.0, outlier_prob=0.0, noise_prob=0.0)


def hint_failure(hint_depth_1hw: torch.Tensor, hint_confidence_1hw: torch.Tensor, cfg: HintFailureConfig,
                 gen: torch.Generator, depth_range: tuple[float, float]) -> tuple[torch.Tensor, torch.Tensor]:
    """One tuple's hints (``(1, H, W)`` depth, 0 = none, and confidence) failed as
    :class:`HintFailureConfig` says; returns new tensors."""
    depth, conf = hint_depth_1hw.clone(), hint_confidence_1hw.clone()
    if _chance(gen, cfg.missing_prob):
        return torch.zeros_like(depth), torch.zeros_like(conf)
    h, w = depth.shape[-2:]
    if _chance(gen, cfg.holes_prob):
        lo, hi = cfg.holes
        for _ in range(int(torch.randint(int(lo), int(hi) + 1, (), generator=gen))):
            y0, y1, x0, x1 = _random_box(gen, h, w, cfg.hole_size)
            depth[..., y0:y1, x0:x1] = 0.0
            conf[..., y0:y1, x0:x1] = 0.0
    valid = depth > 0
    if _chance(gen, cfg.noise_prob):
        noise = torch.randn(depth.shape, generator=gen, dtype=depth.dtype) * cfg.noise_sigma
        depth = torch.where(valid, depth * torch.exp(noise), depth)
    if _chance(gen, cfg.outlier_prob) and bool(valid.any()):
        share = _uniform(gen, *cfg.outlier_share)
        pick = valid & (torch.rand(depth.shape, generator=gen) < share)
        lo, hi = math.log(depth_range[0]), math.log(depth_range[1])
        rnd = torch.exp(lo + (hi - lo) * torch.rand(depth.shape, generator=gen, dtype=depth.dtype))
        depth = torch.where(pick, rnd, depth)
    return depth, conf


@dataclass
class AmbiguousTupleConfig:
    """Share of tuples made undecidable by the views: every source becomes the keyframe itself (its
    image, pose, intrinsics and depth: no parallax, matching gives no depth) and the whole scene is
    scaled by a log-uniform factor, GT and prior together, so the prior is the tuple's only metric
    cue. Teaches the network to follow its prior where the views cannot decide (the prior-failure
    tuples teach the opposite where they can). Such tuples get no prior failure."""

    prob: float = 0.0
    scale_range: tuple[float, float] = (0.8, 1.25)


@dataclass
class SceneScaleConfig:
    """Share of tuples whose whole scene is scaled by a log-uniform factor: camera translations, GT
    and prior depth together (images unchanged), so the same pictures come at another metric size.
    The metric scale then cannot come from appearance; it comes from the poses (the cost volume, the
    plane-sweep hints) or the prior."""

    prob: float = 0.0
    scale_range: tuple[float, float] = (0.6, 1.6)


def scale_scene(sample: dict, s: float) -> dict:
    """The tuple of a scene ``s`` times as large: every pose's translation, GT and prior depth times
    ``s`` (normals, confidence, images and intrinsics are scale-free)."""
    out = dict(sample)
    for k in ("world_T_cam_b44", "src_world_T_cam_bs44"):
        if k in out:
            T = out[k].clone()
            T[..., :3, 3] = T[..., :3, 3] * s
            out[k] = T
    for k in ("cam_T_world_b44", "src_cam_T_world_bs44"):
        if k in out:
            T = out[k].clone()
            T[..., :3, 3] = T[..., :3, 3] * s  # [R | t] of the inverse: t scales with the scene too
            out[k] = T
    for k in ("depth_b1hw", "src_depth_bs1hw", "prior_depth_b1hw", "src_prior_depth_bs1hw"):
        if k in out:
            out[k] = out[k] * s  # NaN (no GT) stays NaN, 0 (no prior) stays 0
    return out


def ambiguous_tuple(sample: dict, cfg: AmbiguousTupleConfig, gen: torch.Generator) -> dict:
    """The tuple with its sources replaced by the keyframe and the scene scaled (:class:`AmbiguousTupleConfig`)."""
    out = dict(sample)
    n = out["src_images_bs3hw"].shape[0]
    s = _log_uniform(gen, *cfg.scale_range)

    def rep(k):
        return out[k][None].expand(n, *out[k].shape).clone()

    out["src_images_bs3hw"] = rep("image_b3hw")
    out["src_K_bs44"] = rep("K_b44")
    out["src_world_T_cam_bs44"] = rep("world_T_cam_b44")
    out["src_cam_T_world_bs44"] = rep("cam_T_world_b44")
    out["src_depth_bs1hw"] = rep("depth_b1hw")
    out = scale_scene(out, s)
    out["ambiguous_scale"] = torch.tensor(float(s))
    return out


@dataclass
class AugmentConfig:
    flip_prob: float = 0.5
    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.2  # fraction of the colour circle, as torchvision's ColorJitter (max 0.5)
    camera: CameraRealismConfig = field(default_factory=CameraRealismConfig)
    prior_failure: PriorFailureConfig = field(default_factory=PriorFailureConfig)
    ambiguous: AmbiguousTupleConfig = field(default_factory=AmbiguousTupleConfig)
    scene_scale: SceneScaleConfig = field(default_factory=SceneScaleConfig)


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


# --------------------------------------------------------------------------------------------- camera realism


def _log_uniform(gen: torch.Generator, lo: float, hi: float) -> float:
    return float(math.exp(_uniform(gen, math.log(lo), math.log(hi))))


def _chance(gen: torch.Generator, p: float) -> bool:
    return p > 0 and torch.rand((), generator=gen).item() < p


def image_motion_direction(K_44: torch.Tensor, world_T_cam_44: torch.Tensor, other_world_T_cam_44: torch.Tensor,
                           depth: float) -> tuple[float, float]:
    """Image-space motion (du, dv) at the principal point of a camera moving towards ``other``: where
    the point ``depth`` metres along its optical axis appears in the other camera, minus where it is
    in this one (pixels)."""
    K = K_44.double()
    X = world_T_cam_44.double() @ torch.tensor([0.0, 0.0, float(depth), 1.0], dtype=torch.float64)
    q = torch.linalg.inv(other_world_T_cam_44.double()) @ X
    if q[2] <= 1e-6:
        return 0.0, 0.0
    u = K[0, 0] * q[0] / q[2] + K[0, 2]
    v = K[1, 1] * q[1] / q[2] + K[1, 2]
    return float(u - K[0, 2]), float(v - K[1, 2])


def motion_blur(img_3hw: torch.Tensor, du: float, dv: float, length_px: float) -> torch.Tensor:
    """Linear motion blur of ``length_px`` pixels along the image direction (du, dv) (y down)."""
    from kornia.filters import motion_blur as kmb

    k = max(3, 2 * int(round(length_px / 2)) + 1)
    angle = math.degrees(math.atan2(-dv, du))  # kornia: degrees anti-clockwise on screen
    return kmb(img_3hw[None], k, angle, 0.0, border_type="replicate")[0]


def jpeg_recompress(img_3hw: torch.Tensor, quality: int) -> torch.Tensor:
    """Encode as JPEG at ``quality`` and decode again (PIL, in memory)."""
    import io

    import numpy as np
    from PIL import Image

    a = (img_3hw.clamp(0, 1).permute(1, 2, 0).numpy() * 255.0 + 0.5).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, format="JPEG", quality=int(quality))
    buf.seek(0)
    b = np.asarray(Image.open(buf).convert("RGB"), dtype=np.float32) / 255.0
    return torch.from_numpy(b).permute(2, 0, 1).to(img_3hw.dtype)


def camera_realism(img_3hw: torch.Tensor, cfg: CameraRealismConfig, gen: torch.Generator, K_44: torch.Tensor | None = None,
                   motion_uv: tuple[float, float] | None = None) -> torch.Tensor:
    """One frame through a simulated camera: exposure / white balance, motion blur along ``motion_uv``
    (a random direction when None or zero), vignetting around K's principal point, shot + read noise,
    JPEG re-compression. Each with its probability in ``cfg``; output in [0, 1]."""
    x = img_3hw
    h, w = x.shape[-2:]
    if _chance(gen, cfg.exposure_prob):
        x = x * 2.0 ** _uniform(gen, -cfg.exposure_stops, cfg.exposure_stops)
    if _chance(gen, cfg.white_balance_prob):
        g = torch.tensor([math.exp(_uniform(gen, -cfg.white_balance, cfg.white_balance)), 1.0,
                          math.exp(_uniform(gen, -cfg.white_balance, cfg.white_balance))], dtype=x.dtype)
        x = x * g.view(3, 1, 1)
    x = x.clamp(0, 1)
    if _chance(gen, cfg.motion_blur_prob):
        length = _uniform(gen, *cfg.motion_blur_px)
        du, dv = motion_uv if motion_uv is not None else (0.0, 0.0)
        if du * du + dv * dv < 1e-12:
            a = _uniform(gen, 0.0, 2.0 * math.pi)
            du, dv = math.cos(a), math.sin(a)
        x = motion_blur(x, du, dv, length)
    if _chance(gen, cfg.vignetting_prob):
        cx, cy = ((float(K_44[0, 2]), float(K_44[1, 2])) if K_44 is not None else ((w - 1) / 2, (h - 1) / 2))
        u = (torch.arange(w, dtype=x.dtype) - cx) / ((w - 1) / 2)
        v = (torch.arange(h, dtype=x.dtype) - cy) / ((h - 1) / 2)
        r2 = (u[None, :] ** 2 + v[:, None] ** 2) / 2.0  # 1 in the corners of a centred camera
        x = x * (1.0 - _uniform(gen, 0.0, cfg.vignetting) * r2).clamp(min=0)[None]
    if _chance(gen, cfg.noise_prob):
        a, b = _uniform(gen, 0.0, cfg.shot_noise), _uniform(gen, 0.0, cfg.read_noise)
        std = torch.sqrt(a * x.clamp(min=0) + b * b)
        x = x + std * torch.randn(x.shape, generator=gen, dtype=x.dtype)
    x = x.clamp(0, 1)
    if _chance(gen, cfg.jpeg_prob):
        lo, hi = cfg.jpeg_quality
        x = jpeg_recompress(x, int(torch.randint(int(lo), int(hi) + 1, (), generator=gen)))
    return x


def _nearest_other(poses_n44: torch.Tensor, i: int) -> int:
    c = poses_n44[:, :3, 3]
    d = (c - c[i]).norm(dim=-1)
    d[i] = float("inf")
    return int(torch.argmin(d))


def tuple_camera_realism(sample: dict, cfg: CameraRealismConfig, gen: torch.Generator) -> dict:
    """:func:`camera_realism` on the keyframe and every source image of an unbatched sample, each
    blurred along its motion towards the nearest other camera of the tuple (at the keyframe's median
    GT depth, 2 m without one)."""
    out = dict(sample)
    imgs = [sample["image_b3hw"]] + list(sample["src_images_bs3hw"])
    posed = all(k in sample for k in ("world_T_cam_b44", "src_world_T_cam_bs44", "K_b44", "src_K_bs44"))
    Ks = [sample.get("K_b44")] * len(imgs)
    if posed:  # (without poses, e.g. a bare image pair: blur in a random direction)
        poses = torch.cat([sample["world_T_cam_b44"][None], sample["src_world_T_cam_bs44"]]).double()
        Ks = list(torch.cat([sample["K_b44"][None], sample["src_K_bs44"]]))
    d = sample.get("depth_b1hw")
    z = 2.0
    if d is not None and torch.isfinite(d).any():
        z = float(d[torch.isfinite(d)].median())
    res = []
    for i, im in enumerate(imgs):
        uv = image_motion_direction(Ks[i], poses[i], poses[_nearest_other(poses, i)], z) if posed and len(imgs) > 1 else None
        res.append(camera_realism(im, cfg, gen, Ks[i], uv))
    out["image_b3hw"] = res[0]
    out["src_images_bs3hw"] = torch.stack(res[1:])
    return out


# --------------------------------------------------------------------------------------------- prior failures


def _random_box(gen: torch.Generator, h: int, w: int, size: tuple[float, float]) -> tuple[int, int, int, int]:
    bh = max(1, int(round(_uniform(gen, *size) * h)))
    bw = max(1, int(round(_uniform(gen, *size) * w)))
    y0 = int(torch.randint(0, h - bh + 1, (), generator=gen))
    x0 = int(torch.randint(0, w - bw + 1, (), generator=gen))
    return y0, y0 + bh, x0, x0 + bw


def prior_failure(sample: dict, cfg: PriorFailureConfig, gen: torch.Generator) -> dict:
    """Perturb the keyframe's prior maps (``prior_depth_b1hw``, ``prior_normals_b3hw``,
    ``prior_confidence_b2hw``) as real priors fail; see the module doc. ``prior_failure`` in the
    result names what was done (a tensor of 4 flags: scale, regions, blur, missing)."""
    from monoprior.geometry import normals_from_depth
    from monoprior.priors.fastdepth import gaussian_blur

    out = dict(sample)
    if "prior_depth_b1hw" not in out:
        return out
    depth = out["prior_depth_b1hw"].clone()
    normals = out["prior_normals_b3hw"].clone() if out.get("prior_normals_b3hw") is not None else None
    conf = out["prior_confidence_b2hw"].clone() if out.get("prior_confidence_b2hw") is not None else None
    h, w = depth.shape[-2:]
    valid = depth > 0
    flags = [False] * 4
    recompute = torch.zeros_like(valid)  # where normals must follow a changed depth
    if _chance(gen, cfg.scale_prob):
        depth = depth * _log_uniform(gen, *cfg.scale_range)  # about the camera centre: normals unchanged
        flags[0] = True
    if _chance(gen, cfg.region_prob):
        lo, hi = cfg.regions
        for _ in range(int(torch.randint(int(lo), int(hi) + 1, (), generator=gen))):
            y0, y1, x0, x1 = _random_box(gen, h, w, cfg.region_size)
            f = _log_uniform(gen, *cfg.scale_range)
            reg = depth[..., y0:y1, x0:x1]
            v = reg > 0
            if _chance(gen, 0.5) and v.any():  # a wrong plane: the region flattened at a wrong depth
                reg[v] = float(reg[v].median()) * f
                recompute[..., y0:y1, x0:x1] = True
            else:  # the region at a wrong distance (its shape kept)
                reg.mul_(f)
        flags[1] = True
    if _chance(gen, cfg.blur_prob):
        sigma = _uniform(gen, *cfg.blur_sigma)
        vf = valid.to(depth.dtype)
        num = gaussian_blur((depth * vf)[None], sigma)[0]
        den = gaussian_blur(vf[None], sigma)[0]
        depth = torch.where(valid, num / den.clamp(min=1e-6), torch.zeros_like(depth))
        recompute |= valid
        flags[2] = True
    if normals is not None and bool(recompute.any()) and "K_b44" in out:
        n = normals_from_depth(gaussian_blur(depth[None], 1.0), out["K_b44"][None].to(depth.dtype), exact=True)[0]
        m = recompute & valid
        normals = torch.where(m, n, normals)
    if _chance(gen, cfg.missing_prob):
        lo, hi = cfg.missing_regions
        for _ in range(int(torch.randint(int(lo), int(hi) + 1, (), generator=gen))):
            y0, y1, x0, x1 = _random_box(gen, h, w, cfg.region_size)
            depth[..., y0:y1, x0:x1] = 0.0
            if normals is not None:
                normals[..., y0:y1, x0:x1] = 0.0
            if conf is not None:
                conf[..., y0:y1, x0:x1] = 0.0
        flags[3] = True
    out["prior_depth_b1hw"] = depth
    if normals is not None:
        out["prior_normals_b3hw"] = normals
    if conf is not None:
        out["prior_confidence_b2hw"] = conf
    out["prior_failure"] = torch.tensor(flags)
    return out


def augment_sample(sample: dict, cfg: AugmentConfig, gen: torch.Generator) -> dict:
    """The training augmentation of one unbatched sample: SimpleRecon's per-frame colour jitter of
    the keyframe and each source image, camera realism per frame, prior failures on a share of the
    tuples (when the sample has prior maps), then a flip of the whole tuple with probability
    ``flip_prob``. Every sample gets a ``prior_failure`` entry (4 flags) when it has prior maps, so
    batches collate."""
    out = dict(sample)
    ambiguous = cfg.ambiguous.prob > 0 and _chance(gen, cfg.ambiguous.prob)
    # every sample gets the entry (1 = not ambiguous), so batches collate
    out = ambiguous_tuple(out, cfg.ambiguous, gen) if ambiguous else {**out, "ambiguous_scale": torch.tensor(1.0)}
    scale = 1.0
    if not ambiguous and cfg.scene_scale.prob > 0 and _chance(gen, cfg.scene_scale.prob):
        scale = _log_uniform(gen, *cfg.scene_scale.scale_range)
        out = scale_scene(out, scale)
    out["scene_scale"] = torch.tensor(float(scale))  # every sample has it, so batches collate
    out["image_b3hw"] = color_jitter(out["image_b3hw"], cfg, gen)
    out["src_images_bs3hw"] = torch.stack([color_jitter(im, cfg, gen) for im in out["src_images_bs3hw"]])
    out = tuple_camera_realism(out, cfg.camera, gen)
    if "prior_depth_b1hw" in out:
        if not ambiguous and _chance(gen, cfg.prior_failure.prob):
            out = prior_failure(out, cfg.prior_failure, gen)
        else:
            out["prior_failure"] = torch.zeros(4, dtype=torch.bool)
    if cfg.flip_prob > 0 and torch.rand((), generator=gen).item() < cfg.flip_prob:
        out = flip_sample(out)
    return out
