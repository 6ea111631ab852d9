"""A small, generic reader of TensorFlow Lite (``.tflite``) flatbuffers.

It gives everything needed to rebuild a network in another framework (e.g. ``torch.nn``):

* every tensor: name, shape, dtype, quantisation (per-tensor or per-channel scales, zero points,
  quantised dimension) and, for constants, the stored data and its dequantised float32 value
  ``scale * (q - zero_point)`` (per-channel aware);
* the operator list in execution order: opcode name, input and output tensor indices (``-1`` =
  optional input left out), and the builtin options decoded into a plain dict (``stride_h``,
  ``padding`` as ``"SAME"``/``"VALID"``, ``fused_activation_function`` as ``"RELU6"``...).

Parsing uses the ``tflite`` package (the flatbuffer schema compiled to Python). A file that is not a
TFLite model, is truncated or is otherwise inconsistent raises
:class:`monoprior.io.errors.InputError`. Nothing here runs the model; the reference runtime is
``ai_edge_litert.interpreter.Interpreter``.

Layout facts for rebuilding convolutions (TFLite is NHWC):

* ``CONV_2D`` weights are ``(O, kh, kw, I)``: torch wants ``(O, I, kh, kw)`` -> :func:`conv_weight_to_torch`.
* ``DEPTHWISE_CONV_2D`` weights are ``(1, kh, kw, C*M)``: torch wants ``(C*M, 1, kh, kw)``.
* ``FULLY_CONNECTED`` weights are ``(O, I)``, the same as ``torch.nn.Linear``.
* Per-channel weight scales run along ``quantized_dimension`` (0 for conv, 3 for depthwise).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError

__all__ = [
    "TFLiteModel",
    "TFLiteOperator",
    "TFLiteQuantization",
    "TFLiteTensor",
    "conv_weight_to_torch",
    "depthwise_weight_to_torch",
    "read_tflite",
]

# TensorType enum value -> (name, numpy dtype or None when it has no plain numpy equivalent).
_TYPE_NAMES = {
    0: "float32", 1: "float16", 2: "int32", 3: "uint8", 4: "int64", 5: "string", 6: "bool", 7: "int16",
    8: "complex64", 9: "int8", 10: "float64", 11: "complex128", 12: "uint64", 13: "resource",
    14: "variant", 15: "uint32", 16: "uint16", 17: "int4", 18: "bfloat16",
}
_NUMPY_TYPES = {
    "float32": np.float32, "float16": np.float16, "int32": np.int32, "uint8": np.uint8, "int64": np.int64,
    "bool": np.bool_, "int16": np.int16, "complex64": np.complex64, "int8": np.int8, "float64": np.float64,
    "complex128": np.complex128, "uint64": np.uint64, "uint32": np.uint32, "uint16": np.uint16,
}


@dataclass(frozen=True)
class TFLiteQuantization:
    """Affine quantisation of a tensor: ``real = scales[c] * (q - zero_points[c])``.

    ``scales``/``zero_points`` have one entry (per-tensor) or one per index of ``quantized_dimension``.
    ``min``/``max`` are the optional calibration ranges some converters store.
    """

    scales: np.ndarray  # float32 (n,)
    zero_points: np.ndarray  # int64 (n,)
    quantized_dimension: int = 0
    min: np.ndarray | None = None
    max: np.ndarray | None = None

    @property
    def per_channel(self) -> bool:
        return self.scales.size > 1

    @property
    def scale(self) -> float:
        """The per-tensor scale (raises for per-channel quantisation)."""
        if self.per_channel:
            raise ValueError("per-channel quantisation has no single scale")
        return float(self.scales[0])

    @property
    def zero_point(self) -> int:
        if self.per_channel:
            raise ValueError("per-channel quantisation has no single zero point")
        return int(self.zero_points[0])

    def dequantise(self, q: np.ndarray) -> np.ndarray:
        """float32 ``scale * (q - zero_point)``, broadcasting per-channel parameters."""
        q = np.asarray(q)
        if self.per_channel:
            shape = [1] * q.ndim
            dim = self.quantized_dimension
            if not 0 <= dim < q.ndim or q.shape[dim] != self.scales.size:
                raise ValueError(f"per-channel quantisation along dim {dim} does not fit shape {q.shape}")
            shape[dim] = self.scales.size
            s = self.scales.reshape(shape).astype(np.float64)
            z = self.zero_points.reshape(shape).astype(np.float64)
        else:
            s = float(self.scales[0])
            z = float(self.zero_points[0]) if self.zero_points.size else 0.0
        return (s * (q.astype(np.float64) - z)).astype(np.float32)


@dataclass
class TFLiteTensor:
    index: int
    name: str
    shape: tuple[int, ...]
    dtype: str  # one of _TYPE_NAMES' values
    quantization: TFLiteQuantization | None
    buffer: int
    data: np.ndarray | None = field(default=None, repr=False)  # stored values (constants only)
    shape_signature: tuple[int, ...] | None = None  # -1 marks dynamic dims
    is_variable: bool = False
    sparse: bool = False

    @property
    def is_constant(self) -> bool:
        return self.data is not None

    @property
    def is_quantized(self) -> bool:
        return self.quantization is not None and self.dtype in ("int8", "uint8", "int16", "int32", "int4")

    def dequantised(self) -> np.ndarray:
        """The constant's real value as float32 (float data is returned as float32 unchanged)."""
        if self.data is None:
            raise ValueError(f"tensor {self.index} ({self.name!r}) is not a constant")
        if self.is_quantized:
            return self.quantization.dequantise(self.data)
        if self.data.dtype.kind in "fiub":
            return self.data.astype(np.float32)
        raise ValueError(f"tensor {self.index} ({self.name!r}) of type {self.dtype} has no float value")


