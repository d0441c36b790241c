"""PactPolicy, the in-process inference surface: step by step it gives what the open-loop
evaluation computes over a whole trajectory (policy, odometry and mapping heads), with the
whole window re-tokenized or not, and reset() starts a new context."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from model_fixtures import tiny_config

from model.data import load_episodes
from model.evaluation import rolling_outputs, tokenize_all
from model.inference import PactPolicy
from model.modeling_pact import PactModel

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def episode(dataset):
    return load_episodes(dataset, "val")[0]


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return PactModel(tiny_config()).eval()


@pytest.fixture(scope="module")
def pair_model():
    torch.manual_seed(0)
    return PactModel(tiny_config(lidar_tokenizer="scan_pair")).eval()


@pytest.fixture(scope="module")
def streaming_model():
    torch.manual_seed(0)
    return PactModel(tiny_config(trunk="streaming")).eval()


def _drive(policy: PactPolicy, episode, steps: int) -> list:
    return [policy.step(episode.ranges[t], episode.action[t - 1] if t else None) for t in range(steps)]


@pytest.mark.parametrize(
    ("trunk", "retokenize"),
    [("window", False), ("window", True), ("streaming", False), ("scan_pair", False), ("scan_pair", True)],
    ids=["tokens", "retokenize", "streaming", "scan-pair-tokens", "scan-pair-retokenize"],
)
def test_each_step_equals_the_rolling_evaluation(request, episode, trunk, retokenize):
    """scan_pair: the policy pairs each scan with the one it stepped before, as evaluation does."""
    model = request.getfixturevalue({"window": "model", "streaming": "streaming_model"}.get(trunk, "pair_model"))
    n = 3 * model.cfg.context_steps + 3  # past several windows: a streaming cache has slid by then
    with torch.no_grad():
        out = rolling_outputs(model, tokenize_all(model, episode.ranges[:n]), torch.from_numpy(episode.action[:n]))
        actions = model.heads["policy"](out.state).numpy()
        deltas = model.heads["odometry"](out.prev_state, out.prev_action, out.state).numpy()
        maps = model.heads["mapping"](out.state).numpy()
    for t, step in enumerate(_drive(PactPolicy(model, retokenize=retokenize), episode, n)):
        np.testing.assert_allclose(step.action, actions[t], atol=1e-5)
        np.testing.assert_allclose(step.map_logits, maps[t], atol=1e-5)
        if t == 0:
            assert step.pose_delta is None
        else:
            np.testing.assert_allclose(step.pose_delta, deltas[t], atol=1e-5)


def test_reset_clears_the_context(model, episode):
    policy = PactPolicy(model, heads=("policy", "odometry"))
    first = _drive(policy, episode, 1)[0]
    _drive(policy, episode, 5)
    assert policy.steps_in_window == model.cfg.context_steps  # 6 steps, the window keeps K
    policy.reset()
    assert policy.steps_in_window == 0
    again = policy.step(episode.ranges[0])
    np.testing.assert_array_equal(again.action, first.action)
    assert again.pose_delta is None and again.map_logits is None


def test_the_checked_in_model_loads_and_steps():
    policy = PactPolicy.from_checkpoint(REPO / "model" / "default")
    cfg = policy.model.cfg
    scan = np.full(cfg.scan.num_beams, 3.0, np.float32)
    out = [policy.step(scan, applied=0.0 if t else None) for t in range(2)][-1]
    assert out.action.shape == (1,) and out.pose_delta.shape == (3,)
    assert out.map_logits.shape == (cfg.map_size, cfg.map_size)
    with pytest.raises(ValueError, match="unknown head"):
        PactPolicy(policy.model, heads=("localization",))


def test_a_streaming_backlog_observed_then_read_at_once_equals_stepping(streaming_model, episode):
    stepped = _drive(PactPolicy(streaming_model), episode, 6)[-1]
    policy = PactPolicy(streaming_model)
    for t in range(6):
        policy.observe(episode.ranges[t], episode.action[t - 1] if t else None)
    late = policy.outputs()  # six steps in one trunk call, as a backbone catching up runs them
    np.testing.assert_allclose(late.action, stepped.action, atol=1e-5)
    np.testing.assert_allclose(late.pose_delta, stepped.pose_delta, atol=1e-5)
    policy.reset()
    assert policy.steps_in_window == 0 and policy.step(episode.ranges[0]).pose_delta is None
    with pytest.raises(ValueError, match="cache"):
        PactPolicy(streaming_model, retokenize=True)
