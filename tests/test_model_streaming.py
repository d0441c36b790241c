"""The streaming trunk: a step against its cache computes exactly what recomputing the whole
episode computes, attention reaches back W tokens and no further, and the window trunk is untouched."""

from __future__ import annotations

import pytest
import torch
from export_fixtures import lively

from model.configuration_pact import ConfigError, PactConfig, preset
from model.modeling_pact import ROTARY_PERIOD, PactModel, PactTrunk, StreamingTrunk

TOLERANCE = 1e-5


def streaming(seed: int = 0, **overrides) -> StreamingTrunk:
    torch.manual_seed(seed)
    return lively(PactModel(preset("small", trunk="streaming", **overrides)), seed).trunk


def episode(t: int, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(1, t, 128, generator=g), 0.3 * torch.randn(1, t, 1, generator=g)


@torch.no_grad()
def stream(trunk: StreamingTrunk, tokens: torch.Tensor, actions: torch.Tensor, sizes: list[int], cache=None):
    """Run an episode through ``step`` in calls of ``sizes`` steps; returns X(s), X(a_{t-1}) of every step."""
    prev = torch.cat([torch.zeros_like(actions[:, :1]), actions[:, :-1]], dim=1)
    cache = list(cache or trunk.empty_cache(len(tokens)))
    states, acts, t = [], [], 0
    for n in sizes:
        s, a, *cache = trunk.step(tokens[:, t : t + n], prev[:, t : t + n], *cache)
        states.append(s)
        acts.append(a)
        t += n
    return torch.cat(states, 1), torch.cat(acts, 1)


def test_streamed_steps_equal_the_whole_episode_recomputed():
    trunk = streaming().eval()
    k = trunk.cfg.context_steps
    tokens, actions = episode(4 * k)
    with torch.no_grad():
        full = trunk(tokens, actions)
    sizes = [1] * (2 * k) + [3, 5] + [1] * (2 * k - 8)  # one step a call, and two calls of a robot that lagged
    states, acts = stream(trunk, tokens, actions, sizes)
    assert (states - full[:, 0::2]).abs().max() < TOLERANCE
    assert (acts[:, 1:] - full[:, 1:-1:2]).abs().max() < TOLERANCE  # X(a_{t-1}) arrives with step t


def test_a_segment_after_a_cache_equals_the_episode_in_one_piece():
    trunk = streaming().eval()
    tokens, actions = episode(30)
    with torch.no_grad():
        full = trunk(tokens, actions)
        first, cache = trunk.encode(tokens[:, :11], actions[:, :11])
        second = trunk(tokens[:, 11:], actions[:, 11:], cache)
    assert (torch.cat([first, second], 1) - full).abs().max() < TOLERANCE


def test_positions_wrap_around_the_rotary_period_exactly():
    trunk = streaming().eval()
    tokens, actions = episode(20)
    kv, mask, position = trunk.empty_cache(1)
    with torch.no_grad():
        near_the_end = trunk(tokens, actions, (kv, mask, position + ROTARY_PERIOD - 5))
        assert (near_the_end - trunk(tokens, actions)).abs().max() < TOLERANCE


def test_attention_reaches_back_w_tokens_and_no_further():
    trunk = streaming(n_layer=1, attention_window=6).eval()
    tokens, actions = episode(10)
    changed = tokens.clone()
    changed[:, 0] = torch.randn(128)  # s_0 is token 0; with one layer it reaches tokens 0..5 only
    with torch.no_grad():
        before, after = trunk(tokens, actions), trunk(changed, actions)
    moved = (before - after).abs().amax(dim=-1)[0]
    assert (moved[:6] > 1e-3).all() and (moved[6:] == 0).all()


def test_the_action_before_an_episodes_first_scan_is_ignored():
    trunk = streaming().eval()
    tokens, actions = episode(5)
    cache = trunk.empty_cache(1)
    with torch.no_grad():
        outputs = [trunk.step(tokens, torch.full_like(actions, v), *cache)[0] for v in (0.0, 9.0)]
    assert (outputs[0][:, 0] - outputs[1][:, 0]).abs().max() == 0  # only step 0's prev action is masked


def test_a_step_is_causal_in_a_batch_of_robots_with_different_histories():
    trunk = streaming().eval()
    k = trunk.cfg.context_steps
    a_tokens, a_actions = episode(2 * k, seed=2)
    b_tokens, b_actions = episode(2 * k, seed=3)
    alone = [stream(trunk, t, a, [1] * (2 * k))[0] for t, a in ((a_tokens, a_actions), (b_tokens, b_actions))]
    together = stream(trunk, torch.cat([a_tokens, b_tokens]), torch.cat([a_actions, b_actions]), [1] * (2 * k))[0]
    assert (together - torch.cat(alone)).abs().max() < TOLERANCE


def test_the_window_trunk_and_old_configs_are_unchanged():
    assert PactConfig().trunk == "window" and isinstance(PactModel(preset("small")).trunk, PactTrunk)
    old = preset("small").to_dict()
    del old["trunk"], old["attention_window"]  # a config written before the streaming trunk existed
    assert PactConfig.from_dict(old).trunk == "window"
    keys = set(PactModel(preset("small")).trunk.state_dict())
    assert "global_pos.weight" in keys and "blocks.0.attn.qkv.weight" in keys
    cfg = preset("small", trunk="streaming")
    assert (cfg.window_tokens, cfg.cache_tokens) == (2 * cfg.context_steps, 2 * cfg.context_steps - 1)
    with pytest.raises(ConfigError, match="even head width"):
        preset("small", trunk="streaming", n_embd=120, n_head=8)
    with pytest.raises(ConfigError, match="trunk must be"):
        preset("small", trunk="ring")
