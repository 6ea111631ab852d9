"""``depth_anything_v2``: metric Depth Anything V2 through ``transformers``, from a local folder.

``weights`` is a folder written by ``save_pretrained`` (``config.json`` + ``model.safetensors``),
e.g. a local copy of ``depth-anything/Depth-Anything-V2-Metric-Indoor-Small-hf``. It is loaded with
``DepthAnythingForDepthEstimation.from_pretrained(folder, local_files_only=True)``: nothing is
downloaded. Only the **metric** variant is accepted (``config.depth_estimation_type == "metric"``;
the relative variant predicts affine-invariant disparity, not metres).

Pre-processing is done in torch (the transformers image processors want torchvision), following the
DPT processor's "keep aspect ratio, multiple of 14" rule: both sides are scaled by whichever of
``input_size / H`` and ``input_size / W`` is closer to 1, then rounded to a multiple of 14 (bicubic,
antialiased, clamped to [0, 1]); ImageNet mean/std normalisation. ``predicted_depth`` (metres,
``(0, max_depth]``) is resized bilinearly back to the frame. Normals are derived from the depth at
the network resolution (:func:`~.fastdepth.depth_to_prior_output`); confidence channels are zeros.

Depth Anything V2 metric models apply no focal-length correction: their scale is that of their
training cameras (Hypersim for the indoor model), so expect a scale error on other cameras.
"""

from __future__ import annotations

import warnings

import torch
import torch.nn.functional as F

from ..io.errors import InputError
from .base import MonoPrior, file_digest, require_weights
from .fastdepth import depth_to_prior_output

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def multiple_of_14_size(h: int, w: int, input_size: int = 518, multiple: int = 14) -> tuple[int, int]:
    """Network input size (height, width) for an ``h x w`` frame (DPT keep-aspect-ratio rule)."""
    sh, sw = input_size / h, input_size / w
    s = sw if abs(1 - sw) < abs(1 - sh) else sh
    nh = max(multiple, int(round(h * s / multiple)) * multiple)
    nw = max(multiple, int(round(w * s / multiple)) * multiple)
    return nh, nw


class DepthAnythingV2Prior(MonoPrior):
    name = "depth_anything_v2"
    needs_weights = True

    def __init__(self, weights=None, device="cpu", input_size: int = 518, normal_sigma: float = 1.5,
                 allow_relative: bool = False):
        super().__init__(device)
        path = require_weights(self.name, weights)
        if not path.is_dir() or not (path / "config.json").is_file():
            raise InputError(path, "expected a transformers model folder with config.json (save_pretrained layout)")
        try:
            from transformers import AutoModelForDepthEstimation
        except ImportError as e:  # pragma: no cover - optional dependency
            raise InputError(None, "prior 'depth_anything_v2' needs the transformers package") from e
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                model = AutoModelForDepthEstimation.from_pretrained(str(path), local_files_only=True)
        except Exception as e:
            raise InputError(path, f"cannot load the Depth Anything model ({type(e).__name__}: {e})") from None
        cfg = model.config
        if getattr(cfg, "model_type", None) != "depth_anything":
            raise InputError(path, f"model type is {getattr(cfg, 'model_type', None)!r}, not 'depth_anything'")
        if getattr(cfg, "depth_estimation_type", "relative") != "metric" and not allow_relative:
            raise InputError(path, "this is a relative (disparity) Depth Anything model; the prior needs the "
                                   "metric variant (config depth_estimation_type='metric')")
        self.model = model.to(self.device).eval()
        self.max_depth = float(getattr(cfg, "max_depth", 0) or 0)
        self.patch = int(getattr(cfg, "patch_size", 14))
        self.input_size = input_size
        self.normal_sigma = normal_sigma
        self.weights_id = file_digest(path)
        self._mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
        self._std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)

    def modules(self):
        return [self.model]

    def network_input(self, image_b3hw: torch.Tensor) -> torch.Tensor:
        h, w = image_b3hw.shape[-2:]
        nh, nw = multiple_of_14_size(h, w, self.input_size, self.patch)
        x = F.interpolate(image_b3hw, size=(nh, nw), mode="bicubic", align_corners=False,
                          antialias=image_b3hw.device.type in ("cpu", "cuda")).clamp(0.0, 1.0)
        return (x - self._mean.to(x)) / self._std.to(x)

    def depth_network_res(self, image_b3hw: torch.Tensor) -> torch.Tensor:
        x = self.network_input(image_b3hw)
        d = self.model(pixel_values=x).predicted_depth
        if d.ndim == 3:
            d = d[:, None]
        return d.clamp(min=0.0)

    def _predict(self, image_b3hw, K_b44):
        d = self.depth_network_res(image_b3hw)
        return depth_to_prior_output(d, K_b44, image_b3hw.shape[-2:], self.normal_sigma)
