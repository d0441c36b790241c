"""A streaming trunk exports as a step graph with its cache as inputs and outputs, and the
graph run step by step over a long episode gives what PyTorch gives recomputing it whole."""

from __future__ import annotations

import json

import numpy as np
import pytest
from export_fixtures import small_model

from export.bundle import load_bundle
from export.exporter import ExportError, export_bundle
from export.spec import STEPS, cache_floats, empty_cache
from export.verify import TOLERANCE, streamed_episode
from model.configuration_pact import preset
from model.modeling_pact import PactModel


@pytest.fixture(scope="module")
def streaming_bundle(tmp_path_factory):
    model = small_model(trunk="streaming")
    return model, export_bundle(model, tmp_path_factory.mktemp("streaming") / "bundle")


def test_the_step_graph_matches_pytorch_on_every_case_and_a_whole_episode(streaming_bundle):
    model, out = streaming_bundle
    cases = json.loads((out / "manifest.json").read_text())["verification"]["cases"]
    trunk = [c for c in cases if c["graph"] == "trunk"]
    assert {c["inputs"] for c in trunk} == {"random", "realistic", "episode"}
    assert all(c["max_abs_diff"] <= TOLERANCE for c in cases)
    assert all(c["max_abs_output"] > 0.05 for c in trunk)  # outputs large enough for the check to mean something


def test_a_long_episode_streamed_through_onnx_runtime_in_calls_of_one_and_three_steps(streaming_bundle):
    model, out = streaming_bundle
    graph = load_bundle(out, graphs=["trunk"], cache=False).trunk
    rng = np.random.default_rng(4)
    k = model.cfg.context_steps
    tokens = rng.standard_normal((5 * k, model.cfg.n_embd)).astype(np.float32)
    actions = rng.normal(0, 0.3, (5 * k, 1)).astype(np.float32)
    diff, scale = streamed_episode(model.trunk, graph, tokens, actions)
    assert diff <= TOLERANCE and scale > 0.05


def test_the_step_graph_takes_any_number_of_new_steps_and_states_its_cache_size(streaming_bundle):
    model, out = streaming_bundle
    bundle = load_bundle(out, graphs=["trunk"], cache=False)
    spec = bundle.trunk.spec
    assert [t.name for t in spec.inputs] == ["state_tokens", "prev_actions", "past_kv", "past_mask", "past_position"]
    assert spec.inputs[0].shape[1] == STEPS
    cfg = model.cfg
    for steps in (1, cfg.context_steps):
        cache = empty_cache(spec, 2)
        states, acts, kv, mask, position = bundle.trunk.run(
            np.zeros((2, steps, cfg.n_embd)), np.zeros((2, steps, 1)), *cache
        )
        assert states.shape == acts.shape == (2, steps, cfg.n_embd)
        assert kv.shape == cache[0].shape and list(position) == [2 * steps] * 2
        assert mask.sum(axis=1).tolist() == [min(2 * steps - 1, cfg.cache_tokens)] * 2  # the first action is no token
    assert kv[0].size == cache_floats(cfg) == cfg.n_layer * 2 * (2 * cfg.context_steps - 1) * cfg.n_embd


def test_the_paper_depth_exports_and_verifies(tmp_path):
    model = PactModel(preset("paper", trunk="streaming", n_layer=24)).eval()
    out = export_bundle(model, tmp_path / "paper")
    cases = json.loads((out / "manifest.json").read_text())["verification"]["cases"]
    assert any(c["inputs"] == "episode" for c in cases) and all(c["max_abs_diff"] <= TOLERANCE for c in cases)


def test_variants_are_refused_for_a_streaming_trunk(tmp_path):
    with pytest.raises(ExportError, match="streaming"):
        export_bundle(small_model(trunk="streaming"), tmp_path / "b", int8=True)
