"""Run a full-integer (int8/uint8) TFLite graph as a ``torch.nn.Module`` (batched, any device).

The graph is rebuilt from :func:`monoprior.io.tflite.read_tflite`'s operator list. Activations are
carried as float tensors holding the centred quantised values ``q - zero_point`` (NCHW; padding with
zeros is then padding with the zero point, so symmetric PAD ops fold into the convolutions), and each
operator reproduces TFLite's integer arithmetic in floating point:

* ``CONV_2D`` / ``DEPTHWISE_CONV_2D``: the int32 accumulator ``sum (q_x - zp_x) q_w + q_bias`` is
  computed exactly (integers below 2^24 are exact in float32; a layer whose bound exceeds that, and
  every layer on CUDA, where cuDNN may use TF32 or inexact fast algorithms, accumulates in
  float64; a huge bias is added in float64), converted to float32, multiplied by the per-channel
  float32 scale ``s_x s_w[c] / s_y`` (computed in float32), rounded half to even, offset by ``zp_y``
  and clamped to the fused activation's quantised range. This is XNNPACK's "fp32" requantisation,
  which the default ``ai_edge_litert`` interpreter uses on the CPU; the result is bit-identical to it
  on FastDepth (tests/test_priors_fastdepth.py). TFLite's reference kernels (``BUILTIN_REF``, 31-bit
  fixed-point multipliers) round differently and disagree with XNNPACK itself by up to ~4 output
  steps on FastDepth.
* ``ADD``: ``round((s_1 (q_1 - zp_1) + s_2 (q_2 - zp_2)) / s_y) + zp_y``, clamped.
* ``PAD`` pads with the zero point (real zero); ``RESIZE_NEAREST_NEIGHBOR`` (no align-corners, no
  half-pixel centres) is ``src = floor(dst * in / out)``, torch's ``nearest``; ``QUANTIZE`` requantises.

With ``quantized=False`` the same graph runs in plain float on dequantised weights (no rounding).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..io.errors import InputError
from ..io.tflite import TFLiteModel, TFLiteTensor

SUPPORTED_OPS = ("QUANTIZE", "DEQUANTIZE", "PAD", "CONV_2D", "DEPTHWISE_CONV_2D", "ADD",
                 "RESIZE_NEAREST_NEIGHBOR", "RELU", "RELU6")

_EXACT_F32 = float(2 ** 24)


def _qparams(t: TFLiteTensor) -> tuple[float, int]:
    if t.quantization is None:
        return 1.0, 0
    return t.quantization.scale, t.quantization.zero_point


def _int_range(dtype: str) -> tuple[int, int]:
    return {"int8": (-128, 127), "uint8": (0, 255), "int16": (-32768, 32767)}.get(dtype, (-(2 ** 31), 2 ** 31 - 1))


def _act_range(act: str, t: TFLiteTensor) -> tuple[float, float]:
    """Quantised clamp range of a fused activation (TFLite CalculateActivationRangeQuantized)."""
    lo, hi = _int_range(t.dtype)
    s, zp = _qparams(t)
    q = lambda x: zp + int(round(x / s))  # noqa: E731
    if act == "RELU":
        lo = max(lo, q(0.0))
    elif act == "RELU6":
        lo, hi = max(lo, q(0.0)), min(hi, q(6.0))
    elif act == "RELU_N1_TO_1":
        lo, hi = max(lo, q(-1.0)), min(hi, q(1.0))
    elif act not in ("NONE", None):
        raise ValueError(f"unsupported fused activation {act}")
    return float(lo), float(hi)


def _centre(r: tuple[float, float], zp: float) -> tuple[float, float]:
    return r[0] - zp, r[1] - zp


def _real_act(act: str) -> tuple[float, float]:
    return {"RELU": (0.0, math.inf), "RELU6": (0.0, 6.0), "RELU_N1_TO_1": (-1.0, 1.0)}.get(act, (-math.inf, math.inf))


def _same_pad(size: int, k: int, stride: int, dil: int) -> tuple[int, int]:
    out = -(-size // stride)
    total = max((out - 1) * stride + (k - 1) * dil + 1 - size, 0)
    return total // 2, total - total // 2


def _round_half_up(x: torch.Tensor) -> torch.Tensor:
    return torch.floor(x + 0.5)


@dataclass
class _Step:
    op: str
    inputs: tuple[int, ...]
    output: int
    attrs: dict


class TFLiteQuantizedGraph(torch.nn.Module):
    """A TFLite int8 graph as a torch module.

    ``forward(x_bchw)`` takes the graph input's *stored* values (e.g. uint8 pixel values 0..255 as a
    float tensor, NCHW) and returns the graph output's stored values (float, integer-valued in
    quantised mode). Use :attr:`input_quant` / :attr:`output_quant` ((scale, zero point)) to convert.
    """

    def __init__(self, model: TFLiteModel, quantized: bool = True):
        super().__init__()
        self.quantized = quantized
        if len(model.inputs) != 1 or len(model.outputs) != 1:
            raise InputError(model.path, "only single-input, single-output graphs are supported")
        self.input_index, self.output_index = model.inputs[0], model.outputs[0]
        self.input_quant = _qparams(model.tensor(self.input_index))
        self.output_quant = _qparams(model.tensor(self.output_index))
        self.input_shape_nhwc = model.tensor(self.input_index).shape
        self.steps: list[_Step] = []
        for op in model.operators:
            if op.opcode not in SUPPORTED_OPS:
                raise InputError(model.path, f"operator {op.opcode} (op {op.index}) is not supported by the torch port")
            self.steps.append(self._build(model, op))
        self._fuse_pads()

    # -- construction ---------------------------------------------------------------------------
    def _fuse_pads(self) -> None:
        """Fold a symmetric PAD that feeds only a VALID convolution into the convolution's padding
        (padding with the zero point is padding the centred values with 0)."""
        uses: dict[int, int] = {}
        for st in self.steps:
            for i in st.inputs:
                uses[i] = uses.get(i, 0) + 1
        producer = {st.output: st for st in self.steps}
        keep = []
        for st in self.steps:
            if st.op in ("CONV_2D", "DEPTHWISE_CONV_2D") and not st.attrs["same"]:
                p = producer.get(st.inputs[0])
                if p is not None and p.op == "PAD" and uses.get(p.output, 0) == 1 and p.output != self.output_index:
                    l, r, t, b = p.attrs["pad"]
                    if l == r and t == b:
                        st.attrs["padding"] = (t, l)
                        st.inputs = (p.inputs[0],) + st.inputs[1:]
                        p.attrs["fused"] = True
        self.steps = [st for st in self.steps if not st.attrs.get("fused")]

    def _buf(self, name: str, value: torch.Tensor) -> str:
        self.register_buffer(name, value, persistent=False)
        return name

    def _build(self, m: TFLiteModel, op) -> _Step:
        out = m.tensors[op.outputs[0]]
        attrs: dict = {}
        if op.opcode in ("CONV_2D", "DEPTHWISE_CONV_2D"):
            x, w, b = m.tensors[op.inputs[0]], m.tensors[op.inputs[1]], (
                m.tensors[op.inputs[2]] if len(op.inputs) > 2 and op.inputs[2] >= 0 else None)
            if w.data is None:
                raise InputError(m.path, f"op {op.index}: non-constant weights are not supported")
            o = op.options
            wq = torch.from_numpy(w.data.astype("float32"))
            if op.opcode == "CONV_2D":
                wq = wq.permute(0, 3, 1, 2).contiguous()  # OHWI -> OIHW
                groups = 1
                cout = wq.shape[0]
            else:
                wq = wq.permute(3, 0, 1, 2).contiguous()  # 1HW(C*M) -> (C*M)1HW
                cin = x.shape[3]
                groups = cin
                cout = wq.shape[0]
            sx, zx = _qparams(x)
            sy, zy = _qparams(out)
            wquant = w.quantization
            sw = torch.from_numpy(wquant.scales.astype("float64")) if wquant is not None else torch.ones(1, dtype=torch.float64)
            if sw.numel() == 1:
                sw = sw.expand(cout).clone()
            wzp = torch.from_numpy(wquant.zero_points.astype("float32")) if wquant is not None else torch.zeros(1)
            if bool((wzp != 0).any()):
                wzp = wzp.expand(cout) if wzp.numel() == 1 else wzp
                wq = wq - wzp.view(-1, 1, 1, 1)
            bq = torch.from_numpy(b.data.astype("float64")) if b is not None else torch.zeros(cout, dtype=torch.float64)
            # XNNPACK's fp32 requantisation: one float32 scale per channel, computed in float32.
            mult32 = (np.float32(sx) * wquant.scales.astype(np.float32) / np.float32(sy)) if wquant is not None \
                else np.full(cout, np.float32(sx) / np.float32(sy), np.float32)
            mult32 = torch.from_numpy(np.broadcast_to(mult32, (cout,)).astype(np.float32).copy())
            i = op.index
            if self.quantized:
                conv_bound = float((wq.abs().flatten(1).sum(1).double() * 255.0).max())
                bound = float((wq.abs().flatten(1).sum(1).double() * 255.0 + bq.abs()).max())
                attrs.update(
                    w=self._buf(f"w{i}", wq), b=self._buf(f"b{i}", bq.float().view(1, -1, 1, 1)),
                    b64=self._buf(f"b64_{i}", bq.view(1, -1, 1, 1)),
                    mult=self._buf(f"m{i}", mult32.view(1, -1, 1, 1)),
                    zy=float(zy), clamp=_centre(_act_range(o.get("fused_activation_function", "NONE"), out), zy),
                    conv64=conv_bound >= _EXACT_F32, bias64=bound >= _EXACT_F32,
                )
            else:
                wdeq = wq * sw.float().view(-1, 1, 1, 1)
                attrs.update(w=self._buf(f"w{i}", wdeq), b=self._buf(f"b{i}", (bq * sx * sw).float()),
                             clamp=_real_act(o.get("fused_activation_function", "NONE")))
            k = wq.shape[-2:]
            dil = (o.get("dilation_hfactor", 1), o.get("dilation_wfactor", 1))
            attrs.update(stride=(o.get("stride_h", 1), o.get("stride_w", 1)), dilation=dil, groups=groups,
                         same=o.get("padding") == "SAME", k=(int(k[0]), int(k[1])), padding=(0, 0))
        elif op.opcode == "PAD":
            pads = m.tensors[op.inputs[1]].data
            if pads is None or pads.shape != (4, 2) or pads[0].any() or pads[3].any():
                raise InputError(m.path, f"op {op.index}: only spatial constant padding is supported")
            (t, bt), (l, r) = pads[1].tolist(), pads[2].tolist()
            attrs.update(pad=(int(l), int(r), int(t), int(bt)))
        elif op.opcode == "RESIZE_NEAREST_NEIGHBOR":
            if op.options.get("align_corners") or op.options.get("half_pixel_centers"):
                raise InputError(m.path, f"op {op.index}: only plain nearest resizing is supported")
            size = m.tensors[op.inputs[1]].data
            attrs.update(size=(int(size[0]), int(size[1])))
            if _qparams(m.tensors[op.inputs[0]]) != _qparams(out):
                raise InputError(m.path, f"op {op.index}: requantising resize is not supported")
        elif op.opcode == "ADD":
            a, c = m.tensors[op.inputs[0]], m.tensors[op.inputs[1]]
            if a.is_constant or c.is_constant:
                raise InputError(m.path, f"op {op.index}: ADD of a constant is not supported")
            (s1, z1), (s2, z2), (sy, zy) = _qparams(a), _qparams(c), _qparams(out)
            act = op.options.get("fused_activation_function", "NONE")
            attrs.update(s1=s1, s2=s2, sy=sy, zy=zy,
                         clamp=_centre(_act_range(act, out), zy) if self.quantized else _real_act(act))
        elif op.opcode in ("QUANTIZE", "DEQUANTIZE"):
            (si, zi), (so, zo) = _qparams(m.tensors[op.inputs[0]]), _qparams(out)
            if op.opcode == "DEQUANTIZE" or out.dtype in ("float32", "float16"):
                so, zo = 1.0, 0
            lo, hi = _int_range(out.dtype) if out.dtype not in ("float32", "float16") else (-math.inf, math.inf)
            attrs.update(si=si, so=so, zo=zo, clamp=(float(lo), float(hi)))
        elif op.opcode in ("RELU", "RELU6"):
            attrs.update(clamp=_centre(_act_range(op.opcode, out), _qparams(out)[1]) if self.quantized
                         else _real_act(op.opcode))
        return _Step(op.opcode, tuple(op.inputs), op.outputs[0], attrs)

    # -- execution ------------------------------------------------------------------------------
    def _conv(self, x: torch.Tensor, a: dict) -> torch.Tensor:
        """Quantised mode: ``x`` holds centred values ``q - zp`` (so zero padding is zero-point padding)."""
        w = getattr(self, a["w"])
        if a["same"]:
            ph = _same_pad(x.shape[-2], a["k"][0], a["stride"][0], a["dilation"][0])
            pw = _same_pad(x.shape[-1], a["k"][1], a["stride"][1], a["dilation"][1])
            x = F.pad(x, (pw[0], pw[1], ph[0], ph[1]))
        args = (a["stride"], a["padding"], a["dilation"], a["groups"])
        if not self.quantized:
            return F.conv2d(x, w, getattr(self, a["b"]), *args).clamp_(*a["clamp"])
        exact64 = x.device.type in ("cpu", "cuda")
        if exact64 and (a["conv64"] or x.device.type == "cuda"):
            # float32 would not be exact (accumulator bound >= 2^24, or cuDNN's TF32 / Winograd / FFT
            # algorithms): accumulate in float64
            acc = F.conv2d(x.double(), w.double(), None, *args)
            acc = (acc + getattr(self, a["b64"])).float()  # int32 -> float32 conversion
        elif exact64 and a["bias64"]:
            # exact float32 convolution, huge bias (some channels of FastDepth have |q_bias| ~ 2^30):
            # add it in float64 and round once, as int32 accumulation + float conversion does
            acc = F.conv2d(x, w, None, *args)
            acc = (acc.double() + getattr(self, a["b64"])).float()
        else:
            acc = F.conv2d(x, w, getattr(self, a["b"]).view(-1), *args)
        # round half to even (XNNPACK's magic-bias rounding), clamp to the activation range (centred)
        return acc.mul_(getattr(self, a["mult"])).round_().clamp_(*a["clamp"])

    def forward(self, x_bchw: torch.Tensor) -> torch.Tensor:
        s_in, zp_in = self.input_quant
        x = x_bchw.float()
        # quantised mode carries centred values q - zp; float mode carries real values
        vals: dict[int, torch.Tensor] = {self.input_index: (x - zp_in) * (1.0 if self.quantized else s_in)}
        for st in self.steps:
            a = st.attrs
            x = vals[st.inputs[0]]
            if st.op in ("CONV_2D", "DEPTHWISE_CONV_2D"):
                y = self._conv(x, a)
            elif st.op == "PAD":
                y = F.pad(x, a["pad"], value=0.0)
            elif st.op == "RESIZE_NEAREST_NEIGHBOR":
                y = F.interpolate(x, size=a["size"], mode="nearest")
            elif st.op == "ADD":
                x2 = vals[st.inputs[1]]
                if self.quantized:
                    real = x * a["s1"] + x2 * a["s2"]
                    y = _round_half_up(real / a["sy"] + a["zy"]).sub_(a["zy"]).clamp_(*a["clamp"])
                else:
                    y = (x + x2).clamp(*a["clamp"])
            elif st.op in ("QUANTIZE", "DEQUANTIZE"):
                if self.quantized:
                    q = x * a["si"] / a["so"] + a["zo"]
                    if math.isfinite(a["clamp"][0]):
                        q = _round_half_up(q).clamp_(*a["clamp"])
                    y = q - a["zo"]
                else:
                    y = x
            else:  # RELU, RELU6
                y = x.clamp(*a["clamp"])
            vals[st.output] = y
        s_out, zp_out = self.output_quant
        y = vals[self.output_index]
        return y + zp_out if self.quantized else y / s_out + zp_out
