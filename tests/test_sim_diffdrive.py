"""The differential-drive robot (sim/diffdrive.py): exact unicycle arcs, turning in place, bounded
accelerations, its expert reaching goals on an office, and its recordings: (v, ω) actions,
per-episode cruise speeds, stops; a model trained on them acts with two values."""

import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from pact.cli import build_app
from sim.diffdrive import DiffDriveParams, DiffDriveSimulator, command_library, ramp, unicycle_step
from sim.expert import ExpertParams
from sim.maps import FREE, OCCUPIED, OccupancyMap
from sim.office import generate_office
from sim.record import RecordConfig, record_dataset, rollout


def test_a_unicycle_step_is_an_exact_arc_a_line_or_a_turn_on_the_spot():
    assert unicycle_step(0.0, 0.0, 0.0, 1.0, 0.0, 2.0) == pytest.approx((2.0, 0.0, 0.0))
    x, y, th = unicycle_step(0.0, 0.0, 0.0, 1.0, 1.0, math.pi / 2)  # a quarter of a 1 m circle, turning left
    assert (x, y, th) == pytest.approx((1.0, 1.0, math.pi / 2))
    assert unicycle_step(3.0, 4.0, 0.5, 0.0, 2.0, 0.25) == pytest.approx((3.0, 4.0, 1.0))


def test_the_velocity_ramps_at_the_robots_accelerations_and_commands_are_clamped():
    robot = DiffDriveParams()
    v = ramp(np.zeros(2), np.array([1.5, -2.0]), robot, 0.1)
    assert v == pytest.approx([robot.max_accel * 0.1, -robot.max_turn_accel * 0.1])
    assert robot.clamp(np.array([-1.0, 9.0])) == pytest.approx([0.0, robot.max_turn_rate])  # it does not reverse
    with pytest.raises(ValueError, match="finite"):
        robot.clamp(np.array([math.nan, 0.0]))
    with pytest.raises(ValueError, match="above"):
        DiffDriveParams(speed=2.0)


def test_the_experts_candidates_include_turns_on_the_spot_and_no_standing_still():
    commands, first, second = command_library(DiffDriveParams(speed=1.0), ExpertParams())
    in_place = commands[commands[:, 0] == 0]
    assert len(in_place) and (in_place[:, 1] != 0).all()
    assert np.allclose(first[commands[:, 0] == 0][:, :, :2], 0.0)  # they do not move the robot
    assert first.shape[0] == len(commands) and second.shape[0] == ExpertParams().num_followups


def corridor_dead_end() -> OccupancyMap:
    grid = np.full((28, 200), FREE, dtype=np.int8)  # 10 m long, 1.3 m between the walls: too narrow for a U-turn
    grid[0, :] = grid[-1, :] = grid[:, 0] = grid[:, -1] = OCCUPIED
    return OccupancyMap(grid, 0.05)


def test_facing_a_wall_with_the_goal_behind_it_turns_on_the_spot_then_drives_there():
    sim = DiffDriveSimulator(corridor_dead_end(), robot=DiffDriveParams(speed=1.0), seed=0)
    sim.reset(start=(8.5, 0.7, 0.0), goal=(2.0, 0.7))  # facing the dead end 1 m ahead; the goal west
    commands, poses = [], [sim.pose.copy()]
    for _ in range(200):
        commands.append(sim.expert_command())
        result = sim.drive(commands[-1])
        poses.append(result.pose)
        assert not result.crashed
        if result.reached_goal:
            break
    assert result.reached_goal
    commands, poses = np.array(commands), np.array(poses)
    turning = np.flatnonzero((commands[:, 0] == 0) & (np.abs(commands[:, 1]) > 1.0))
    assert turning.size and turning[0] == 0  # it turned on the spot first
    reversed_at = np.flatnonzero(np.cos(poses[:, 2]) < -0.9)[0]  # facing the goal
    assert np.hypot(*(poses[reversed_at, :2] - poses[0, :2])) < 0.3  # having hardly moved


def test_the_expert_reaches_its_goals_on_an_office_without_a_crash():
    office = generate_office(0)
    statuses = []
    for i in range(6):
        sim = DiffDriveSimulator(office, robot=DiffDriveParams(speed=1.0), seed=[3, i])
        statuses.append(rollout(sim, 1500, 10.0).status)
    assert statuses.count("crash") == 0 and statuses.count("goal") >= 5, statuses


def test_a_diffdrive_recording_holds_v_omega_actions_its_stops_and_each_episodes_speed(tmp_path):
    cfg = RecordConfig(episodes=4, seed=1, robot="diffdrive", max_steps=400, min_goal_distance=10.0,
                       stop_rate_per_min=20.0)  # fmt: skip
    meta = record_dataset(generate_office(0), tmp_path / "dd", cfg, map_source="procedural", progress=False)
    assert meta["action"]["names"] == ["v", "omega"] and meta["robot"]["kind"] == "diffdrive" and "car" not in meta
    from sim.dataset import open_dataset

    ds = open_dataset(tmp_path / "dd")
    stopped = speeds = 0
    for name in ds.episode_names():
        ep = ds.load(name)
        assert ep.action.shape == (len(ep), 2) and ep.expert_action.shape == (len(ep), 2)
        stops = (ep.action == 0).all(axis=1) & (ep.expert_action[:, 0] > 0)  # told to stop while the expert drives
        stopped += int(stops.sum())
        assert 0.2 <= ep.speed[0] <= 1.5 and np.all(ep.action[:, 0] <= ep.speed[0] + 1e-6)
        speeds += 1
    assert stopped >= 10 and speeds == 4  # 20 stops a minute of 0.5-2 s each over ~2 minutes of driving


