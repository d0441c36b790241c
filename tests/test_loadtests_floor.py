"""The compute floor of a streaming bundle times what a served step runs (one new step after a
cache), and puts its trunk beside the window trunk of the same shape, on real exported bundles;
and the two studies built on it (experiments/cold_call.py, experiments/step_designs.py) still run."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest
from export_fixtures import small_model

from export.exporter import export_bundle
from export.spec import cache_floats
from loadtests.floor import compare_trunks, compute_floor, computed_heads, describe_trunks

EXPERIMENTS = Path(__file__).resolve().parent.parent / "experiments"


def experiment(name: str):
    """A study of experiments/ (not a package, not installed), loaded from its file."""
    spec = importlib.util.spec_from_file_location(f"experiments.{name}", EXPERIMENTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def bundles(tmp_path_factory):
    root = tmp_path_factory.mktemp("floor")
    return {
        trunk: export_bundle(small_model(trunk=trunk, n_layer=2), root / trunk, verify=False)
        for trunk in ("window", "streaming")
    }


def test_the_floor_of_a_streaming_bundle_and_its_trunk_beside_the_window_trunk(bundles):
    floor = compute_floor(
        bundles["streaming"], "fp32", robots=3, rate_hz=13.0, heads=computed_heads(("action",)), repeats=3
    )
    assert floor["robots"] == 3 and floor["trunk_ms"] > 0 and floor["one_robot_ms"] > 0
    # Robots that take only actions: no map is computed for them, so none is in the floor.
    assert set(floor["heads_ms"]) == {"policy", "odometry"}
    assert computed_heads(("action", "map")) == ("policy", "odometry", "mapping")
    trunks = compare_trunks(bundles["window"], bundles["streaming"], robots=3, repeats=3)
    per_step = trunks["trunk_ms_per_robot_step"]
    assert set(per_step) == {"window", "streaming"} and min(per_step.values()) > 0
    assert trunks["ratio"] == pytest.approx(per_step["window"] / per_step["streaming"], rel=0.05)
    cfg = small_model(trunk="streaming", n_layer=2).cfg
    assert trunks["cache_bytes_per_robot"] == 4 * cache_floats(cfg) and trunks["layers"] == 2
    line = describe_trunks(trunks, floor)
    assert "window" in line and "streaming" in line and "MiB per robot" in line


def test_the_cold_call_benchmark_times_each_graph_after_every_gap(bundles):
    cold_call = experiment("cold_call")

    result = cold_call.measure(bundles["window"], repeats=3)
    assert set(result) == {"tokenizer", "trunk"}
    for row in result.values():
        assert set(row) == {f"sleep {g:g} ms" for g in cold_call.GAPS_MS} | {"busy-wait 10 ms"}
        assert all(ms > 0 for ms in row.values())


def test_the_ring_step_design_computes_what_the_whole_cache_design_does(tmp_path):
    """The two contrib-op cost models share their weights, so on one cache they must agree: the
    same embeddings, and the ring's new keys and values are the last slots of the new cache."""
    import numpy as np
    import onnx
    import onnxruntime as ort

    contrib_step = experiment("step_designs").contrib_step

    layers, width, heads, cache, batch, new = 2, 32, 4, 7, 3, 2
    hd, rng = width // heads, np.random.default_rng(0)
    angles = rng.uniform(0, 2 * np.pi, (batch * new, hd // 2)).astype(np.float32)
    past = rng.standard_normal((batch, layers, 2, heads, cache, hd)).astype(np.float32)
    feeds = {
        "x": rng.standard_normal((batch, new, width)).astype(np.float32),
        "bias": np.where(rng.random((batch, 1, new, cache + new)) < 0.3, -np.inf, 0).astype(np.float32),
        "positions": np.arange(batch * new).reshape(batch, new),
        "cos": np.cos(angles),
        "sin": np.sin(angles),
    }
    feeds["bias"][..., cache:] = 0.0  # each new token sees the new ones (causality is the caller's mask)
    outputs = {}
    for ring in (False, True):
        path = tmp_path / f"ring-{ring}.onnx"
        onnx.save(contrib_step(layers, width, heads, cache, ring), path)
        session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        per_layer = {
            f"{kv}{i}": np.ascontiguousarray(past[:, i, j]) for i in range(layers) for j, kv in enumerate("kv")
        }
        outputs[ring] = session.run(None, {**feeds, **(per_layer if ring else {"past_kv": past})})
    (out, new_kv), (ring_out, *ring_kv) = outputs[False], outputs[True]
    assert np.allclose(out, ring_out, atol=1e-5)
    assert np.array_equal(new_kv[..., : cache - new, :], past[..., new:, :])  # the cache moved on by two
    for i in range(layers):
        for j in range(2):
            as_heads = ring_kv[2 * i + j].reshape(batch, new, heads, hd).transpose(0, 2, 1, 3)
            assert np.allclose(new_kv[:, i, j, :, -new:], as_heads, atol=1e-5)


def test_the_step_design_benchmark_times_every_design_at_both_batches(bundles):
    step_designs = experiment("step_designs")

    result = step_designs.measure(bundles["window"], bundles["streaming"], robots=2, repeats=3)
    designs = {"window (exported)", "streaming (exported)", "contrib", "contrib+ring", "contrib+ring int8"}
    for batch in ("1", "2"):
        assert set(result[batch]) == designs
        assert all(ms > 0 for row in result[batch].values() for ms in row.values())
    assert "batch 2" in step_designs.describe(result)
