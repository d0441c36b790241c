"""The compute floor of a streaming bundle times what a served step runs (one new step after a
cache), and puts its trunk beside the window trunk of the same shape, on real exported bundles."""

from __future__ import annotations

import pytest
from export_fixtures import small_model

from export.exporter import export_bundle
from export.spec import cache_floats
from loadtests.floor import compare_trunks, compute_floor, computed_heads, describe_trunks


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
    from loadtests.cold_call import GAPS_MS, measure

    result = measure(bundles["window"], repeats=3)
    assert set(result) == {"tokenizer", "trunk"}
    for row in result.values():
        assert set(row) == {f"sleep {g:g} ms" for g in GAPS_MS} | {"busy-wait 10 ms"}
        assert all(ms > 0 for ms in row.values())
