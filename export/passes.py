"""ONNX graph rewrites the exporter applies: same math, faster in ONNX Runtime.

``point_max_channels_first``: PointNet's last point layer and max-pool (``features =
h @ W`` on [B, N, D] -> [B, N, C], then ``amax`` over the N points) export as ``MatMul`` +
``ReduceMax(axes=[1])``. ONNX Runtime's CPU ReduceMax is slow over that strided axis (most of
the paper tokenizer's time in an ORT profile), and a tree of ``Max`` over halves of the point
axis, the earlier rewrite, copies the activations it halves. So the product is computed transposed,
``W^T @ h^T`` -> [B, C, N], and reduced over its contiguous last axis. Each output is the same
dot product and the same max; the tokens measured bit-identical (docs/journal/export.md), and
the export's parity check compares every graph with PyTorch anyway. Training keeps the [B, N, C]
layout, which PyTorch runs faster.
"""

from __future__ import annotations

import onnx
from onnx import helper, numpy_helper


def point_max_channels_first(model: onnx.ModelProto) -> int:
    """Rewrite every ``ReduceMax(axes=[1])`` of a rank-3 ``MatMul(h, W)`` with a constant W and
    no other reader into ``ReduceMax(MatMul(W^T, Transpose(h)), axes=[2])``; returns how many."""
    graph = model.graph
    producer = {out: node for node in graph.node for out in node.output}
    readers: dict[str, int] = {}
    for node in graph.node:
        for name in node.input:
            readers[name] = readers.get(name, 0) + 1
    weights = {i.name: i for i in graph.initializer}
    rewritten = 0
    for node in list(graph.node):
        attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
        matmul = producer.get(node.input[0]) if node.op_type == "ReduceMax" and node.input else None
        if (
            matmul is None
            or len(node.input) != 1  # opset >= 18 moves axes to an input; not handled
            or list(attrs.get("axes", [])) not in ([1], [-2])
            or matmul.op_type != "MatMul"
            or matmul.input[1] not in weights
            or len(weights[matmul.input[1]].dims) != 2
            or readers[matmul.output[0]] != 1
        ):
            continue
        prefix = f"{node.name or 'ReduceMax'}/channels_first"
        w_t = numpy_helper.from_array(numpy_helper.to_array(weights[matmul.input[1]]).T.copy(), f"{prefix}/weight_t")
        graph.initializer.append(w_t)
        keepdims = attrs.get("keepdims", 1)
        pooled = f"{prefix}/pooled" if keepdims else node.output[0]
        h_t, features = f"{prefix}/h_t", f"{prefix}/features"
        nodes = [
            helper.make_node("Transpose", [matmul.input[0]], [h_t], perm=[0, 2, 1], name=f"{prefix}/Transpose"),
            helper.make_node("MatMul", [w_t.name, h_t], [features], name=f"{prefix}/MatMul"),
            helper.make_node(
                "ReduceMax", [features], [pooled], axes=[2], keepdims=keepdims, name=f"{prefix}/ReduceMax"
            ),
        ]
        if keepdims:  # [B, C, 1] -> the [B, 1, C] the original produced
            back = helper.make_node("Transpose", [pooled], list(node.output), perm=[0, 2, 1], name=f"{prefix}/Back")
            nodes.append(back)
        position = list(graph.node).index(matmul)
        graph.node.remove(matmul)
        graph.node.remove(node)
        for offset, new in enumerate(nodes):
            graph.node.insert(position + offset, new)
        stale = {matmul.output[0], *node.output}
        for v in [v for v in graph.value_info if v.name in stale]:
            graph.value_info.remove(v)
        rewritten += 1
    return rewritten
