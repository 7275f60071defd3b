"""ogm-bench: the command finds each subcommand's module and passes it the rest of the line;
the graph costs the runtime benchmark and the profile print are counted from the graph."""

from __future__ import annotations

import importlib

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from ogm_bench import cli
from ogm_bench.graph_cost import conv_shapes, graph_cost


def test_help_lists_every_subcommand_and_a_wrong_one_is_refused(capsys):
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    assert all(f"  {name} " in out for name in cli.SUBCOMMANDS)
    assert cli.main([]) == 2
    assert cli.main(["nope"]) == 2
    assert "unknown subcommand 'nope'" in capsys.readouterr().err


@pytest.mark.parametrize("name", sorted(cli.SUBCOMMANDS))
def test_each_subcommand_parses_its_own_options(name, capsys):
    module = importlib.import_module(f"ogm_bench.{cli.SUBCOMMANDS[name][0]}")
    with pytest.raises(SystemExit) as exit_:
        cli.main([name, "--help"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.startswith(f"usage: ogm-bench {name}")
    assert callable(module.main)


def _one_conv(path, cin=3, cout=8, k=3, hw=16):
    w = numpy_helper.from_array(np.zeros((cout, cin, k, k), np.float32), "w")
    node = helper.make_node("Conv", ["x", "w"], ["y"], name="conv", pads=[1, 1, 1, 1])
    relu = helper.make_node("Relu", ["y"], ["z"], name="relu")
    graph = helper.make_graph(
        [node, relu], "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", cin, hw, hw])],
        [helper.make_tensor_value_info("z", TensorProto.FLOAT, ["N", cout, hw, hw])], [w])
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), path)
    return path


def test_graph_cost_counts_a_convolution_as_twice_its_multiply_adds(tmp_path):
    path = _one_conv(tmp_path / "g.onnx")
    cost = graph_cost(path, batch=2)
    conv, relu = cost.nodes
    assert conv.flops == 2 * (3 * 3 * 3) * (2 * 8 * 16 * 16)
    assert relu.flops == 2 * 8 * 16 * 16                       # one operation per output
    assert conv.bytes == 4 * (2 * 3 * 16 * 16 + 8 * 3 * 3 * 3 + 2 * 8 * 16 * 16)
    [(shape, flops)] = conv_shapes(path, batch=2)
    assert flops == conv.flops
    assert shape.label == "Conv 3->8 3x3 @ 16x16"
