"""ONNX graph rewrites the exporter applies: exact ones only (same math, faster in ONNX Runtime).

``unroll_point_max``: PointNet's max-pool over points (``features.amax(dim=1)`` on [B, N, C])
exports as ``ReduceMax(axes=[1])``, which ONNX Runtime 1.32's CPU kernel runs slowly on this
layout (about 4.9 ms of the paper tokenizer's 7.2 ms at batch 1 in an ORT profile here). A balanced tree
of elementwise ``Max`` over halves of the point axis gives the same values bit for bit (max is
associative and exact) in about 0.8 ms. N is fixed by the scan geometry, so the tree is static.
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import helper, numpy_helper


def _int64(graph: onnx.GraphProto, name: str, values: list[int]) -> str:
    graph.initializer.append(numpy_helper.from_array(np.array(values, dtype=np.int64), name))
    return name


def _max_tree(graph: onnx.GraphProto, prefix: str, x: str, n: int) -> tuple[list[onnx.NodeProto], str]:
    """Nodes reducing ``x`` [B, n, C] to [B, 1, C] by pairwise Max; returns (nodes, output name)."""
    nodes: list[onnx.NodeProto] = []
    axis = _int64(graph, f"{prefix}/axis", [1])
    level = 0
    while n > 1:
        half = n // 2
        p = f"{prefix}/l{level}"
        parts = []
        for i, (start, end) in enumerate([(0, half), (half, 2 * half)] + ([(2 * half, n)] if n % 2 else [])):
            s, e = _int64(graph, f"{p}/s{i}", [start]), _int64(graph, f"{p}/e{i}", [end])
            nodes.append(helper.make_node("Slice", [x, s, e, axis], [f"{p}/part{i}"], name=f"{p}/Slice{i}"))
            parts.append(f"{p}/part{i}")
        nodes.append(helper.make_node("Max", parts[:2], [f"{p}/max"], name=f"{p}/Max"))
        x = f"{p}/max"
        if n % 2:
            nodes.append(helper.make_node("Concat", [x, parts[2]], [f"{p}/cat"], axis=1, name=f"{p}/Concat"))
            x = f"{p}/cat"
        n, level = half + n % 2, level + 1
    return nodes, x


def unroll_point_max(model: onnx.ModelProto) -> int:
    """Rewrite every rank-3 ``ReduceMax`` over axis 1 with a fixed axis length; returns how many."""
    inferred = onnx.shape_inference.infer_shapes(model)
    shapes = {
        v.name: [d.dim_value if d.HasField("dim_value") else None for d in v.type.tensor_type.shape.dim]
        for v in list(inferred.graph.value_info) + list(inferred.graph.input)
    }
    graph = model.graph
    rewritten, new_nodes = 0, []
    for node in graph.node:
        attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
        shape = shapes.get(node.input[0]) if node.input else None
        if (
            node.op_type != "ReduceMax"
            or len(node.input) != 1  # opset >= 18 moves axes to an input; not handled
            or shape is None
            or len(shape) != 3
            or shape[1] is None
            or list(attrs.get("axes", [])) not in ([1], [-2])
        ):
            new_nodes.append(node)
            continue
        prefix = f"{node.name or 'ReduceMax'}/tree"
        nodes, out = _max_tree(graph, prefix, node.input[0], shape[1])
        if attrs.get("keepdims", 1):
            nodes.append(helper.make_node("Identity", [out], list(node.output), name=f"{prefix}/out"))
        else:
            axis = _int64(graph, f"{prefix}/squeeze_axis", [1])
            nodes.append(helper.make_node("Squeeze", [out, axis], list(node.output), name=f"{prefix}/Squeeze"))
        new_nodes.extend(nodes)
        rewritten += 1
    del graph.node[:]
    graph.node.extend(new_nodes)
    return rewritten