@dataclass
class TFLiteOperator:
    index: int
    opcode: str  # builtin operator name, e.g. "CONV_2D"; "CUSTOM:<code>" for custom ops
    version: int
    inputs: tuple[int, ...]
    outputs: tuple[int, ...]
    options: dict[str, Any]


@dataclass
class TFLiteModel:
    path: str
    version: int
    description: str
    tensors: list[TFLiteTensor]
    operators: list[TFLiteOperator]
    inputs: tuple[int, ...]
    outputs: tuple[int, ...]
    num_subgraphs: int = 1

    def tensor(self, key: int | str) -> TFLiteTensor:
        """A tensor by index or by exact name."""
        if isinstance(key, (int, np.integer)):
            return self.tensors[int(key)]
        for t in self.tensors:
            if t.name == key:
                return t
        raise KeyError(key)

    def constant(self, key: int | str) -> np.ndarray:
        """Dequantised float32 value of a constant tensor."""
        return self.tensor(key).dequantised()

    def op_inputs(self, op: TFLiteOperator) -> list[TFLiteTensor | None]:
        return [None if i < 0 else self.tensors[i] for i in op.inputs]

    def op_outputs(self, op: TFLiteOperator) -> list[TFLiteTensor]:
        return [self.tensors[i] for i in op.outputs]

    def producers(self) -> dict[int, int]:
        """Tensor index -> index of the operator that writes it."""
        return {t: op.index for op in self.operators for t in op.outputs}

    def conv_layers(self) -> list[dict]:
        """Every CONV_2D / DEPTHWISE_CONV_2D / FULLY_CONNECTED op in execution order, with dequantised
        float32 weights already in torch layout (``weight``: OIHW, depthwise (C*M, 1, kh, kw), linear
        (O, I)), ``bias`` (float32 or None), ``stride`` (h, w), ``dilation``, ``padding``
        ("SAME"/"VALID"), ``groups``, ``activation`` and the input/output tensor indices."""
        layers = []
        for op in self.operators:
            if op.opcode not in ("CONV_2D", "DEPTHWISE_CONV_2D", "FULLY_CONNECTED"):
                continue
            ins = self.op_inputs(op)
            x, w = ins[0], ins[1]
            b = ins[2] if len(ins) > 2 else None
            if w is None or not w.is_constant:
                continue
            wf = w.dequantised()
            if op.opcode == "CONV_2D":
                wt, groups = conv_weight_to_torch(wf), 1
            elif op.opcode == "DEPTHWISE_CONV_2D":
                wt, groups = depthwise_weight_to_torch(wf), int(x.shape[3]) if x is not None and x.shape else wf.shape[3]
            else:
                wt, groups = wf, 1
            o = op.options
            layers.append({
                "op_index": op.index, "opcode": op.opcode, "weight": wt,
                "bias": None if b is None or not b.is_constant else b.dequantised(),
                "stride": (o.get("stride_h", 1), o.get("stride_w", 1)),
                "dilation": (o.get("dilation_hfactor", 1), o.get("dilation_wfactor", 1)),
                "padding": o.get("padding", "VALID"), "groups": groups,
                "activation": o.get("fused_activation_function", "NONE"),
                "input": op.inputs[0], "output": op.outputs[0],
            })
        return layers

    def summary(self) -> str:
        lines = [f"{self.path}: {len(self.operators)} ops, {len(self.tensors)} tensors"]
        for op in self.operators:
            ins = ",".join(str(i) for i in op.inputs)
            outs = ",".join(str(i) for i in op.outputs)
            lines.append(f"{op.index:4d} {op.opcode:<26s} ({ins}) -> ({outs}) {op.options}")
        return "\n".join(lines)


