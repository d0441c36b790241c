"""Evaluation: the rolling window, ATE, closed-loop driving with delay, and the CLI end to end."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from model_fixtures import record, tiny_config

from model.data import load_episodes
from model.evaluation import (
    RollingPolicy,
    StraightPolicy,
    ate,
    closed_loop,
    drive,
    evaluate_run,
    rolling_outputs,
    segments,
    simulator_factory,
    split_delay,
    tokenize_all,
)
from model.modeling_pact import PactModel


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return PactModel(tiny_config()).eval()


def test_rolling_window_equals_each_window_run_on_its_own(model, dataset):
    ep = load_episodes(dataset, "val")[0]
    k = model.cfg.context_steps
    tokens, actions = tokenize_all(model, ep.ranges), torch.from_numpy(ep.action)
    out = rolling_outputs(model, tokens, actions, chunk=5)
    with torch.no_grad():
        for t in (1, k - 1, k, k + 3, len(ep) - 1):
            s = max(0, t - k + 1)
            xs, xa = model.split(model.trunk(tokens[None, s : t + 1], actions[None, s : t + 1]))
            assert torch.allclose(out.state[t], xs[0, -1], atol=1e-5)
            assert torch.allclose(out.prev_state[t], xs[0, -2], atol=1e-5)
            assert torch.allclose(out.prev_action[t], xa[0, -2], atol=1e-5)


def test_open_loop_metrics_and_baselines(model, dataset):
    metrics = evaluate_run(model, str(dataset), trajectory_steps=30, deployments=0)
    assert metrics["trajectories"] == len(segments(load_episodes(dataset, "val") + load_episodes(dataset, "test"), 30))
    for key in ("ate_m", "ate_zero_motion_m", "map_mse", "map_mse_mean_map", "action_mae_rad"):
        assert np.isfinite(metrics[key]) and metrics[key] >= 0, key
    assert metrics["ate_zero_motion_m"] > 1.0  # the car really moved over 30 steps at 2.5 m/s
    assert metrics["ate_dead_reckoning_m"] < 1e-3  # at one constant speed the steering alone gives the motion
    # ICP on the same trajectories, from the same first poses; RPE beside every ATE.
    assert metrics["ate_icp_m"] < 0.1 * metrics["ate_zero_motion_m"] and metrics["icp"]["failed_matches"] == 0
    for name in ("", "_zero_motion", "_dead_reckoning", "_icp"):
        assert metrics[f"rpe_trans{name}_pct"] >= 0 and metrics[f"rpe_rot{name}_deg_per_m"] >= 0, name
    assert 80 < metrics["rpe_trans_zero_motion_pct"] < 110  # standing still misses all of each segment
    assert metrics["rpe_trans_icp_pct"] < 5
    items = metrics["per_trajectory"]
    assert {"ate_m", "ate_icp_m", "rpe_trans_icp_pct", "action_mae_rad", "map_mse"} <= set(items)
    assert all(len(v) == metrics["trajectories"] for v in items.values())
    assert np.mean(items["ate_icp_m"]) == pytest.approx(metrics["ate_icp_m"])
    # The scan lookup (a raycast, calibrated on the same steps) knows the cells the scan sees.
    assert 0.1 < metrics["map_observed_fraction"] < 0.9
    assert metrics["map_mse_observed_scan_lookup"] < 0.8 * metrics["map_mse_observed_mean_map"]
    # Cells a beam passes through are free (bar a cell a wall corner pokes into): the lookup is
    # nearly exact there, and the split's two kinds add up to the observed cells' error.
    assert metrics["map_mse_free_scan_lookup"] < 0.02
    hit_share = metrics["map_hit_fraction"] / metrics["map_observed_fraction"]
    split = hit_share * metrics["map_mse_hit"] + (1 - hit_share) * metrics["map_mse_free"]
    assert split == pytest.approx(metrics["map_mse_observed"], rel=1e-6)


def test_map_scores_leave_unknown_cells_out_and_pair_up_per_trajectory():
    """Two trajectories' maps: the unknown cells are never scored, whatever is predicted there;
    the mean map is fitted on both, so the per-trajectory lists pool back to the summary."""
    from model.evaluation import EpisodeResult, MapScores
    from sim.labels import LABEL_FREE, LABEL_OCCUPIED, LABEL_UNKNOWN
    from sim.localmap import FREE, HIT, UNOBSERVED

    def result(occupied: bool, probs: float) -> EpisodeResult:
        labels = np.full((2, 64, 64), LABEL_FREE, np.uint8)
        labels[:, :8] = LABEL_OCCUPIED if occupied else LABEL_FREE
        labels[:, 32:] = LABEL_UNKNOWN
        cells = np.full((2, 64, 64), FREE, np.uint8)
        cells[:, :8], cells[:, 16:] = HIT, UNOBSERVED
        return EpisodeResult("t", 0.0, 0.0, np.zeros(2), np.zeros(2), np.full((2, 64, 64), probs, np.float32),
                             labels, cells, np.zeros((2, 3)), np.zeros((2, 3)))  # fmt: skip

    results = [result(True, 0.0), result(False, 0.0)]
    scores = MapScores(results)
    pooled, each = scores.summary(), scores.per_trajectory()
    assert pooled["map_known_fraction"] == pytest.approx(0.5)
    # Known cells: rows 0-7 (the only cells ever occupied) and 8-31; the model says 0 everywhere.
    assert each["map_mse"] == pytest.approx([8 / 32, 0.0]) and pooled["map_mse"] == pytest.approx(4 / 32)
    assert each["map_mse_mean_map"] == pytest.approx([0.25 * 8 / 32, 0.25 * 8 / 32])  # rows 0-7 at 0.5
    assert pooled["map_mse_hit_scan_lookup"] == pytest.approx(0.25)  # hit cells: occupied half the time
    assert pooled["map_mse_observed"] == pytest.approx(8 / 16 / 2) and pooled["map_observed_fraction"] == 0.5
    unknown_probed = [result(True, 0.0), result(False, 0.0)]
    for r in unknown_probed:
        r.map_probs[:, 32:] = 1.0  # confidently wrong where nothing is known: not scored
    assert MapScores(unknown_probed).summary() == pooled


def test_closed_loop_drives_until_a_crash_and_delay_holds_actions(dataset):
    make_sim = simulator_factory(str(dataset), None)
    metres, crashed = drive(make_sim(3), StraightPolicy(), max_steps=2000)
    assert crashed and 0 < metres < 2000 * 2.5 / 13  # straight ahead always meets a wall in an office

    class Recorder(StraightPolicy):
        def __init__(self):
            self.applied_actions, self.n = [], 0

        def act(self, scan):
            self.n += 1
            return 0.01 * self.n

        def applied(self, action):
            self.applied_actions.append(action)

    rec = Recorder()
    drive(make_sim(3), rec, max_steps=5, delay_steps=2)
    assert rec.applied_actions == pytest.approx([0.0, 0.0, 0.01, 0.02, 0.03])
    result = closed_loop(make_sim, StraightPolicy(), deployments=2, max_steps=50, delay_s=0.03)
    assert result["delay_steps"] == 0 and result["delay_within_step_s"] == pytest.approx(0.03)
    assert result["deployments"] == 2
    assert len(result["metres"]) == 2 and result["metres_mean"] == pytest.approx(np.mean(result["metres"]), abs=0.01)
    assert result["metres_sem"] == pytest.approx(np.std(result["metres"], ddof=1) / np.sqrt(2), abs=0.01)


def test_dead_reckoning_misses_what_a_per_episode_speed_adds(tmp_path, small_office):
    from model.evaluation import dead_reckoning
    from sim.record import RecordConfig, record_dataset

    cfg = RecordConfig(episodes=20, seed=2, max_steps=40, min_goal_distance=8.0, speed_spread=1.0)
    record_dataset(small_office, tmp_path / "spread", cfg, map_source="procedural", progress=False)
    trajs = segments(load_episodes(tmp_path / "spread", "val") + load_episodes(tmp_path / "spread", "test"), 30)
    poses = dead_reckoning(str(tmp_path / "spread"), trajs)
    assert np.mean([ate(p[:, :2], t.pose[:, :2]) for p, t in zip(poses, trajs, strict=True)]) > 0.05


def imported_like(src: Path, dst: Path) -> Path:
    """A copy of a recording as a robot log imported without a map and without commands looks:
    no map.yaml, no map labels, no ``record``, actions all zero with their source saying so."""
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("map.*", "local_map.npy"))
    meta = json.loads((dst / "meta.json").read_text())
    del meta["record"]
    meta |= {"map": None, "map_labels": False, "action": {**meta["action"], "source": "none recorded"}}
    (dst / "meta.json").write_text(json.dumps(meta))
    for action in dst.glob("episodes/*/action.npy"):
        np.save(action, np.zeros_like(np.load(action)))
    return dst


def test_a_log_without_map_or_commands_skips_the_closed_loop_and_the_action_metrics(model, dataset, tmp_path):
    data = imported_like(dataset, tmp_path / "log")
    metrics = evaluate_run(model, str(data), trajectory_steps=30, deployments=2)
    assert "closed_loop" not in metrics and "cannot score the policy" in metrics["closed_loop_skipped"]
    assert "action_mae_rad" not in metrics and "none recorded" in metrics["action_metrics_left_out"]
    assert "action_mae_rad" not in metrics["per_trajectory"] and "map_mse" not in metrics
    assert "ate_dead_reckoning_m" not in metrics  # an imported log's car speed is a setting, not a measurement
    assert metrics["ate_icp_m"] < 0.1 * metrics["ate_zero_motion_m"]
    driven = evaluate_run(model, str(data), trajectory_steps=30, deployments=1, max_steps=20, map_source="procedural")
    assert "closed_loop" not in driven  # another map does not give its policy head anything to have learned


def test_icp_reads_another_scanners_native_scans_while_the_model_reads_them_resampled(model, dataset, tmp_path):
    """A 180-degree SICK-like scanner (361 beams, 80 m) raycast at every recorded pose: the model
    gets its own 720 beams resampled from them, ICP the 361 as recorded."""
    import dataclasses

    from sim.dataset import open_dataset, write_episode, write_meta
    from sim.scanners import scanner
    from sim.simulator import Simulator, load_map

    sick = scanner("sick-lms5xx").layout()
    src, dst = open_dataset(dataset), tmp_path / "sick"
    sim = Simulator(load_map(str(dataset / "map.yaml")))
    dst.mkdir()
    shutil.copy(dataset / "map.yaml", dst / "map.yaml")
    shutil.copy(dataset / "map.png", dst / "map.png")
    for name in src.episode_names("val") + src.episode_names("test"):
        ep = src.load(name)
        scans = []
        for pose in ep.pose:
            sim.pose = np.asarray(pose, np.float64)
            scans.append(sim.scan_of(sick))
        write_episode(dst, dataclasses.replace(ep, ranges=np.stack(scans)), map_labels=src.map_labels)
    write_meta(dst, {**src.meta, "sensor": dataclasses.asdict(sick)})
    assert open_dataset(dst).load(src.episode_names("val")[0]).ranges.shape[1] == 361
    metrics = evaluate_run(model, str(dst), trajectory_steps=30, deployments=0)
    assert metrics["icp"]["failed_matches"] == 0 and np.isfinite(metrics["ate_m"])
    assert metrics["ate_icp_m"] < 0.1 * metrics["ate_zero_motion_m"]


def test_empty_splits_are_named_and_skipped_and_all_empty_is_an_error(model, tmp_path):
    data = record(tmp_path / "train_only", episodes=3, max_steps=40)  # episodes 0-2: all in train
    metrics = evaluate_run(model, str(data), splits=("train", "val", "test"), trajectory_steps=30, deployments=0)
    assert metrics["splits"] == ["train"] and metrics["empty_splits"] == ["val", "test"]
    assert metrics["trajectories"] == len(segments(load_episodes(data, "train"), 30))
    with pytest.raises(ValueError, match="no episodes in split"):
        evaluate_run(model, str(data), splits=("val", "test"), deployments=0)


@pytest.mark.timeout(120)
def test_cli_eval_prints_icp_and_rpe_draws_the_trajectories_and_refuses_empty_splits(model, tmp_path):
    from model.checkpoint import save_checkpoint

    run = save_checkpoint(tmp_path / "run", model)
    data = record(tmp_path / "train_only", episodes=3, max_steps=40)
    pact = [sys.executable, "-m", "pact", "eval", str(run), "--data", str(data), "--deployments", "0"]
    done = subprocess.run([*pact, "--splits", "train,val", "--trajectory-steps", "30", "--figures",
                           str(tmp_path / "fig")], capture_output=True, text=True, timeout=100)  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(done.stdout[done.stdout.index("{") :])
    for key in ("ate_m", "ate_icp_m", "ate_zero_motion_m", "rpe_trans_pct", "rpe_rot_icp_deg_per_m"):
        assert np.isfinite(result[key]), key
    assert len(result["per_trajectory"]["ate_icp_m"]) == result["trajectories"]
    assert "note: empty splits: ['val']" in done.stderr
    assert (tmp_path / "fig" / "model_trajectories.png").stat().st_size > 10_000
    empty = subprocess.run([*pact, "--splits", "val,test"], capture_output=True, text=True, timeout=100)
    assert empty.returncode == 2 and empty.stdout == ""
    assert empty.stderr.strip().count("\n") == 0 and "no episodes in split(s) val, test" in empty.stderr


def test_a_delay_is_whole_scans_plus_a_switch_inside_the_next_step():
    assert split_delay(0.0, 1 / 13) == (0, 0.0)
    steps, within = split_delay(0.1, 1 / 13)
    assert steps == 1 and within == pytest.approx(0.1 - 1 / 13)
    assert split_delay(2 / 13, 1 / 13) == (2, pytest.approx(0.0, abs=1e-9))
    with pytest.raises(ValueError, match="delay"):
        split_delay(-0.01, 1 / 13)


def test_a_late_command_takes_over_inside_the_step(small_office):
    """The car holds its previous steering for switch_after s, then the new one: the pose lies
    between driving the whole step with either, and matches the two arcs driven in turn."""
    from sim.car import bicycle_step
    from sim.simulator import SimError, Simulator

    def after(steer: float, switch_after: float) -> np.ndarray:
        sim = Simulator(small_office, seed=4)
        sim.reset()
        sim.steering = 0.0
        start = sim.pose.copy()
        return start, sim.step(steer, switch_after=switch_after).pose

    start, late = after(0.3, 0.05)
    _, on_time = after(0.3, 0.0)
    x, y, th = bicycle_step(*start, 0.0, 2.5, 0.33, 0.05)
    expected = bicycle_step(x, y, th, 0.3, 2.5, 0.33, 1 / 13 - 0.05)
    np.testing.assert_allclose(late, expected, atol=1e-9)
    assert 0 < late[2] - start[2] < on_time[2] - start[2]  # it turned, but less than on time
    with pytest.raises(SimError, match="switch_after"):
        Simulator(small_office, seed=4).step(0.1, switch_after=0.1)


def test_rolling_policy_tokenizes_each_scan_once(model, dataset):
    policy = RollingPolicy(model)
    sim = simulator_factory(str(dataset), None)(0)
    sim.reset()
    for _ in range(model.cfg.context_steps + 2):
        a = policy.act(sim.scan())
        policy.applied(a)
        sim.step(a)
    assert policy.pact.steps_in_window == model.cfg.context_steps and np.isfinite(a)


def test_a_model_of_another_scanner_drives_the_simulator_on_its_resampled_scans(dataset):
    """Closed loop with a 360-beam model: the simulator's 720-beam scans reach it resampled onto
    its beams, as a served scan would (sim.sensor.resample_ranges), and it drives."""
    from model.configuration_pact import ScanConfig
    from model.inference import PactPolicy
    from sim.sensor import BeamLayout, resample_ranges

    cfg = tiny_config()
    other = PactModel(cfg.replace(scan=ScanConfig(360, cfg.scan.angle_min, 2 * cfg.scan.angle_increment)))
    policy, direct, applied = RollingPolicy(other), PactPolicy(other, heads=("policy",)), None
    layout = other.cfg.scan.layout()
    sim = simulator_factory(str(dataset), None)(0)
    sim.reset()
    for _ in range(5):
        scan = sim.scan()
        a = policy.act(scan)
        assert a == direct.step(resample_ranges(scan, BeamLayout.default(), layout), applied).action[0]
        policy.applied(applied := a)
        sim.step(a)


@pytest.mark.slow  # 13 s on a lightly loaded 2-core machine, ~60 s on a busy one
@pytest.mark.timeout(240)
def test_cli_pretrain_finetune_eval_end_to_end(dataset, tmp_path):
    pact = [sys.executable, "-m", "pact"]
    small = ["--layers", "1", "--context", "4", "--steps", "3", "--batch-size", "8", "--workers", "2"]

    def run(*args):
        done = subprocess.run([*pact, *args], capture_output=True, text=True, timeout=200)
        assert done.returncode == 0, done.stderr[-2000:]
        return done.stdout

    run("train", "pretrain", "--data", str(dataset), "--out", str(tmp_path / "pre"), *small)
    run("train", "finetune", "--task", "mapping", "--init", str(tmp_path / "pre"), "--freeze", "--data", str(dataset),
        "--out", str(tmp_path / "ft"), "--steps", "2", "--batch-size", "8",
        "--publish", str(tmp_path / "pub"))  # fmt: skip
    assert {p.name for p in (tmp_path / "pub").iterdir()} == {"config.json", "model.safetensors", "metrics.json"}
    reshaped = subprocess.run([*pact, "train", "finetune", "--task", "mapping", "--init", str(tmp_path / "pre"),
                               "--data", str(dataset), "--out", str(tmp_path / "ft2"), "--mapping-decoder", "polar"],
                              capture_output=True, text=True)  # fmt: skip
    assert reshaped.returncode == 2 and "--mapping-decoder shape a model from scratch" in reshaped.stderr
    out = run("eval", str(tmp_path / "ft"), "--data", str(dataset), "--deployments", "1", "--max-steps", "30",
              "--figures", str(tmp_path / "fig"), "--save")  # fmt: skip
    result = json.loads(out[out.index("{") :])
    assert result["closed_loop"]["deployments"] == 1 and "closed_loop_straight" in result
    assert json.loads((tmp_path / "ft" / "metrics.json").read_text())["eval"]["ate_m"] == result["ate_m"]
    figures = {"model_trajectories.png", "model_local_maps.png", "model_attention.png", "model_map_errors.png"}
    assert {p.name for p in (tmp_path / "fig").iterdir()} >= figures
    bad = subprocess.run(
        [*pact, "eval", str(tmp_path / "nope"), "--data", str(dataset)], capture_output=True, text=True
    )
    assert bad.returncode != 0 and "checkpoint directory not found" in bad.stderr + bad.stdout


def test_paired_differences_say_worse_only_beyond_their_standard_error():
    from model.compare import paired

    a = [1.0, 2.0, 3.0, 4.0]
    noisy = paired("ate_m", a, [1.1, 1.9, 3.1, 3.9])  # +0.1, -0.1, ...: no difference
    assert noisy["diff_mean"] == pytest.approx(0.0) and not noisy["b_worse_beyond_sem"]
    worse = paired("ate_m", a, [x + 0.5 for x in a])  # every trajectory 0.5 m worse
    assert worse["diff_mean"] == pytest.approx(0.5) and worse["b_worse_beyond_sem"]
    farther = paired("closed_loop_metres", a, [x + 0.5 for x in a])  # metres: higher is better
    assert not farther["b_worse_beyond_sem"] and farther["diff_95"][0] > 0


def test_compare_pairs_two_models_on_the_same_trajectories_and_starts(model, dataset):
    from model.compare import compare_runs

    torch.manual_seed(1)
    streaming = PactModel(tiny_config(trunk="streaming")).eval()
    same = compare_runs(model, model, str(dataset), deployments=2, max_steps=30)["metrics"]
    assert set(same) == {"ate_m", "action_mae_rad", "map_mse", "closed_loop_metres"}
    assert all(m["diff_mean"] == 0 and not m["b_worse_beyond_sem"] for m in same.values())
    other = compare_runs(model, streaming, str(dataset), deployments=2, max_steps=30)["metrics"]
    assert other["ate_m"]["pairs"] == same["ate_m"]["pairs"] and other["ate_m"]["diff_mean"] != 0
