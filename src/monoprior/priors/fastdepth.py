"""FastDepth (MobileNetV1 + NNConv5, NYU-trained, metric) from a full-int8 ``.tflite`` file.

Two priors share the pre- and post-processing:

* ``fastdepth``: the graph rebuilt in ``torch.nn`` (:class:`~.tflite_graph.TFLiteQuantizedGraph`)
  with the weights read from the ``.tflite`` at load time; batched, any device, bit-identical to the
  default TFLite CPU runtime (XNNPACK) on the frames tested;
* ``fastdepth-tflite``: the same file through ``ai_edge_litert``'s interpreter (CPU, one image at a
  time): the checked reference.

Pre-processing: the whole frame is squashed to the network's 224x224 input (bilinear, antialiased),
quantised to uint8 (``round(255 x)``). Output: uint8 ``q``; metres = ``(q - zp) x scale`` (scale about
0.0717 m). Depth is upsampled bilinearly to the frame; pixels whose 224x224 neighbourhood has an
invalid (0) value stay 0. Normals come from the 224x224 depth (after an optional Gaussian blur that
removes the 7 cm quantisation staircase) through :func:`monoprior.geometry.normals_from_depth` (exact form) with
K scaled to 224x224, then are upsampled bilinearly and renormalised. Confidence channels are zeros
(FastDepth has none).
"""

from __future__ import annotations

import warnings

import kornia
import numpy as np
import torch
import torch.nn.functional as F

from ..geometry import normals_from_depth, resize_intrinsics, unit_vectors
from ..io.errors import InputError
from ..io.tflite import read_tflite
from .base import MonoPrior, PriorOutput, file_digest, require_weights
from .tflite_graph import TFLiteQuantizedGraph


def squash_to_uint8(image_b3hw: torch.Tensor, size_hw: tuple[int, int]) -> torch.Tensor:
    """Resize the whole frame to ``size_hw`` (bilinear, antialiased) and quantise to 0..255 (float)."""
    x = F.interpolate(image_b3hw, size=size_hw, mode="bilinear", align_corners=False,
                      antialias=image_b3hw.device.type in ("cpu", "cuda"))
    return torch.round(x.clamp(0.0, 1.0) * 255.0)


def gaussian_blur(depth_b1hw: torch.Tensor, sigma: float) -> torch.Tensor:
    """Gaussian blur of radius ``round(3 sigma)`` (at least 1) with replicate padding
    (``kornia.filters.gaussian_blur2d``, separable)."""
    k = 2 * max(1, int(round(3 * sigma))) + 1
    return kornia.filters.gaussian_blur2d(depth_b1hw, (k, k), (float(sigma), float(sigma)), border_type="replicate")


def depth_to_prior_output(depth_small_b1hw: torch.Tensor, K_b44: torch.Tensor, out_hw: tuple[int, int],
                          normal_sigma: float = 1.0) -> PriorOutput:
    """Shared post-processing of a low-resolution metric depth map (0 = invalid) to a frame-sized
    :class:`PriorOutput`: bilinear depth, normals from the (blurred) small depth, zero confidence.

    ``K_b44`` are the intrinsics of the frame (size ``out_hw``)."""
    b, _, h, w = depth_small_b1hw.shape
    H, W = out_hw
    valid = (depth_small_b1hw > 0).float()
    depth = F.interpolate(depth_small_b1hw, size=(H, W), mode="bilinear", align_corners=False)
    valid_up = F.interpolate(valid, size=(H, W), mode="bilinear", align_corners=False)
    depth = torch.where(valid_up > 0.999, depth, torch.zeros_like(depth))
    K_small = resize_intrinsics(K_b44, (W, H), (w, h))
    d_n = gaussian_blur(depth_small_b1hw, normal_sigma) if normal_sigma > 0 else depth_small_b1hw
    n_small = normals_from_depth(d_n, K_small, exact=True)
    n_small = n_small * valid
    n = unit_vectors(F.interpolate(n_small, size=(H, W), mode="bilinear", align_corners=False))
    n = n * (depth > 0)
    conf = torch.zeros(b, 2, H, W, device=depth.device, dtype=depth.dtype)
    return PriorOutput(depth, n, conf)


