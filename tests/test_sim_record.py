"""Recording options for imitation data: DART (`--dart-noise`: the car executes a perturbed
steering, recorded as `action`; the expert's clean steering is kept as `expert_action`) and
waypoints (`--waypoint-radius`: a reached goal is replaced, so an episode never ends at a goal).
Data stay a function of (seed, episode)."""

import math

import numpy as np
import pytest

from sim.car import CarParams, bicycle_step
from sim.dataset import open_dataset
from sim.maps import load_map_yaml
from sim.record import RecordConfig, SteeringPerturbation, make_perturbation, record_dataset
from sim.simulator import Simulator

DART = {"episodes": 3, "seed": 11, "max_steps": 200, "min_goal_distance": 8.0, "dart_noise": 0.1, "dart_hold_s": 0.5}


@pytest.fixture(scope="module")
def dart(tmp_path_factory, small_office):
    out = tmp_path_factory.mktemp("dart") / "office"
    record_dataset(small_office, out, RecordConfig(workers=1, **DART), map_source="procedural", progress=False)
    return out


def test_the_car_drives_the_perturbed_steering_and_the_label_is_the_experts(dart):
    """action = what moved the car (expert + the episode's own perturbation, clamped);
    expert_action = the expert's steering at the pose the car was really in."""
    ds = open_dataset(dart)
    cfg = RecordConfig(workers=1, **DART)
    assert ds.meta["record"]["dart_noise"] == 0.1 and ds.meta["record"]["dart_hold_s"] == 0.5
    ep = ds.load("ep_000000")
    pose, action, label = (np.asarray(a, dtype=np.float64) for a in (ep.pose, ep.action[:, 0], ep.expert_action[:, 0]))
    perturbation = make_perturbation(cfg, 0)
    limit = CarParams().max_steer
    np.testing.assert_allclose(action, np.clip(label + [perturbation() for _ in label], -limit, limit), atol=1e-6)
    assert np.abs(action - label).mean() > 0.03
    sim = Simulator(load_map_yaml(dart / "map.yaml"), seed=0)
    sim.reset(start=pose[0], goal=ep.info["goal"])
    label_matches = []
    for t in range(len(ep) - 1):
        nxt = bicycle_step(*pose[t], action[t], 2.5, 0.33, 1 / 13)
        assert np.allclose(nxt[:2], pose[t + 1, :2], atol=1e-4)  # the executed steering moved the car
        sim.pose, sim.steering = pose[t].copy(), (action[t - 1] if t else 0.0)
        label_matches.append(sim.expert_action() == pytest.approx(label[t]))
    assert np.mean(label_matches) > 0.95  # float32 poses may tip a near-tie between two candidates


def test_same_data_with_more_workers_and_the_same_starts_as_without_dart(tmp_path, dart, small_office):
    two = RecordConfig(workers=2, **DART)
    record_dataset(small_office, tmp_path / "w2", two, map_source="procedural", progress=False)
    clean = RecordConfig(workers=1, **{**DART, "dart_noise": 0.0})
    record_dataset(small_office, tmp_path / "clean", clean, map_source="procedural", progress=False)
    a, b, c = open_dataset(dart), open_dataset(tmp_path / "w2"), open_dataset(tmp_path / "clean")
    for name in a.episode_names():
        np.testing.assert_array_equal(a.load(name).ranges, b.load(name).ranges)
        np.testing.assert_array_equal(a.load(name).action, b.load(name).action)
        np.testing.assert_array_equal(a.load(name).expert_action, b.load(name).expert_action)
        assert a.load(name).info["start"] == c.load(name).info["start"]  # DART draws from its own stream
        assert a.load(name).info["goal"] == c.load(name).info["goal"]
    assert not np.array_equal(a.load("ep_000000").pose, c.load("ep_000000").pose)
    assert make_perturbation(clean, 0) is None and c.load("ep_000000").expert_action is None


def test_perturbation_has_the_configured_std_and_correlation_time():
    dt, hold = 1 / 13, 0.5
    p = SteeringPerturbation(0.1, hold, dt, np.random.default_rng(0))
    x = np.array([p() for _ in range(100_000)])
    assert x.std() == pytest.approx(0.1, rel=0.05)
    lag1 = np.corrcoef(x[:-1], x[1:])[0, 1]
    assert lag1 == pytest.approx(math.exp(-dt / hold), abs=0.01)