def test_settings_that_do_not_fit_the_robot_are_one_line_errors(tmp_path):
    for args, reason in (
        (["--robot", "car", "--stop-rate", "2"], "cannot stop"),
        (["--robot", "diffdrive", "--dart-noise", "0.1"], "DART"),
        (["--robot", "diffdrive", "--speed", "1.4", "--speed-spread", "0.3"], "at most 1.5 m/s"),
        (["--robot", "tank"], "robot must be one of car, diffdrive"),
    ):
        out = tmp_path / "x"
        result = CliRunner().invoke(build_app("sim"), ["sim", "record", "--map", "procedural", "--episodes", "1",
                                                        "--out", str(out), *args])  # fmt: skip
        assert result.exit_code == 2 and reason in result.output and "Traceback" not in result.output, result.output
    assert RecordConfig().speed == 2.5 and RecordConfig().stop_rate_per_min == 0.0  # the car's recordings as before


def test_a_model_trained_on_a_diffdrive_recording_acts_with_v_and_omega(tmp_path):
    cfg = RecordConfig(episodes=2, seed=2, robot="diffdrive", max_steps=60, min_goal_distance=8.0)
    record_dataset(generate_office(0), tmp_path / "dd", cfg, map_source="procedural", progress=False)
    runner = CliRunner()
    app = build_app("train")
    result = runner.invoke(app, ["train", "joint", "--preset", "small", "--data", str(tmp_path / "dd"), "--out",
                                 str(tmp_path / "run"), "--steps", "2", "--batch-size", "4"])  # fmt: skip
    assert result.exit_code == 0, result.output
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["action_dim"] == 2
    result = runner.invoke(app, ["train", "finetune", "--task", "policy", "--init", "model/default", "--data",
                                 str(tmp_path / "dd"), "--out", str(tmp_path / "ft"), "--steps", "1"])  # fmt: skip
    assert result.exit_code == 2 and "commanded with 2 value(s) (v, omega)" in result.output


def test_a_diffdrive_recording_trains_a_car_models_odometry_and_map_but_not_its_policy(tmp_path):
    """Another robot's commands are not the car model's actions: its episodes join with none
    sent (NaN, which a model with the no-command token reads as it, and one without as 0), marked
    uncommanded, so they train everything but the policy."""
    import torch

    from model.checkpoint import load_checkpoint
    from model.data import WindowDataset, load_episodes
    from model.training import PactLosses

    for robot, seed in (("diffdrive", 2), ("car", 3)):
        cfg = RecordConfig(episodes=2, seed=seed, robot=robot, max_steps=60, min_goal_distance=8.0)
        record_dataset(generate_office(0), tmp_path / robot, cfg, map_source="procedural", progress=False)
    model = load_checkpoint("model/default")[0]
    dd = load_episodes(tmp_path / "diffdrive", "train", scan=model.cfg.scan, action_dim=1)
    car = load_episodes(tmp_path / "car", "train", scan=model.cfg.scan, action_dim=1)
    assert not any(e.commanded for e in dd) and all(e.commanded for e in car)
    assert all(e.action.shape == (len(e), 1) and np.isnan(e.action).all() for e in dd)
    data = WindowDataset(dd + car, model.cfg.context_steps)
    batch = {k: torch.stack([data[i][k] for i in range(len(data))]) for k in data[0]}
    assert batch["commanded"].any() and not batch["commanded"].all()
    losses = PactLosses(model.eval(), ("action", "odometry"))
    with torch.no_grad():
        both, only_dd = losses(batch), losses({k: v[~batch["commanded"]] for k, v in batch.items()})
        only_car = losses({k: v[batch["commanded"]] for k, v in batch.items()})
    assert "action" not in only_dd and "odometry" in only_dd  # no policy target in the diff-drive windows
    torch.testing.assert_close(both["action"], only_car["action"])  # the policy loss reads the car's rows alone
    nothing = PactLosses(model, ("action",))({k: v[~batch["commanded"]] for k, v in batch.items()})
    nothing["loss"].backward()  # a batch with no policy target still steps: a zero loss
    assert nothing["loss"].item() == 0.0

    runner, app = CliRunner(), build_app("train")
    result = runner.invoke(app, ["train", "finetune", "--task", "odometry", "--init", "model/default", "--data",
                                 str(tmp_path / "diffdrive"), "--out", str(tmp_path / "ft"), "--steps", "2",
                                 "--batch-size", "4"])  # fmt: skip
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["train", "joint", "--preset", "small", "--data", str(tmp_path / "car"), "--add-data",
                                 str(tmp_path / "diffdrive"), "--out", str(tmp_path / "joint"), "--steps", "2",
                                 "--batch-size", "4", "--action-none-token"])  # fmt: skip
    assert result.exit_code == 0, result.output
    assert "commanded with 2 value(s) (v, omega)" in result.output and "everything but the policy" in result.output
    joint = load_checkpoint(tmp_path / "joint")[0]
    assert joint.cfg.action_none_token and joint.trunk.action_tokenizer.none.abs().sum() > 0  # it learned the token