def conv_weight_to_torch(w_ohwi: np.ndarray) -> np.ndarray:
    """TFLite CONV_2D weights (O, kh, kw, I) -> torch (O, I, kh, kw)."""
    return np.ascontiguousarray(np.transpose(w_ohwi, (0, 3, 1, 2)))


def depthwise_weight_to_torch(w_1hwc: np.ndarray) -> np.ndarray:
    """TFLite DEPTHWISE_CONV_2D weights (1, kh, kw, C*M) -> torch (C*M, 1, kh, kw) (groups = C)."""
    return np.ascontiguousarray(np.transpose(w_1hwc, (3, 0, 1, 2)))


# ------------------------------------------------------------------------------------------------
# Parsing

_SKIP_METHOD = re.compile(r"^(GetRootAs|Init$|.*BufferHasIdentifier$)|.*(AsNumpy|Length|IsNone)$")


def _snake(name: str) -> str:
    s = re.sub(r"(?<=[a-z0-9])([A-Z])", r"_\1", name)
    return s.lower()


def _enum_names(enum_cls) -> dict[int, str]:
    return {v: k for k, v in vars(enum_cls).items() if not k.startswith("_") and isinstance(v, int)}


def _decode_options(tfl, union_table, type_value: int, union_enum) -> dict[str, Any]:
    """Decode a builtin-options union table into a dict of plain Python values."""
    if type_value == 0 or union_table is None:
        return {}
    cls_name = _enum_names(union_enum).get(type_value)
    cls = getattr(tfl, cls_name, None) if cls_name else None
    if cls is None or not isinstance(cls, type):
        return {"_unknown_options_type": int(type_value)}
    obj = cls()
    obj.Init(union_table.Bytes, union_table.Pos)
    enums = {
        "padding": _enum_names(tfl.Padding),
        "fused_activation_function": _enum_names(tfl.ActivationFunctionType),
    }
    out: dict[str, Any] = {}
    for meth in sorted(vars(cls)):
        if meth.startswith("_") or _SKIP_METHOD.match(meth):
            continue
        fn = getattr(obj, meth)
        if not callable(fn):
            continue
        key = _snake(meth)
        code = getattr(cls, meth).__code__
        if code.co_argcount == 1:
            val = fn()
            if isinstance(val, bytes):
                val = val.decode("utf-8", "replace")
            elif not isinstance(val, (int, float, bool, str, type(None))):
                continue  # nested tables (rare in builtin options): not needed to rebuild a net
            if key in enums and isinstance(val, int):
                val = enums[key].get(val, val)
            out[key] = val
        elif code.co_argcount == 2 and hasattr(obj, meth + "AsNumpy"):
            arr = getattr(obj, meth + "AsNumpy")()
            out[key] = [] if isinstance(arr, int) else np.asarray(arr).tolist()
    return out


def _read_quantization(T) -> TFLiteQuantization | None:
    q = T.Quantization()
    if q is None or q.ScaleLength() == 0:
        return None
    scales = np.asarray(q.ScaleAsNumpy(), dtype=np.float32).reshape(-1)
    zps = np.asarray(q.ZeroPointAsNumpy(), dtype=np.int64).reshape(-1) if q.ZeroPointLength() else np.zeros(
        scales.size, np.int64)
    if zps.size == 1 and scales.size > 1:
        zps = np.repeat(zps, scales.size)
    if zps.size != scales.size:
        raise ValueError(f"{scales.size} scales but {zps.size} zero points")
    mn = np.asarray(q.MinAsNumpy(), np.float32) if q.MinLength() else None
    mx = np.asarray(q.MaxAsNumpy(), np.float32) if q.MaxLength() else None
    return TFLiteQuantization(scales, zps, int(q.QuantizedDimension()), mn, mx)


def _buffer_bytes(model, buf: bytes, index: int) -> bytes | None:
    if index <= 0 or index >= model.BuffersLength():
        return None
    b = model.Buffers(index)
    if b is None:
        return None
    off, size = int(b.Offset()), int(b.Size())
    if off > 1:  # large models keep buffers after the flatbuffer (offset, size)
        if off + size > len(buf):
            raise ValueError(f"buffer {index} runs past the end of the file")
        return bytes(buf[off:off + size]) if size else None
    if b.DataLength() == 0:
        return None
    return b.DataAsNumpy().tobytes()


def read_tflite(path: str | os.PathLike, subgraph: int = 0) -> TFLiteModel:
    """Parse a ``.tflite`` file (subgraph ``subgraph``, normally the only one).

    Raises :class:`InputError` for a missing, non-TFLite, truncated or inconsistent file.
    """
    import tflite as tfl  # local: keep `import monoprior.io` light

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "TFLite model file not found")
    buf = path.read_bytes()
    if len(buf) < 8 or buf[4:8] != b"TFL3":
        raise InputError(path, "not a TFLite model (missing the TFL3 file identifier)")
    try:
        return _parse(tfl, buf, str(path), subgraph)
    except InputError:
        raise
    except Exception as e:  # flatbuffers raise struct.error/IndexError/... on corrupt data
        raise InputError(path, f"corrupt or truncated TFLite file ({type(e).__name__}: {e})") from None