@pytest.mark.parametrize(
    "bad",
    [
        {"dart_noise": -0.1},
        {"dart_hold_s": 0.0},
        {"waypoint_radius": -1.0},
        {"expert": "explore"},
        {"expert": "wander", "waypoint_radius": 3.0},
        {"speed_spread": -0.5},
        {"speed_spread": 2.5},  # would reach a standstill
    ],  # fmt: skip
)
def test_bad_settings_are_refused(bad):
    with pytest.raises(ValueError, match="dart|waypoint|expert|speed_spread"):
        RecordConfig(**bad)


def test_waypoints_replace_the_goal_so_episodes_end_only_at_a_crash_or_the_step_limit(tmp_path, small_office):
    cfg = RecordConfig(episodes=2, seed=3, workers=1, max_steps=400, min_goal_distance=8.0, waypoint_radius=2.0)
    record_dataset(small_office, tmp_path / "wp", cfg, map_source="procedural", progress=False)
    ds = open_dataset(tmp_path / "wp")
    assert ds.meta["record"]["waypoint_radius"] == 2.0
    for name in ds.episode_names():
        ep = ds.load(name)
        goals, pose = np.array(ep.info["goals"]), np.asarray(ep.pose, dtype=np.float64)
        assert len(goals) >= 2 and ep.info["goal"] == ep.info["goals"][-1]
        assert ep.status == "timeout" and len(ep) == 400
        for goal in goals[:-1]:  # every goal but the last was driven to, then replaced
            assert np.hypot(*(pose[:, :2] - goal).T).min() < 2.0 + 0.2  # one step is 0.19 m
        assert np.hypot(*(pose[-1, :2] - goals[-1])) > 2.0 - 0.2


def test_a_wandering_recording_says_so_and_has_no_goal_endings(tmp_path, small_office):
    cfg = RecordConfig(episodes=2, seed=3, workers=1, max_steps=200, min_goal_distance=8.0, expert="wander")
    meta = record_dataset(small_office, tmp_path / "wander", cfg, map_source="procedural", progress=False)
    assert meta["expert"]["objective"] == "wander" and meta["record"]["expert"] == "wander"
    assert meta["status_counts"]["goal"] == 0


def test_a_speed_spread_gives_each_episode_its_own_constant_speed_and_the_same_starts(tmp_path, small_office):
    base = {"episodes": 3, "seed": 5, "workers": 1, "max_steps": 60, "min_goal_distance": 8.0}
    cfg = RecordConfig(speed_spread=1.0, **base)
    meta = record_dataset(small_office, tmp_path / "spread", cfg, map_source="procedural", progress=False)
    record_dataset(small_office, tmp_path / "fixed", RecordConfig(**base), map_source="procedural", progress=False)
    assert meta["car"]["speed"] == 2.5 and meta["car"]["speed_spread"] == 1.0
    spread, fixed = open_dataset(tmp_path / "spread"), open_dataset(tmp_path / "fixed")
    speeds = []
    for name in spread.episode_names():
        ep = spread.load(name)
        assert len(set(ep.speed.tolist())) == 1 and 1.5 <= ep.speed[0] <= 3.5
        step = np.hypot(*np.diff(np.asarray(ep.pose[:, :2], np.float64), axis=0).T)  # m per scan
        assert step[:10] == pytest.approx(ep.speed[0] / 13, rel=0.02)  # the car really drives that fast
        assert ep.info["start"] == fixed.load(name).info["start"]  # the speed has its own stream
        speeds.append(float(ep.speed[0]))
    assert len(set(speeds)) == 3 and all(fixed.load(n).speed[0] == 2.5 for n in fixed.episode_names())


def test_training_windows_feed_the_executed_steering_and_target_the_label(dart):
    from model.data import WindowDataset, load_episodes

    window = WindowDataset(load_episodes(dart, None), context_steps=4)[0]
    ep = open_dataset(dart).load("ep_000000")
    np.testing.assert_array_equal(window["action"].numpy(), ep.action[:4])  # the trunk's input
    np.testing.assert_array_equal(window["action_target"].numpy(), ep.expert_action[:4])  # the policy's label