class FastDepthPrior(MonoPrior):
    """FastDepth rebuilt in torch from the ``.tflite`` file at ``weights``."""

    name = "fastdepth"
    needs_weights = True

    def __init__(self, weights=None, device="cpu", normal_sigma: float = 3.0, quantized: bool = True):
        super().__init__(device)
        path = require_weights(self.name, weights)
        model = read_tflite(path)
        self.net = TFLiteQuantizedGraph(model, quantized=quantized).to(self.device).eval()
        shape = self.net.input_shape_nhwc
        if len(shape) != 4 or shape[3] != 3:
            raise InputError(path, f"expected an NHWC RGB input, got shape {shape}")
        self.input_hw = (int(shape[1]), int(shape[2]))
        self.out_scale, self.out_zp = self.net.output_quant
        self.in_scale, self.in_zp = self.net.input_quant
        if abs(self.in_scale - 1 / 255) > 1e-6 or self.in_zp != 0:
            raise InputError(path, f"expected a uint8 image input (scale 1/255, zero point 0), got "
                                   f"{self.in_scale}, {self.in_zp}")
        self.normal_sigma = normal_sigma
        self.weights_id = file_digest(path) + ("" if quantized else "-float")

    def modules(self):
        return [self.net]

    def raw_output(self, image_b3hw: torch.Tensor) -> torch.Tensor:
        """The network's stored uint8 output values (B, 1, 224, 224) as float."""
        x = squash_to_uint8(image_b3hw.to(self.device, torch.float32), self.input_hw)
        with torch.no_grad():
            return self.net(x)

    def depth_small(self, image_b3hw: torch.Tensor) -> torch.Tensor:
        q = self.raw_output(image_b3hw)
        return ((q - self.out_zp) * self.out_scale).clamp(min=0.0)

    def _predict(self, image_b3hw, K_b44):
        return depth_to_prior_output(self.depth_small(image_b3hw), K_b44, image_b3hw.shape[-2:], self.normal_sigma)


class FastDepthTFLitePrior(MonoPrior):
    """The same FastDepth file run by the TFLite runtime (``ai_edge_litert``): the reference."""

    name = "fastdepth-tflite"
    needs_weights = True

    def __init__(self, weights=None, device="cpu", normal_sigma: float = 3.0, num_threads: int = 1,
                 op_resolver: str = "auto"):
        super().__init__(device)
        path = require_weights(self.name, weights)
        read_tflite(path)  # one-line InputError for a bad file before the runtime sees it
        try:
            from ai_edge_litert.interpreter import Interpreter, OpResolverType
        except ImportError as e:  # pragma: no cover - optional dependency
            raise InputError(None, "prior 'fastdepth-tflite' needs the ai-edge-litert package") from e
        resolver = {"auto": OpResolverType.AUTO, "builtin": OpResolverType.BUILTIN,
                    "reference": OpResolverType.BUILTIN_REF}[op_resolver]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.interp = Interpreter(model_path=str(path), num_threads=num_threads,
                                      experimental_op_resolver_type=resolver)
        self.interp.allocate_tensors()
        inp = self.interp.get_input_details()[0]
        out = self.interp.get_output_details()[0]
        self._in, self._out = inp["index"], out["index"]
        self.input_hw = (int(inp["shape"][1]), int(inp["shape"][2]))
        self.out_scale, self.out_zp = float(out["quantization"][0]), int(out["quantization"][1])
        self.normal_sigma = normal_sigma
        self.weights_id = file_digest(path)

    def raw_output(self, image_b3hw: torch.Tensor) -> torch.Tensor:
        x = squash_to_uint8(image_b3hw.detach().cpu().float(), self.input_hw)
        outs = []
        for i in range(x.shape[0]):
            a = x[i].permute(1, 2, 0).numpy().astype(np.uint8)[None]
            self.interp.set_tensor(self._in, a)
            self.interp.invoke()
            outs.append(torch.from_numpy(self.interp.get_tensor(self._out)[0, ..., 0].astype(np.float32)))
        return torch.stack(outs)[:, None].to(self.device)

    def depth_small(self, image_b3hw: torch.Tensor) -> torch.Tensor:
        return ((self.raw_output(image_b3hw) - self.out_zp) * self.out_scale).clamp(min=0.0)

    def _predict(self, image_b3hw, K_b44):
        return depth_to_prior_output(self.depth_small(image_b3hw), K_b44, image_b3hw.shape[-2:], self.normal_sigma)

