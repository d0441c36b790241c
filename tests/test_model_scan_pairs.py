"""The scan-pair tokenizer: it reads (s_{t-1}, s_t), training windows and evaluation give it the
episode's previous scan (the first paired with itself), and it trains. Served: test_server_scan_pairs.py."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from model_fixtures import fit_one_batch, tiny_config

from model.configuration_pact import ConfigError, PactConfig, ScanConfig
from model.data import WindowDataset, load_episodes
from model.evaluation import tokenize_all
from model.modeling_pact import PactModel, ScanPairTokenizer
from model.observations import tokenizer_inputs
from model.training import PactLosses


def _model(**overrides) -> PactModel:
    torch.manual_seed(0)
    return PactModel(tiny_config(lidar_tokenizer="scan_pair", **overrides)).eval()


def test_pairs_are_each_scan_with_the_one_before_and_the_first_with_itself():
    scans = np.arange(4 * 3, dtype=np.float32).reshape(4, 3)
    pairs = tokenizer_inputs(scans, scan_pairs=True)
    assert pairs.shape == (4, 2, 3)
    assert np.array_equal(pairs[:, 1], scans) and np.array_equal(pairs[1:, 0], scans[:-1])
    assert np.array_equal(pairs[0, 0], scans[0])
    assert tokenizer_inputs(scans, scan_pairs=False) is scans


def test_the_token_reads_both_scans_and_leaves_out_what_is_not_a_return():
    model = _model()
    tok = model.state_tokenizer
    assert isinstance(tok, ScanPairTokenizer)
    torch.manual_seed(1)
    now = torch.rand(1, 720) * 4 + 0.5
    before = now + 0.2  # the walls were 0.2 m further one step ago
    with torch.no_grad():
        still, moved = tok(torch.stack([now, now], 1)), tok(torch.stack([before, now], 1))
        nan, inf = now.clone(), now.clone()
        nan[0, ::16], inf[0, ::16] = float("nan"), float("inf")  # kept beams (stride 8) with no return
        t_nan, t_inf = (tok(torch.stack([x, x], 1)) for x in (nan, inf))
        empty = tok(torch.full((1, 2, 720), float("inf")))
    assert not torch.allclose(still, moved)  # the previous scan is part of the token
    assert torch.allclose(t_nan, t_inf) and torch.isfinite(empty).all()  # every kind of no-return alike
    assert not torch.allclose(t_nan, still)


def test_a_full_circle_wraps_around_and_a_partial_scan_does_not():
    assert _model().state_tokenizer.conv[0].padding_mode == "circular"  # 720 beams over 2 pi
    half = ScanConfig(num_beams=360, angle_min=-np.pi / 2, angle_increment=np.pi / 360)
    assert _model(scan=half).state_tokenizer.conv[0].padding_mode == "zeros"


def test_training_windows_carry_the_episodes_previous_scan(dataset):
    episodes = load_episodes(dataset, "train")
    k, ep = 4, episodes[0]
    data = WindowDataset(episodes, k, scan_pairs=True)
    first, second = data[0]["ranges"].numpy(), data[1]["ranges"].numpy()
    assert first.shape == (k, 2, 720)
    assert np.array_equal(first[:, 1], ep.ranges[:k]) and np.array_equal(first[0, 0], ep.ranges[0])
    assert np.array_equal(second[0, 0], ep.ranges[0])  # a window after the first: the scan before it
    nxt = data[len(ep) - k + 1]["ranges"].numpy()  # the next episode's first window
    assert np.array_equal(nxt[0, 0], episodes[1].ranges[0])  # never the last episode's last scan


def test_evaluation_tokens_are_the_pairs_tokens(dataset):
    model = _model()
    ranges = load_episodes(dataset, "val")[0].ranges[:6]
    with torch.no_grad():
        expected = model.state_tokenizer(torch.from_numpy(tokenizer_inputs(ranges, True)))
    assert torch.allclose(tokenize_all(model, ranges), expected)


def test_a_tiny_scan_pair_model_fits_every_term_with_the_scan_state_target(dataset):
    model = _model(state_target="scan").train()
    data = WindowDataset(load_episodes(dataset, "train"), model.cfg.context_steps, scan_pairs=True)
    batch = torch.utils.data.default_collate([data[i] for i in range(0, 128, 8)])
    losses = PactLosses(model, ("state", "action", "odometry", "mapping"))
    with torch.no_grad():  # the scan target's copy reference compares each step's own scans
        scans = torch.nan_to_num(batch["ranges"][..., 1, :: model.cfg.beam_stride], posinf=0.0) / 10.0
        returns = scans[:, 1:] > 0
        copy = (scans[:, :-1] - scans[:, 1:]).square()[returns].mean()
        assert float(losses.eval()(batch)["state_copy"]) == pytest.approx(float(copy), rel=1e-5)
    first, last = fit_one_batch(losses.train(), batch, 150)
    for term in ("action", "state", "odometry", "mapping"):
        assert last[term] < 0.7 * first[term], (term, first[term], last[term])


def test_config_checks_and_old_configs_mean_pointnet():
    with pytest.raises(ConfigError, match="lidar_tokenizer"):
        tiny_config(lidar_tokenizer="voxels")
    old = {k: v for k, v in tiny_config().to_dict().items() if not k.startswith(("lidar_tokenizer", "scan_pair"))}
    assert PactConfig.from_dict(old).lidar_tokenizer == "pointnet"
    with pytest.raises(ConfigError, match="scan_pair needs lidar"):
        tiny_config(observation="rgb", lidar_tokenizer="scan_pair")


def test_he_init_keeps_the_motion_in_a_random_token_and_touches_only_the_tokenizer():
    """PyTorch's default init shrinks every layer, so a random pair token hardly moves with the
    scans; He's keeps the scale. The rest of the model starts the same under either."""
    torch.manual_seed(1)
    now = torch.rand(64, 720) * 4 + 0.5
    pairs, still = torch.stack([now + 0.05, now], 1), torch.stack([now, now], 1)
    models = {init: _model(tokenizer_init=init) for init in ("pytorch", "he")}
    with torch.no_grad():
        motion = {
            k: (m.state_tokenizer(pairs) - m.state_tokenizer(still)).norm(dim=1).mean() for k, m in models.items()
        }
    assert motion["he"] > 20 * motion["pytorch"], motion
    he, default = (dict(m.named_parameters()) for m in models.values())
    for name, p in he.items():
        assert torch.equal(p, default[name]) != name.startswith("state_tokenizer."), name
    with pytest.raises(ConfigError, match="tokenizer_init"):
        tiny_config(tokenizer_init="xavier")
    old = {k: v for k, v in tiny_config().to_dict().items() if k != "tokenizer_init"}
    assert PactConfig.from_dict(old).tokenizer_init == "pytorch"
