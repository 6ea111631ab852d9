"""``metric3d``: Metric3Dv2 (YvanYin/Metric3D) through ``torch.hub`` from a local clone, offline.

Loading (:func:`load_metric3d`):
``torch.hub.load(repo_dir, "metric3d_vit_small", source="local", pretrain=False)`` builds the
network from the clone (which needs ``mmengine`` or ``mmcv`` for its config files), then the local
checkpoint (``metric_depth_vit_small_800k.pth``; its ``model_state_dict``) is loaded with key
checking: missing keys raise :class:`InputError` (hubconf itself uses ``strict=False`` and would hide
them), unexpected keys warn. The loaded missing/unexpected key lists are kept in
``prior.load_report``.

CPU path: ``RAFTDepthNormalDPTDecoder5`` builds its log-spaced depth-bin anchors lazily with
``torch.linspace(..., device="cuda")`` on the first forward, and keeps them for the first batch
size only. :func:`patch_depth_anchors` replaces ``get_bins`` on every such module with a
device-aware version and (re)registers ``depth_expectation_anchor`` on the input's device for the
current batch size before each call, so the model runs on the CPU (or any device) without editing
the clone.

Pre/post-processing (docs/method.md §2.1), batched, in torch:

1. keep-ratio resize to fit (616, 1064): ``s = min(616 / h, 1064 / w)``, size ``(int(h s), int(w s))``
   (bilinear); pad symmetrically (``pad // 2`` before) with the mean colour;
2. normalise ``(255 rgb - mean) / std``, mean (123.675, 116.28, 103.53), std (58.395, 57.12, 57.375);
3. ``pred_depth, confidence, output_dict = model.inference({"input": x})``;
4. un-pad, resize bilinearly to the frame, metric depth ``= pred * fx s / 1000`` (canonical focal
   1000), clamped to [0, 300];
5. normals ``output_dict["prediction_normal"][:, :3]`` (un-padded, resized, renormalised). Metric3D's
   normals are camera-frame and face the camera (its sky target is (0, 0, -1)), which is the project
   convention, so ``normal_sign=+1``; a warning is issued if most pixels face away, which would mean
   the convention assumption is wrong for the checkpoint used. ``[:, 3]`` is kappa
   ``= elu(x) + 1.01 > 0.01`` (not >= 1.01: elu >= -1): confidence channel 1 =
   ``log kappa``; channel 0 = ``tanh(confidence)``.

Focal length matters (it sets the metric scale), so ``K_b44`` must be the frame's own intrinsics.
"""

from __future__ import annotations

import math
import types
import warnings
from pathlib import Path

import torch
import torch.nn.functional as F

from ..geometry import unit_vectors
from ..io.errors import InputError
from .base import MonoPrior, PriorOutput, file_digest

INPUT_SIZE_HW = (616, 1064)
PAD_MEAN = (123.675, 116.28, 103.53)
PAD_STD = (58.395, 57.12, 57.375)
CANONICAL_FOCAL = 1000.0
VARIANTS = ("metric3d_vit_small", "metric3d_vit_large", "metric3d_vit_giant2")


# ------------------------------------------------------------------------------------------------
# Loading


def _device_aware_get_bins(self, bins_num):
    dev = getattr(self, "_monoprior_device", None) or next(self.parameters()).device
    return torch.exp(torch.linspace(math.log(self.min_val), math.log(self.max_val), bins_num, device=dev))


def patch_depth_anchors(model: torch.nn.Module, batch: int | None = None, device=None) -> int:
    """Make Metric3D's RAFT decoder device-agnostic (see the module docstring).

    Every submodule with ``get_bins`` and ``num_depth_regressor_anchor`` gets a device-aware
    ``get_bins``; with ``batch`` given, its ``depth_expectation_anchor`` buffer is registered for that
    batch size on ``device``. Returns the number of modules patched.
    """
    n = 0
    for m in model.modules():
        if hasattr(m, "get_bins") and hasattr(m, "num_depth_regressor_anchor"):
            m.get_bins = types.MethodType(_device_aware_get_bins, m)
            if batch is not None:
                m._monoprior_device = torch.device(device) if device is not None else None
                bins = m.get_bins(m.num_depth_regressor_anchor)
                m.register_buffer("depth_expectation_anchor", bins.unsqueeze(0).repeat(batch, 1), persistent=False)
            n += 1
    return n


