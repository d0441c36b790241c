"""The checked-in default model (model/default/): its stored metrics beat the trivial baselines,
and so does the model itself on freshly generated held-out episodes.

The margins asserted are the ones the model really has (docs/model.md, measured on the run that
was published and on the fresh data below): odometry far better than integrating zero motion,
closed-loop driving many times longer than driving straight, the local map better than the mean
map, clearly so on the cells the scan observes. The policy was trained on DART data (recoveries
from perturbed states), and its open-loop error on clean expert steps is no better than steering
0 (within 10%): closed loop, not the open-loop error, is what it was made for.
"""

import json
from pathlib import Path

import pytest
from model_fixtures import record

from model.checkpoint import load_checkpoint
from model.evaluation import evaluate_run

DEFAULT = Path(__file__).parents[1] / "model" / "default"


def beats_baselines(
    m: dict, ate_factor: float, closed_loop_factor: float, action_factor: float, observed_map_factor: float
) -> None:
    assert m["ate_m"] < ate_factor * m["ate_zero_motion_m"], (m["ate_m"], m["ate_zero_motion_m"])
    # the odometry head registers the scans: under ICP on the same scans
    assert m["ate_m"] < m["ate_icp_m"], (m["ate_m"], m["ate_icp_m"])
    assert m["map_mse"] < m["map_mse_mean_map"], (m["map_mse"], m["map_mse_mean_map"])
    observed, mean_map = m["map_mse_observed"], m["map_mse_observed_mean_map"]
    assert observed < observed_map_factor * mean_map, (observed, mean_map)
    # on the known cells the scan observes, better than one raycast of it (the head reads the scan)
    assert observed < m["map_mse_observed_scan_lookup"], (observed, m["map_mse_observed_scan_lookup"])
    assert m["action_mae_rad"] < action_factor * m["action_mae_straight_rad"]
    driven, straight = m["closed_loop"]["metres_mean"], m["closed_loop_straight"]["metres_mean"]
    assert driven > closed_loop_factor * straight, (driven, straight)


def test_checked_in_metrics_beat_the_baselines():
    metrics = json.loads((DEFAULT / "metrics.json").read_text())
    m = metrics["eval"]
    assert m["trajectories"] >= 30 and m["closed_loop"]["deployments"] >= 20
    # The backbone and the other heads come from a joint run on the offices and the randomized scanners;
    # the mapping head, the odometry head (given the scan registration), then the mapping head again
    # were finetuned on that frozen backbone (model/default/README.md, "Recipe").
    settings, odometry = metrics["settings"], metrics["init_run"]["settings"]
    assert (settings["mode"], settings["task"], settings["freeze"]) == ("finetune", "mapping", True)
    assert (odometry["task"], odometry["freeze"], odometry["odometry_registers_scans"]) == ("odometry", True, True)
    assert metrics["init_run"]["init_run"]["settings"]["task"] == "mapping"
    joint = metrics["init_run"]["init_run"]["init_run"]["settings"]
    assert joint["mode"] == "joint" and any("data/rand/" in d for d in joint["add_data"])
    assert settings["data"] == "data/office_dart_200" and any("data/rand/" in d for d in settings["add_data"])
    # the backbone learned from every randomized rate, not the simulator's 13 Hz alone
    backbone_rates = {s["scan_rate_hz"] for s in metrics["data"]["sensors"] if s.get("backbone", True)}
    assert backbone_rates == {4.3, 5.5, 10.0, 13.0, 25.0, 40.0}, backbone_rates
    assert m["data"] == "data/office_200"  # held out: clean expert episodes the training never saw
    # measured: ATE 0.0009 x zero motion and 0.055 x ICP's, 43x the metres of driving straight, action MAE
    # 0.95 x steering 0, observed-cell map MSE 0.15 x the mean map's and 0.78 x the scan lookup's
    beats_baselines(m, ate_factor=0.05, closed_loop_factor=10.0, action_factor=1.2, observed_map_factor=0.9)


@pytest.mark.timeout(240)
def test_default_model_on_fresh_held_out_data(tmp_path):
    model, _ = load_checkpoint(DEFAULT)
    assert model.cfg.preset == "small"
    # Same office as the training data (procedural seed 0), episodes it never saw (seed 999).
    data = record(tmp_path / "held_out", episodes=20, max_steps=300, map_seed=0, seed=999)
    m = evaluate_run(
        model,
        str(data),
        splits=("train", "val", "test"),
        trajectory_steps=50,
        deployments=5,
        max_steps=600,
        seed=50_000,
    )
    assert m["trajectories"] >= 30
    # measured: ATE 0.0008 x zero motion and 0.037 x ICP's, 9.3x the metres of driving straight, action MAE
    # 0.86 x steering 0, observed-cell map MSE 0.14 x the mean map's and 0.78 x the scan lookup's
    beats_baselines(m, ate_factor=0.1, closed_loop_factor=3.0, action_factor=1.1, observed_map_factor=0.9)
