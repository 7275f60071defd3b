"""The OpenVINO backend's graph forms: one convolution per gate and channels-last state compute
what the exported graph computes, and the backend applies them where they pay."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper
from tiny_export import SPEC, tiny_export

from ogm_infer.backends import BUILTIN, SessionConfig
from ogm_infer.exported_model import ExportedModel

ov = pytest.importorskip("openvino", reason="openvino is not installed (extra .[openvino])")
from ogm_infer.openvino_graph_forms import channels_last_state, split_gate_convolutions  # noqa: E402

FP32 = {"INFERENCE_PRECISION_HINT": "f32", "INFERENCE_NUM_THREADS": 1}


def gate_cell(tmp_path, gate_channels: int):
    """A ConvLSTM-like graph: ``concat(x, h) -> Conv(4 gates) -> Split -> gate arithmetic``,
    with a state input ``h_0``/``c_0`` and outputs ``new_h_0``/``new_c_0``."""
    rng = np.random.default_rng(0)
    c = gate_channels
    w = numpy_helper.from_array((0.2 * rng.standard_normal((4 * c, c + 1, 3, 3))).astype(np.float32), "w")
    b = numpy_helper.from_array(rng.standard_normal(4 * c).astype(np.float32), "b")
    nodes = [
        helper.make_node("Concat", ["x", "h_0"], ["cat"], axis=1),
        helper.make_node("Conv", ["cat", "w", "b"], ["gates"], pads=[1, 1, 1, 1]),
        helper.make_node("Split", ["gates"], ["i", "f", "o", "g"], axis=1, num_outputs=4),
        helper.make_node("Sigmoid", ["i"], ["si"]), helper.make_node("Sigmoid", ["f"], ["sf"]),
        helper.make_node("Sigmoid", ["o"], ["so"]), helper.make_node("Tanh", ["g"], ["tg"]),
        helper.make_node("Mul", ["sf", "c_0"], ["fc"]), helper.make_node("Mul", ["si", "tg"], ["ig"]),
        helper.make_node("Add", ["fc", "ig"], ["new_c_0"]),
        helper.make_node("Tanh", ["new_c_0"], ["tc"]),
        helper.make_node("Mul", ["so", "tc"], ["new_h_0"]),
    ]
    shape = lambda ch: [1, ch, 24, 20]  # noqa: E731
    g = helper.make_graph(nodes, "cell", [
        helper.make_tensor_value_info("x", TensorProto.FLOAT, shape(1)),
        helper.make_tensor_value_info("h_0", TensorProto.FLOAT, shape(c)),
        helper.make_tensor_value_info("c_0", TensorProto.FLOAT, shape(c))], [
        helper.make_tensor_value_info("new_h_0", TensorProto.FLOAT, shape(c)),
        helper.make_tensor_value_info("new_c_0", TensorProto.FLOAT, shape(c))], [w, b])
    path = tmp_path / f"cell{c}.onnx"
    onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 18)]), str(path))
    feeds = {"x": (rng.random(shape(1)) > 0.7).astype(np.float32),
             "h_0": rng.standard_normal(shape(c)).astype(np.float32),
             "c_0": rng.standard_normal(shape(c)).astype(np.float32)}
    return path, feeds


def infer(model, feeds):
    req = ov.Core().compile_model(model, "CPU", FP32).create_infer_request()
    res = req.infer(feeds)
    return {o.get_any_name(): np.array(v) for o, v in res.items()}


def test_one_convolution_per_gate_computes_the_split_convolution(tmp_path):
    path, feeds = gate_cell(tmp_path, 8)
    core = ov.Core()
    reference = infer(core.read_model(str(path)), feeds)
    model = core.read_model(str(path))
    assert split_gate_convolutions(model, min_channels=16) == (0, 1)   # 8-channel gates kept
    assert [op.get_type_name() for op in model.get_ordered_ops()].count("Split") == 1
    assert split_gate_convolutions(model) == (1, 0)
    types = [op.get_type_name() for op in model.get_ordered_ops()]
    assert "Split" not in types and types.count("Convolution") == 4
    out = infer(model, feeds)
    for name in reference:
        np.testing.assert_allclose(out[name], reference[name], rtol=0, atol=1e-6)


def test_channels_last_state_takes_and_gives_the_state_transposed(tmp_path):
    path, feeds = gate_cell(tmp_path, 8)
    core = ov.Core()
    reference = infer(core.read_model(str(path)), feeds)
    model = core.read_model(str(path))
    split_gate_convolutions(model)
    model = channels_last_state(model, ["h_0", "c_0"])
    last = {k: np.ascontiguousarray(v.transpose(0, 2, 3, 1)) if k != "x" else v
            for k, v in feeds.items()}
    out = infer(model, last)
    for name in reference:
        assert out[name].shape == reference[name].transpose(0, 2, 3, 1).shape
        np.testing.assert_allclose(out[name].transpose(0, 3, 1, 2), reference[name], rtol=0,
                                   atol=1e-6)


def test_the_backend_streams_its_channels_last_state_like_onnxruntime(tmp_path_factory):
    """fp32 rewrites every gate (the tiny model's are 8 and 4 channels wide): its state goes
    through the runtime as transposed views, and a carried state gives onnxruntime's outputs."""
    d = tiny_export(tmp_path_factory, "diff2", "diff")
    ovm = ExportedModel.load(d, backend="openvino", session=SessionConfig(precision="fp32"))
    ortm = ExportedModel.load(d, backend=BUILTIN)
    assert all(ovm.backend.channels_last.values())
    rng = np.random.default_rng(1)
    s_ov, s_ort = ovm.zero_state(2), ortm.zero_state(2)
    for _ in range(6):
        x = (rng.random((2, *SPEC.shape)) > 0.8).astype(np.float32)
        f = rng.standard_normal((2, 2, *SPEC.shape)).astype(np.float32)
        a, b = ovm.step(x, f, s_ov), ortm.step(x, f, s_ort)
        s_ov, s_ort = a.state, b.state
        np.testing.assert_allclose(a.prob, b.prob, atol=1e-5)
    for k in s_ort:
        assert s_ov[k].shape == s_ort[k].shape
        np.testing.assert_allclose(s_ov[k], s_ort[k], atol=1e-5)
