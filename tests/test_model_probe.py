"""Linear probes (model/probe.py): the ridge fit and its scores on targets whose answer is
known, the features' alignment with their steps, and `pact probe` end to end on recorded data."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch
from model_fixtures import tiny_config

from model.checkpoint import save_checkpoint
from model.data import load_episodes, pose_deltas
from model.evaluation import rolling_outputs, tokenize_all
from model.modeling_pact import PactModel
from model.probe import PROBES, episode_features, fit_ridge, predict, score_with_interval

REPO = Path(__file__).resolve().parent.parent


def split_into_episodes(a: np.ndarray, n: int) -> list[np.ndarray]:
    return np.array_split(a, n)


def test_ridge_reads_a_linear_target_and_nothing_from_noise():
    rng = np.random.default_rng(0)
    x_train, x_test = rng.normal(size=(3000, 20)), rng.normal(size=(1000, 20))
    w = rng.normal(size=(20, 3))
    fit = fit_ridge(x_train, x_train @ w + 0.01 * rng.normal(size=(3000, 3)))
    y_test = x_test @ w + 0.01 * rng.normal(size=(1000, 3))
    linear = score_with_interval(split_into_episodes(y_test, 10), split_into_episodes(predict(fit, x_test), 10))
    assert all(0.008 < v < 0.012 for v in linear["rmse"])  # the noise it cannot predict
    assert all(lo <= v <= hi for v, (lo, hi) in zip(linear["rmse"], linear["rmse_ci95"], strict=True))
    assert all(r2 > 0.9999 for r2 in linear["r2"])

    noise_fit = fit_ridge(x_train, rng.normal(size=(3000, 3)))
    y_noise = 2.0 * rng.normal(size=(1000, 3))
    noise = score_with_interval(split_into_episodes(y_noise, 10), split_into_episodes(predict(noise_fit, x_test), 10))
    assert all(abs(r2) < 0.03 for r2 in noise["r2"])
    # No predictive power: the read-out's error is the target's own spread.
    assert all(abs(v / s - 1) < 0.02 for s, v in zip(noise["target_std"], noise["rmse"], strict=True))


def test_features_are_those_of_their_step(dataset):
    torch.manual_seed(0)
    model = PactModel(tiny_config()).eval()
    ep = load_episodes(dataset, "val")[0]
    feats = episode_features(model, ep)
    with torch.no_grad():
        tokens = tokenize_all(model, ep.ranges)
        actions = torch.from_numpy(ep.action)
        action_tokens = model.trunk.action_tokenizer(actions).numpy()
        rolled = rolling_outputs(model, tokens, actions)
    t = 5  # row t - 1 is step t
    tok = feats["tokens"].parts
    assert np.allclose(tok["state"][t - 1], tokens[t]) and np.allclose(tok["prev_state"][t - 1], tokens[t - 1])
    assert np.allclose(tok["prev_action"][t - 1], action_tokens[t - 1])
    trunk = feats["trunk"].parts
    assert np.allclose(trunk["state"][t - 1], rolled.state[t])
    assert np.allclose(trunk["prev_action"][t - 1], rolled.prev_action[t])
    targets = feats["trunk"].targets
    assert np.allclose(targets["pose_delta"][t - 1], pose_deltas(ep.pose)[t])
    assert np.allclose(targets["prev_action"][t - 1], ep.action[t - 1])
    assert all(len(v) == len(ep) - 1 for f in feats.values() for v in (*f.parts.values(), *f.targets.values()))


def test_probe_command_compares_the_run_with_a_random_model(dataset, tmp_path):
    torch.manual_seed(1)
    run = tmp_path / "run"
    save_checkpoint(run, PactModel(tiny_config()))
    out = tmp_path / "probe.json"
    cmd = [sys.executable, "-m", "pact", "probe", str(run), "--data", str(dataset),
           "--train-episodes", "10", "--json", str(out)]  # fmt: skip
    done = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(out.read_text())["probes"]
    assert set(result) == {"run", "random"}
    for levels in result.values():
        assert set(levels) == {"tokens", "trunk"}
        for probes in levels.values():
            assert set(probes) == set(PROBES)
            for r in probes.values():
                assert all(lo <= hi for lo, hi in r["rmse_ci95"]) and all(r2 <= 1 for r2 in r["r2"])
        # Before the trunk, the action token is a small MLP of the action: a linear read-out keeps it.
        assert min(levels["tokens"]["action_kept"]["r2"]) > 0.9
    assert "odometry_from_states" in done.stdout