def load_metric3d(repo_dir, checkpoint, variant: str = "metric3d_vit_small", allow_missing: bool = False):
    """Build Metric3D from a local clone and load a local checkpoint with key checking.

    Returns ``(model, report)`` with ``report = {"missing": [...], "unexpected": [...]}``.
    """
    repo_dir, checkpoint = Path(repo_dir).expanduser(), Path(checkpoint).expanduser()
    if not (repo_dir / "hubconf.py").is_file():
        raise InputError(repo_dir, "not a Metric3D clone (no hubconf.py); clone YvanYin/Metric3D there")
    if not checkpoint.is_file():
        raise InputError(checkpoint, "Metric3D checkpoint not found")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            model = torch.hub.load(str(repo_dir), variant, source="local", pretrain=False)
    except ImportError as e:
        raise InputError(repo_dir, f"the Metric3D clone cannot be imported ({e}); it needs mmengine or mmcv") from None
    except RuntimeError as e:
        if "cuda" in str(e).lower():
            raise InputError(repo_dir, f"building {variant} needs CUDA ({e})") from None
        raise
    except AttributeError as e:
        raise InputError(repo_dir, f"hubconf.py has no entry point {variant!r} ({e})") from None
    try:
        ckpt = torch.load(str(checkpoint), map_location="cpu", weights_only=True)
    except Exception as e:
        raise InputError(checkpoint, f"cannot read the checkpoint ({type(e).__name__}: {e})") from None
    state = ckpt.get("model_state_dict", ckpt) if isinstance(ckpt, dict) else None
    if not isinstance(state, dict) or not state:
        raise InputError(checkpoint, "checkpoint holds no state dict (expected a 'model_state_dict' entry)")
    res = model.load_state_dict(state, strict=False)
    report = {"missing": list(res.missing_keys), "unexpected": list(res.unexpected_keys)}
    if report["missing"] and not allow_missing:
        raise InputError(checkpoint, f"{len(report['missing'])} of the model's keys are missing from the "
                                     f"checkpoint (e.g. {report['missing'][:3]}): wrong variant or file")
    if report["unexpected"]:
        warnings.warn(f"{checkpoint}: {len(report['unexpected'])} unexpected checkpoint keys ignored "
                      f"(e.g. {report['unexpected'][:3]})", stacklevel=2)
    patch_depth_anchors(model)
    return model.eval(), report


# ------------------------------------------------------------------------------------------------
# Pre- and post-processing (usable with any network that has Metric3D's ``inference`` interface)


