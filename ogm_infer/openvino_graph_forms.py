"""Rewrites of a step graph that OpenVINO's CPU plugin runs faster, the same arithmetic.

Applied by the OpenVINO backend to each graph it compiles; the export on disk stays the one
ONNX file every backend reads. In fp32 both keep the outputs (the paper-size graphs bit for bit;
a test checks a cell to 1e-6); in bf16 they move a real drive's scores by hundredths of a point.

* :func:`split_gate_convolutions`: a ConvLSTM cell computes its four gates with one
  convolution and splits the result along channels. OpenVINO's Split has no fast kernel for the
  channels-last layout its bf16 and brgemm convolutions write, so it reorders the whole
  ``(N, 4C, H, W)`` output to planar first and the gate arithmetic then runs planar too. One
  convolution per gate (the weights' and bias's slices) writes each gate where its arithmetic
  reads it. The backend leaves gates narrower than 32 channels whole in bf16, where four
  16-channel convolutions cost more than the reorder.
* :func:`channels_last_state`: the recurrent state leaves a graph and comes back into the next
  step unchanged, so its layout is ours to choose. Planar ``(N, C, h, w)`` state tensors cost a
  reference-kernel reorder per tensor and step (8 of them, 40 % of a paper-size learner step);
  as channels-last tensors they are written as the convolutions' layout already holds them. The
  backend transposes them back (a view, no copy) before the runtime sees them. It does so only
  for a graph with no Split left: after a planar Split the gate arithmetic, and so the state,
  is planar, and channels-last tensors would add transposes.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import openvino as ov
import openvino.opset13 as ops
from openvino import passes
from openvino.preprocess import PrePostProcessor

from .export_format import state_output


def _i64(*values: int) -> "ov.Node":
    return ops.constant(np.array(values, dtype=np.int64))


def split_gate_convolutions(model: "ov.Model", min_channels: int = 1) -> tuple[int, int]:
    """Each ``Convolution -> Add(bias) -> Split(axis=1)`` whose parts have at least
    ``min_channels`` channels becomes one convolution and bias per part, in place. Returns how
    many splits were rewritten and how many were left."""
    rewritten = left = 0
    for split in model.get_ordered_ops():
        if split.get_type_name() != "Split":
            continue
        add = split.input_value(0).get_node()
        axis = split.input_value(1).get_node()
        if add.get_type_name() != "Add" or axis.get_type_name() != "Constant":
            continue
        conv = add.input_value(0).get_node()
        if conv.get_type_name() != "Convolution" or int(axis.get_data()) != 1:
            continue
        parts = split.get_attributes()["num_splits"]
        width = conv.get_output_partial_shape(0)[1].get_length() // parts
        if width < min_channels:
            left += 1
            continue
        at = conv.get_attributes()
        for i in range(parts):
            lo, hi = _i64(i * width), _i64((i + 1) * width)
            weight = ops.slice(conv.input_value(1), lo, hi, _i64(1), _i64(0))
            bias = ops.slice(add.input_value(1), lo, hi, _i64(1), _i64(1))
            gate = ops.add(ops.convolution(conv.input_value(0), weight, at["strides"],
                                           at["pads_begin"], at["pads_end"], at["dilations"],
                                           at["auto_pad"]), bias)
            for target in list(split.output(i).get_target_inputs()):
                target.replace_source_output(gate.output(0))
        rewritten += 1
    if rewritten:
        # The ONNX importer shapes the bias from the convolution's output rank: folding that
        # constant releases the replaced convolution from the graph.
        manager = passes.Manager()
        manager.register_pass(passes.ConstantFolding())
        manager.run_passes(model)
    model.validate_nodes_and_infer_types()
    return rewritten, left


def channels_last_state(model: "ov.Model", state_names: Sequence[str]) -> "ov.Model":
    """``model`` with its state inputs ``state_names`` and their outputs
    (:func:`~ogm_infer.export_format.state_output`) taken and given as ``(N, h, w, C)``
    tensors."""
    ppp = PrePostProcessor(model)
    for name in state_names:
        ppp.input(name).tensor().set_layout(ov.Layout("NHWC"))
        ppp.input(name).model().set_layout(ov.Layout("NCHW"))
        ppp.output(state_output(name)).tensor().set_layout(ov.Layout("NHWC"))
        ppp.output(state_output(name)).model().set_layout(ov.Layout("NCHW"))
    return ppp.build()