def _parse(tfl, buf: bytes, path: str, subgraph: int) -> TFLiteModel:
    m = tfl.Model.GetRootAs(buf, 0)
    nsub = m.SubgraphsLength()
    if not 0 <= subgraph < nsub:
        raise InputError(path, f"subgraph {subgraph} requested but the model has {nsub}")
    sg = m.Subgraphs(subgraph)
    tensors: list[TFLiteTensor] = []
    for i in range(sg.TensorsLength()):
        T = sg.Tensors(i)
        shape = tuple(int(s) for s in T.ShapeAsNumpy()) if T.ShapeLength() else ()
        sig = tuple(int(s) for s in T.ShapeSignatureAsNumpy()) if T.ShapeSignatureLength() else None
        dtype = _TYPE_NAMES.get(int(T.Type()), f"type{int(T.Type())}")
        quant = _read_quantization(T)
        sparse = T.Sparsity() is not None
        raw = _buffer_bytes(m, buf, int(T.Buffer()))
        data = None
        if raw is not None and not sparse and dtype in _NUMPY_TYPES:
            npt = np.dtype(_NUMPY_TYPES[dtype]).newbyteorder("<")
            n = int(np.prod(shape)) if shape else 1
            if len(raw) != n * npt.itemsize:
                raise InputError(path, f"tensor {i} ({T.Name()!r}): buffer holds {len(raw)} bytes, "
                                       f"shape {shape} of {dtype} needs {n * npt.itemsize}")
            data = np.frombuffer(raw, dtype=npt).astype(npt.newbyteorder("="), copy=True).reshape(shape)
        elif raw is not None and dtype == "int4" and not sparse:
            packed = np.frombuffer(raw, np.uint8)
            lo = (packed & 0x0F).astype(np.int8)
            hi = (packed >> 4).astype(np.int8)
            vals = np.stack([lo, hi], -1).reshape(-1)
            vals = np.where(vals > 7, vals - 16, vals).astype(np.int8)
            n = int(np.prod(shape)) if shape else 1
            data = vals[:n].reshape(shape)
        tensors.append(TFLiteTensor(
            index=i, name=(T.Name() or b"").decode("utf-8", "replace"), shape=shape, dtype=dtype,
            quantization=quant, buffer=int(T.Buffer()), data=data, shape_signature=sig,
            is_variable=bool(T.IsVariable()), sparse=sparse,
        ))
    codes = []
    for i in range(m.OperatorCodesLength()):
        c = m.OperatorCodes(i)
        bc = max(int(c.BuiltinCode()), int(c.DeprecatedBuiltinCode()))
        name = tfl.BUILTIN_OPCODE2NAME.get(bc, f"BUILTIN_{bc}")
        if name == "CUSTOM":
            name = "CUSTOM:" + (c.CustomCode() or b"").decode("utf-8", "replace")
        codes.append((name, int(c.Version())))
    nt = len(tensors)
    ops: list[TFLiteOperator] = []
    for i in range(sg.OperatorsLength()):
        op = sg.Operators(i)
        name, ver = codes[op.OpcodeIndex()]
        ins = tuple(int(x) for x in op.InputsAsNumpy()) if op.InputsLength() else ()
        outs = tuple(int(x) for x in op.OutputsAsNumpy()) if op.OutputsLength() else ()
        for t in ins + outs:
            if t >= nt or t < -1:
                raise InputError(path, f"operator {i} ({name}) refers to tensor {t} of {nt}")
        opts = _decode_options(tfl, op.BuiltinOptions(), int(op.BuiltinOptionsType()), tfl.BuiltinOptions)
        if hasattr(op, "BuiltinOptions2Type") and int(op.BuiltinOptions2Type()) != 0:
            opts.update(_decode_options(tfl, op.BuiltinOptions2(), int(op.BuiltinOptions2Type()),
                                        tfl.BuiltinOptions2))
        ops.append(TFLiteOperator(i, name, ver, ins, outs, opts))
    inputs = tuple(int(x) for x in sg.InputsAsNumpy()) if sg.InputsLength() else ()
    outputs = tuple(int(x) for x in sg.OutputsAsNumpy()) if sg.OutputsLength() else ()
    return TFLiteModel(
        path=path, version=int(m.Version()), description=(m.Description() or b"").decode("utf-8", "replace"),
        tensors=tensors, operators=ops, inputs=inputs, outputs=outputs, num_subgraphs=nsub,
    )