def resize_and_pad(image_b3hw: torch.Tensor, input_hw=INPUT_SIZE_HW):
    """Keep-ratio resize to fit ``input_hw``, pad with the mean colour, normalise.

    Returns ``(x_b3HW, scale, pad)`` with ``pad = (top, bottom, left, right)``.
    """
    h, w = image_b3hw.shape[-2:]
    s = min(input_hw[0] / h, input_hw[1] / w)
    nh, nw = int(h * s), int(w * s)
    rgb = image_b3hw * 255.0
    if (nh, nw) != (h, w):
        rgb = F.interpolate(rgb, size=(nh, nw), mode="bilinear", align_corners=False)
    ph, pw = input_hw[0] - nh, input_hw[1] - nw
    pad = (ph // 2, ph - ph // 2, pw // 2, pw - pw // 2)
    mean = torch.tensor(PAD_MEAN, device=rgb.device, dtype=rgb.dtype).view(1, 3, 1, 1)
    std = torch.tensor(PAD_STD, device=rgb.device, dtype=rgb.dtype).view(1, 3, 1, 1)
    x = (rgb - mean) / std
    # padding with the mean colour is padding the normalised image with 0
    x = F.pad(x, (pad[2], pad[3], pad[0], pad[1]), value=0.0)
    return x, s, pad


def unpad_resize(x_bchw: torch.Tensor, pad, out_hw) -> torch.Tensor:
    t, b, l, r = pad
    H, W = x_bchw.shape[-2:]
    x = x_bchw[..., t:H - b, l:W - r]
    if tuple(x.shape[-2:]) != tuple(out_hw):
        x = F.interpolate(x, size=tuple(out_hw), mode="bilinear", align_corners=False)
    return x


def _as_b1hw(t: torch.Tensor) -> torch.Tensor:
    if t.ndim == 3:
        t = t[:, None]
    if t.ndim != 4:
        raise ValueError(f"unexpected Metric3D output shape {tuple(t.shape)}")
    return t


def metric3d_postprocess(pred_depth, confidence, output_dict, K_b44, scale: float, pad, out_hw,
                         normal_sign: float = 1.0) -> PriorOutput:
    """Turn Metric3D's canonical-space outputs at network resolution into a frame-sized PriorOutput."""
    d = unpad_resize(_as_b1hw(pred_depth).float(), pad, out_hw)
    fx_scaled = K_b44[:, 0, 0].view(-1, 1, 1, 1) * scale
    depth = (d * fx_scaled / CANONICAL_FOCAL).clamp(0.0, 300.0)
    b = depth.shape[0]
    if confidence is not None:
        c0 = torch.tanh(unpad_resize(_as_b1hw(confidence).float(), pad, out_hw))
    else:
        c0 = torch.zeros_like(depth)
    pn = output_dict.get("prediction_normal") if isinstance(output_dict, dict) else None
    if pn is not None:
        pn = unpad_resize(pn.float(), pad, out_hw)
        n = pn[:, :3] * normal_sign
        n = unit_vectors(n)
        kappa = pn[:, 3:4].clamp(min=1e-6)
        c1 = torch.log(kappa)
        _check_normal_sign(n, K_b44)
    else:
        n = torch.zeros(b, 3, *out_hw, device=depth.device, dtype=depth.dtype)
        c1 = torch.zeros_like(depth)
    n = n * (depth > 0)
    return PriorOutput(depth, n, torch.cat([c0, c1], 1))


def _check_normal_sign(n_b3hw: torch.Tensor, K_b44: torch.Tensor) -> None:
    from ..geometry import camera_rays, invert_intrinsics

    h, w = n_b3hw.shape[-2:]
    rays = camera_rays(h, w, invert_intrinsics(K_b44))
    away = ((n_b3hw * rays).sum(1) > 0).float().mean()
    if float(away) > 0.5:
        warnings.warn(f"Metric3D normals: {float(away):.0%} of pixels face away from the camera; the "
                      "checkpoint may use the opposite sign (set normal_sign=-1)", stacklevel=3)


class Metric3DPrior(MonoPrior):
    """Metric3Dv2 prior. ``weights``: the checkpoint (.pth), or a clone folder holding exactly one
    .pth; ``repo``: the clone (defaults to the checkpoint's folder); or pass ``model=`` (any module
    with Metric3D's ``inference`` interface, e.g. a test stand-in) instead of loading."""

    name = "metric3d"
    needs_weights = True

    def __init__(self, weights=None, device="cpu", repo=None, variant: str = "metric3d_vit_small",
                 model: torch.nn.Module | None = None, normal_sign: float = 1.0, allow_missing: bool = False):
        super().__init__(device)
        if variant not in VARIANTS:
            raise InputError(None, f"unknown Metric3D variant {variant!r}; choose one of {', '.join(VARIANTS)}")
        self.variant = variant
        self.normal_sign = float(normal_sign)
        self.load_report = {"missing": [], "unexpected": []}
        if model is None:
            if weights is None:
                raise InputError(None, "prior 'metric3d' needs weights: the checkpoint .pth (and repo=<clone>)")
            ckpt = Path(weights).expanduser()
            if ckpt.is_dir():
                pths = sorted(ckpt.glob("*.pth"))
                if len(pths) != 1:
                    raise InputError(ckpt, f"expected exactly one .pth checkpoint in the folder, found {len(pths)}")
                repo = repo or ckpt
                ckpt = pths[0]
            if repo is None:
                repo = ckpt.parent
            model, self.load_report = load_metric3d(repo, ckpt, variant, allow_missing=allow_missing)
            self.weights_id = f"{variant}-{file_digest(ckpt)}"
        else:
            patch_depth_anchors(model)
            self.weights_id = f"{variant}-custom"
        self.model = model.to(self.device).eval()

    def modules(self):
        return [self.model]

    def _predict(self, image_b3hw, K_b44):
        out_hw = tuple(image_b3hw.shape[-2:])
        x, s, pad = resize_and_pad(image_b3hw)
        patch_depth_anchors(self.model, batch=x.shape[0], device=x.device)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*CUDA.*")  # autocast(device_type="cuda") on CPU
            pred_depth, confidence, output_dict = self.model.inference({"input": x})
        return metric3d_postprocess(pred_depth, confidence, output_dict, K_b44, s, pad, out_hw, self.normal_sign)
