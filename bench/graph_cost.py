"""FLOPs and bytes of an ONNX step graph, counted from the graph itself (not from the model
config), at a fixed batch size.

* FLOPs: ``Conv`` / ``ConvTranspose`` 2 x (multiply-adds) without bias, ``MatMul`` / ``Gemm``
  alike; every other node one operation per output element (``elementwise``), which is what
  bounds the gate arithmetic.
* Bytes: each node's inputs and outputs once, float32 (weights included): the traffic of an
  engine that runs every node as its own pass over memory. A backend that fuses nodes moves
  less; comparing the two is what the profile is for.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx
from onnx import shape_inference

MATRIX_OPS = ("Conv", "ConvTranspose", "MatMul", "Gemm")


@dataclass
class NodeCost:
    name: str
    op_type: str
    flops: int
    bytes: int


@dataclass
class GraphCost:
    nodes: list[NodeCost] = field(default_factory=list)

    @property
    def flops(self) -> int:
        return sum(n.flops for n in self.nodes)

    @property
    def matrix_flops(self) -> int:
        return sum(n.flops for n in self.nodes if n.op_type in MATRIX_OPS)

    @property
    def bytes(self) -> int:
        return sum(n.bytes for n in self.nodes)

    def by_op_type(self) -> dict[str, tuple[int, int]]:
        out: dict[str, tuple[int, int]] = {}
        for n in self.nodes:
            f, b = out.get(n.op_type, (0, 0))
            out[n.op_type] = (f + n.flops, b + n.bytes)
        return out


def static_shapes(model: onnx.ModelProto, batch: int) -> dict[str, tuple[int, ...]]:
    """Every tensor's shape with the dynamic batch axis set to ``batch``."""
    model = onnx.ModelProto.FromString(model.SerializeToString())
    for v in list(model.graph.input) + list(model.graph.output):
        d = v.type.tensor_type.shape.dim
        if d and d[0].dim_param:
            d[0].ClearField("dim_param")
            d[0].dim_value = batch
    inferred = shape_inference.infer_shapes(model, strict_mode=True, data_prop=True)
    shapes = {}
    for v in (list(inferred.graph.input) + list(inferred.graph.value_info)
              + list(inferred.graph.output)):
        dims = v.type.tensor_type.shape.dim
        if all(d.HasField("dim_value") for d in dims):
            shapes[v.name] = tuple(d.dim_value for d in dims)
    for init in inferred.graph.initializer:
        shapes[init.name] = tuple(init.dims)
    return shapes


def graph_cost(path: str | Path, batch: int = 1) -> GraphCost:
    model = onnx.load(str(path))
    shapes = static_shapes(model, batch)
    cost = GraphCost()
    for node in model.graph.node:
        ins = [shapes.get(i) for i in node.input if i]
        outs = [shapes.get(o) for o in node.output if o]
        if any(s is None for s in ins + outs):
            raise ValueError(f"{path}: node {node.name} ({node.op_type}) has a tensor of unknown "
                             f"shape at batch {batch}")
        out_elems = sum(int(np.prod(s)) for s in outs)
        if node.op_type in ("Conv", "ConvTranspose"):
            # Conv weight (Cout, Cin/g, kh, kw): each output element is Cin/g*kh*kw MACs.
            # ConvTranspose weight (Cin, Cout/g, kh, kw): each input element scatters Cout/g*kh*kw.
            per = int(np.prod(ins[1][1:]))
            flops = 2 * per * int(np.prod(outs[0] if node.op_type == "Conv" else ins[0]))
        elif node.op_type in ("MatMul", "Gemm"):
            flops = 2 * int(np.prod(outs[0])) * ins[0][-1]
        else:
            flops = out_elems
        nbytes = 4 * (sum(int(np.prod(s)) for s in ins) + out_elems)
        cost.nodes.append(NodeCost(node.name, node.op_type, flops, nbytes))
    return cost


@dataclass(frozen=True)
class ConvShape:
    """One convolution as the graph runs it at a fixed batch: enough to rebuild it alone."""

    op_type: str                     # Conv | ConvTranspose
    input: tuple[int, ...]           # (N, C, H, W)
    weight: tuple[int, ...]
    strides: tuple[int, ...]
    pads: tuple[int, ...]
    group: int

    @property
    def label(self) -> str:
        n, c, hh, ww = self.input
        k = "x".join(str(v) for v in self.weight[2:])
        cout = self.weight[0] if self.op_type == "Conv" else self.weight[1] * self.group
        s = "" if set(self.strides) == {1} else f" /{self.strides[0]}"
        return f"{self.op_type} {c}->{cout} {k}{s} @ {hh}x{ww}"


def conv_shapes(path: str | Path, batch: int = 1) -> list[tuple[ConvShape, int]]:
    """The distinct convolutions of a graph with their FLOPs summed over the graph."""
    model = onnx.load(str(path))
    shapes = static_shapes(model, batch)
    flops = {n.name: n.flops for n in graph_cost(path, batch).nodes}
    out: dict[ConvShape, int] = {}
    for node in model.graph.node:
        if node.op_type not in ("Conv", "ConvTranspose"):
            continue
        attrs = {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}
        w = shapes[node.input[1]]
        s = ConvShape(node.op_type, shapes[node.input[0]], w,
                      tuple(attrs.get("strides", [1] * (len(w) - 2))),
                      tuple(attrs.get("pads", [0] * 2 * (len(w) - 2))), int(attrs.get("group", 1)))
        out[s] = out.get(s, 0) + flops[node.name]
    return sorted(out.items(), key=lambda kv: -kv[1])
