"""The exporter's graph rewrite of PointNet's max-pool: applied, same tokens as PyTorch, and
left alone where its pattern does not hold."""

from __future__ import annotations

import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from export_fixtures import small_model
from onnx import TensorProto, helper, numpy_helper

from export.exporter import export_bundle
from export.passes import point_max_channels_first


@pytest.mark.parametrize("sectors", [1, 36])  # the paper's global pool; the default model's 36 sectors
def test_tokenizer_max_pool_is_reduced_over_the_contiguous_axis_with_the_same_tokens(tmp_path, sectors):
    model = small_model(pointnet_sectors=sectors)
    bundle = export_bundle(model, tmp_path / "bundle", heads=["policy"], verify=False)
    rewrites = json.loads((bundle / "manifest.json").read_text())["rewrites"]
    assert rewrites["tokenizer"] == {"point_max_channels_first": 1}
    graph = onnx.load(str(bundle / "tokenizer.onnx")).graph
    reduce_max = [n for n in graph.node if n.op_type == "ReduceMax"]
    assert [helper.get_attribute_value(a) for n in reduce_max for a in n.attribute if a.name == "axes"] == [[2]]
    scans = np.random.default_rng(0).uniform(0.2, 9.0, (6, model.cfg.scan.num_beams)).astype(np.float32)
    scans[0, :7] = [np.inf, -np.inf, np.nan, 0.0, 11.0, np.inf, np.nan]
    scans[1] = np.inf  # no valid return
    session = ort.InferenceSession(str(bundle / "tokenizer.onnx"), providers=["CPUExecutionProvider"])
    with torch.no_grad():
        expected = model.state_tokenizer(torch.from_numpy(scans)).numpy()
    np.testing.assert_allclose(session.run(None, {session.get_inputs()[0].name: scans})[0], expected, atol=1e-5)


def _max_of_matmul(weight_readers: int, keepdims: int) -> onnx.ModelProto:
    w = numpy_helper.from_array(np.random.default_rng(0).normal(size=(4, 8)).astype(np.float32), "W")
    nodes = [
        helper.make_node("MatMul", ["h", "W"], ["f"]),
        helper.make_node("ReduceMax", ["f"], ["y"], axes=[1], keepdims=keepdims),
    ]
    outputs = [helper.make_tensor_value_info("y", TensorProto.FLOAT, [2, 1, 8] if keepdims else [2, 8])]
    if weight_readers > 1:  # the products are read elsewhere too: the rewrite must not apply
        nodes.append(helper.make_node("Relu", ["f"], ["z"]))
        outputs.append(helper.make_tensor_value_info("z", TensorProto.FLOAT, [2, 5, 8]))
    inputs = [helper.make_tensor_value_info("h", TensorProto.FLOAT, [2, 5, 4])]
    graph = helper.make_graph(nodes, "g", inputs, outputs, [w])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 9
    return model


def test_rewrite_keeps_the_output_shape_and_skips_products_read_elsewhere():
    h = np.random.default_rng(1).normal(size=(2, 5, 4)).astype(np.float32)
    for keepdims in (0, 1):
        model = _max_of_matmul(1, keepdims)
        before = ort.InferenceSession(model.SerializeToString()).run(None, {"h": h})[0]
        assert point_max_channels_first(model) == 1
        onnx.checker.check_model(model)
        after = ort.InferenceSession(model.SerializeToString()).run(None, {"h": h})[0]
        assert after.shape == before.shape
        np.testing.assert_allclose(after, before, atol=1e-6)
    assert point_max_channels_first(_max_of_matmul(2, 0)) == 0
