"""ogm-bench: the command finds each subcommand's module and passes it the rest of the line;
the graph costs the runtime benchmark and the profile print are counted from the graph."""

from __future__ import annotations

import importlib

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from conftest import KITTI_DRIVE
from tiny_export import tiny_export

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


def test_stream_replays_a_kitti_layout_drive_at_its_recorded_rate(tmp_path_factory, kitti_root,
                                                                 tmp_path, capsys):
    """``ogm-bench stream`` on a drive named as ogm-predict takes it, through the replay loop of
    ``ogm-predict --realtime``: its report counts every scan, re-anchor scans apart."""
    import json

    d = tiny_export(tmp_path_factory, "diff2", "diff", formulation="rolling")
    out = tmp_path / "stream.json"
    cli.main(["stream", "--model", str(d), "--kitti-root", str(kitti_root), "--drive",
              KITTI_DRIVE, "--frames", "24", "--rate", "4", "--threads", "1", "--passes", "2",
              "--backend", "onnxruntime",
              "--json", str(out)])
    printed = capsys.readouterr().out
    doc = json.loads(out.read_text())
    rep = doc["report"]
    assert doc["backend"] == "onnxruntime" and doc["backend_choice"]["requested"] == "onnxruntime"
    assert (doc["scans"], doc["passes"], doc["reanchor"]) == (24, 2, "idle")
    assert rep["scans"] == 48 and rep["warming_up"] == 18   # tau_i = 10, in each pass
    assert rep["forecasts"] + rep["superseded"] == 30
    assert f"{rep['forecasts']} forecasts, {rep['superseded']} superseded" in printed
    assert "re-anchor scans" in printed and "recorded times x4" in printed
    cli.main(["stream", "--model", str(d), "--kitti-root", str(kitti_root), "--drive",
              KITTI_DRIVE, "--frames", "14", "--hz", "0", "--threads", "1", "--json", str(out)])
    doc = json.loads(out.read_text())
    # The default backend is auto, as in every entry point; the report says what it chose.
    choice = doc["backend_choice"]
    assert choice["requested"] == "auto" and choice["reason"]
    assert (doc["backend"], doc["precision"]) == (choice["backend"], choice["precision"])
    assert doc["reanchor"] == "worker" and doc["pacing"] == "back to back"
    assert (doc["report"]["forecasts"], doc["report"]["deadline_misses"]) == (5, 0)


def test_stage_timers_count_each_stage_and_put_the_functions_back(tmp_path_factory):
    from turning_drive import TurningDrive

    from ogm_bench import stages
    from ogm_infer.scan_to_grid import GridBuilder
    from ogm_infer.stream import track

    d = tiny_export(tmp_path_factory, "diff2", "diff", formulation="rolling")
    drive = TurningDrive(44)
    poses = drive.poses()
    scans = [(drive.scan(i), poses[i], float(drive.timestamps[i])) for i in range(44)]
    points, shift = GridBuilder.points, track.shift_state
    pushes, idle, reanchor_scans = stages.measure(str(d), scans, 1)
    assert GridBuilder.points is points and track.shift_state is shift
    assert len(pushes[stages.NETWORK]) == 44 - 9            # the forecast pushes, tau_i = 10
    for stage in ("scan: read points", "scan -> grid: rasterise", "step: checks and feeds",
                  "output: warp into the ego frame"):
        assert min(pushes[stage]) > 0, stage
    # The drive turns: its re-anchors' scans ran in the idle time, rasterised there.
    assert reanchor_scans > 0 and idle["scan -> grid: rasterise"] > 0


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
