"""ONNX graph rewrites the exporter applies: exact ones only (same math, faster in ONNX Runtime).

``unroll_point_max``: PointNet's max-pool over points (``features.amax(dim=1)`` on [B, N, C])
exports as ``ReduceMax(axes=[1])``, which ONNX Runtime 1.32's CPU kernel runs slowly on this
layout (about 4.9 ms of the paper tokenizer's 7.2 ms at batch 1 in an ORT profile here). A balanced tree
of elementwise ``Max`` over halves of the point axis gives the same values bit for bit (max is
associative and exact) in about 0.8 ms. N is fixed by the scan geometry, so the tree is static.

``max_before_dequantize``: in an int8 graph (``quantize_dynamic``) the tree's input is
``Mul(Cast(MatMulInteger(...)), scale)``, two passes over the [B, N, C] activations to turn the
integer products into floats before the max throws all but one per channel away. The scale is
non-negative and the same for every point, so both steps are monotonic in the integer and
commute with the max: the tree runs on the int32 products and only the pooled [B, 1, C] is
cast and scaled, giving the same values bit for bit.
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


def max_before_dequantize(model: onnx.ModelProto) -> int:
    """Move the Cast + Mul dequantization after every max tree that reads it; returns how many."""
    graph = model.graph
    producer = {out: node for node in graph.node for out in node.output}
    consumers: dict[str, list[onnx.NodeProto]] = {}
    for node in graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    scalar_or_row = {i.name for i in graph.initializer if len(i.dims) <= 1}
    rewritten = 0
    for out_node in [n for n in graph.node if n.name.endswith("/tree/out") or n.name.endswith("/tree/Squeeze")]:
        prefix = out_node.name.rsplit("/", 1)[0]
        level0 = [n for n in graph.node if n.name.startswith(f"{prefix}/l0/Slice")]
        if not level0:
            continue
        mul = producer.get(level0[0].input[0])
        cast = producer.get(mul.input[0]) if mul is not None and mul.op_type == "Mul" else None
        integer = producer.get(cast.input[0]) if cast is not None and cast.op_type == "Cast" else None
        scale = producer.get(mul.input[1]) if mul is not None else None
        if (
            integer is None
            or integer.op_type != "MatMulInteger"
            or {n.name for n in consumers[mul.output[0]]} != {n.name for n in level0}
            or len(consumers[cast.output[0]]) != 1
            # the scale: act_scale (a scalar) x weight scale (scalar or per output channel)
            or scale is None
            or scale.op_type != "Mul"
            or scale.input[1] not in scalar_or_row
        ):
            continue
        for node in level0:
            node.input[0] = integer.output[0]
        tree_out = out_node.input[0]
        cast_out, mul_out = f"{prefix}/dequantized_cast", f"{prefix}/dequantized"
        cast_node = helper.make_node("Cast", [tree_out], [cast_out], to=onnx.TensorProto.FLOAT, name=f"{prefix}/Cast")
        mul_node = helper.make_node("Mul", [cast_out, mul.input[1]], [mul_out], name=f"{prefix}/Mul")
        out_node.input[0] = mul_out
        position = list(graph.node).index(out_node)
        graph.node.insert(position, mul_node)
        graph.node.insert(position, cast_node)
        graph.node.remove(mul)
        graph.node.remove(cast)
        stale = [v for v in graph.value_info if v.name.startswith(f"{prefix}/")]  # they said float
        for v in stale:
            graph.value_info.remove(v)
        rewritten += 1
    return rewritten
