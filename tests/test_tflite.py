"""The generic .tflite reader (monoprior.io.tflite), checked against the TFLite runtime itself."""

from __future__ import annotations

import numpy as np
import pytest

from monoprior.io.errors import InputError
from monoprior.io.tflite import (
    TFLiteQuantization,
    conv_weight_to_torch,
    depthwise_weight_to_torch,
    read_tflite,
)


def _interpreter(path):
    interp = pytest.importorskip("ai_edge_litert.interpreter")
    it = interp.Interpreter(model_path=str(path))
    it.allocate_tensors()
    return it


@pytest.mark.parametrize("which", ["fastdepth_path", "mobilenet_tflite_path"])
def test_tensors_match_the_runtime(which, request):
    """Every tensor's name, shape, dtype, quantisation and constant data agree with the interpreter's."""
    path = request.getfixturevalue(which)
    model = read_tflite(path)
    it = _interpreter(path)
    details = {d["index"]: d for d in it.get_tensor_details()}
    assert len(model.tensors) == len(details)
    n_const = 0
    for t in model.tensors:
        d = details[t.index]
        assert t.name == d["name"]
        assert t.shape == tuple(int(s) for s in d["shape"])
        assert np.dtype(d["dtype"]).name == t.dtype
        qp = d["quantization_parameters"]
        if t.quantization is None:
            assert qp["scales"].size == 0
        else:
            np.testing.assert_array_equal(t.quantization.scales, qp["scales"])
            np.testing.assert_array_equal(t.quantization.zero_points, qp["zero_points"])
            assert t.quantization.quantized_dimension == qp["quantized_dimension"]
        if t.is_constant:
            n_const += 1
            np.testing.assert_array_equal(t.data, it.get_tensor(t.index))
    assert n_const > 50
    assert model.inputs == tuple(d["index"] for d in it.get_input_details())
    assert model.outputs == tuple(d["index"] for d in it.get_output_details())


def test_fastdepth_graph_and_options(fastdepth_path):
    m = read_tflite(fastdepth_path)
    ops = [op.opcode for op in m.operators]
    assert ops[0] == "QUANTIZE" and ops[-1] == "QUANTIZE"
    assert ops.count("CONV_2D") == 20 and ops.count("DEPTHWISE_CONV_2D") == 18
    assert ops.count("RESIZE_NEAREST_NEIGHBOR") == 5 and ops.count("ADD") == 3
    first_conv = m.operators[2]
    assert first_conv.options["stride_h"] == 2 and first_conv.options["padding"] == "VALID"
    assert first_conv.options["fused_activation_function"] == "RELU6"
    assert m.operators[45].options == {"align_corners": False, "half_pixel_centers": False}
    # The graph is consistent: each op's inputs are produced earlier or are constants/graph inputs.
    produced = set(m.inputs)
    for op in m.operators:
        for i in op.inputs:
            assert i < 0 or i in produced or m.tensors[i].is_constant
        produced.update(op.outputs)
    assert set(m.outputs) <= produced
    # Per-channel weights: one scale per output channel (dim 0 for conv, dim 3 for depthwise).
    w = m.tensors[first_conv.inputs[1]]
    assert w.quantization.per_channel and w.quantization.quantized_dimension == 0
    assert w.quantization.scales.size == w.shape[0]
    deq = w.dequantised()
    np.testing.assert_allclose(deq[5], w.quantization.scales[5] * w.data[5].astype(np.float64), rtol=1e-6)
    dw = m.tensors[m.operators[4].inputs[1]]
    assert dw.quantization.quantized_dimension == 3 and dw.quantization.scales.size == dw.shape[3]
    # The output's scale is the documented 0.0717 m per step.
    out = m.tensor(m.outputs[0])
    assert out.dtype == "uint8" and abs(out.quantization.scale - 0.0717) < 1e-4


def test_dequantise_per_channel_analytic():
    q = TFLiteQuantization(np.array([0.5, 2.0], np.float32), np.array([1, -3]), quantized_dimension=1)
    x = np.array([[1, 0], [3, -3]], np.int8)
    np.testing.assert_array_equal(q.dequantise(x), [[0.0, 6.0], [1.0, 0.0]])
    with pytest.raises(ValueError):
        TFLiteQuantization(np.ones(3, np.float32), np.zeros(3, np.int64), 0).dequantise(x)
    per_tensor = TFLiteQuantization(np.array([0.25], np.float32), np.array([-128]))
    assert per_tensor.dequantise(np.array([-128, -124], np.int8)).tolist() == [0.0, 1.0]


def test_weight_layouts():
    w = np.arange(2 * 3 * 5 * 7).reshape(2, 3, 5, 7)  # (O, kh, kw, I)
    t = conv_weight_to_torch(w)
    assert t.shape == (2, 7, 3, 5) and t[1, 6, 2, 4] == w[1, 2, 4, 6]
    d = np.arange(3 * 5 * 4).reshape(1, 3, 5, 4)  # (1, kh, kw, C)
    td = depthwise_weight_to_torch(d)
    assert td.shape == (4, 1, 3, 5) and td[2, 0, 1, 3] == d[0, 1, 3, 2]


def test_bad_files_raise_input_error(tmp_path, fastdepth_path):
    with pytest.raises(InputError, match="not found"):
        read_tflite(tmp_path / "missing.tflite")
    junk = tmp_path / "junk.tflite"
    junk.write_bytes(b"hello, this is not a flatbuffer at all")
    with pytest.raises(InputError, match="TFL3"):
        read_tflite(junk)
    data = fastdepth_path.read_bytes()
    for n in (16, 4096, len(data) // 2):
        cut = tmp_path / f"cut{n}.tflite"
        cut.write_bytes(data[:n])
        with pytest.raises(InputError) as e:
            read_tflite(cut)
        assert "\n" not in str(e.value)


def test_mobilenet_conv_layers(mobilenet_tflite_path):
    """Float conv parameters in torch layout; biases follow TFLite's int8 spec (scale = s_in * s_w)."""
    m = read_tflite(mobilenet_tflite_path)
    layers = m.conv_layers()
    kinds = [layer["opcode"] for layer in layers]
    assert kinds.count("CONV_2D") == 36 and kinds.count("DEPTHWISE_CONV_2D") == 17
    first = layers[0]
    assert first["weight"].shape == (32, 3, 3, 3) and first["stride"] == (2, 2) and first["padding"] == "SAME"
    assert first["weight"].dtype == np.float32 and first["activation"] == "RELU6"
    for layer in layers:
        op = m.operators[layer["op_index"]]
        x, w, b = (m.tensors[i] for i in op.inputs[:3])
        if layer["opcode"] == "DEPTHWISE_CONV_2D":
            assert layer["weight"].shape[1] == 1 and layer["groups"] == layer["weight"].shape[0]
        np.testing.assert_allclose(b.quantization.scales, x.quantization.scale * w.quantization.scales, rtol=1e-5)
        assert layer["bias"].shape == (layer["weight"].shape[0],)
        assert np.isfinite(layer["weight"]).all() and 0 < np.abs(layer["weight"]).max() < 100
