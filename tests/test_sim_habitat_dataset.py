"""rgb datasets: record -> open -> load round trip, consistency of the recorded steps, determinism
across worker counts, lidar datasets still read as lidar, bad rgb episodes refused, the CLI."""

import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from pact.cli import app
from sim.dataset import DatasetError, Episode, open_dataset, write_episode
from sim.habitat.agent import ACTIONS, FORWARD, FORWARD_STEP_M, LEFT, RIGHT, STOP
from sim.habitat.record import HabitatRecordConfig, record_dataset
from sim.localmap import local_map_at
from sim.record import RecordConfig
from sim.record import record_dataset as record_lidar


def _record(out, occ, workers=1):
    cfg = HabitatRecordConfig(episodes=3, seed=4, workers=workers, image_size=32, min_goal_distance=3.0,
                              max_goal_distance=8.0)  # fmt: skip
    return record_dataset(occ, out, cfg, map_source="procedural", progress=False)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, small_office):
    out = tmp_path_factory.mktemp("rgb") / "office"
    _record(out, small_office)
    return out


def test_round_trip_and_recorded_steps_are_consistent(recorded, small_office):
    ds = open_dataset(recorded)
    assert ds.observation == "rgb" and ds.meta["complete"] and ds.meta["action"]["names"] == list(ACTIONS)
    assert (ds.sensor["height"], ds.sensor["width"]) == (32, 32)
    assert ds.meta["status_counts"]["goal"] == 3 == len(ds)
    for name in ds.episode_names():
        ep = ds.load(name)
        t = len(ep)
        assert ep.observation == "rgb" and ep.ranges is None and ep.speed is None
        assert (ep.image.dtype, ep.image.shape) == (np.uint8, (t, 32, 32, 3))
        assert (ep.action.dtype, ep.action.shape) == (np.int64, (t,))
        assert ep.action[-1] == STOP and (ep.action[:-1] != STOP).all()
        pose = np.asarray(ep.pose, np.float64)
        for k in range(t - 1):  # every recorded action explains the next pose (the expert never collides)
            move = pose[k + 1] - pose[k]
            turn = math.remainder(move[2], 2 * math.pi)
            if ep.action[k] == FORWARD:
                assert np.isclose(np.hypot(*move[:2]), FORWARD_STEP_M, atol=1e-5) and abs(turn) < 1e-5
            else:
                assert np.allclose(move[:2], 0, atol=1e-5)
                assert np.isclose(turn, {LEFT: 1, RIGHT: -1}[int(ep.action[k])] * math.radians(10), atol=1e-5)
        k = t // 2
        lm = local_map_at(small_office, pose[k])
        assert np.array_equal(ep.local_map[k], lm)
        assert np.hypot(*(pose[-1, :2] - ep.info["goal"])) < 0.5 and ep.info["success"]


def test_same_data_with_any_worker_count(recorded, small_office, tmp_path):
    _record(tmp_path / "two", small_office, workers=2)
    a, b = open_dataset(recorded), open_dataset(tmp_path / "two")
    for name in a.episode_names():
        ea, eb = a.load(name), b.load(name)
        assert np.array_equal(ea.image, eb.image) and np.array_equal(ea.action, eb.action)


def test_lidar_datasets_still_read_as_lidar(tmp_path, small_office):
    out = tmp_path / "lidar"
    record_lidar(small_office, out, RecordConfig(episodes=1, max_steps=20, min_goal_distance=8.0),
                 map_source="procedural", progress=False)  # fmt: skip
    meta = json.loads((out / "meta.json").read_text())
    assert "observation" not in meta  # the format written before rgb existed
    ds = open_dataset(out)
    ep = ds.load(ds.episode_names()[0])
    assert ds.observation == ep.observation == "lidar" and ep.image is None and ep.ranges.shape[1] == 720


def test_bad_rgb_episodes_and_meta_are_refused(recorded, tmp_path):
    t = 4
    good = {
        "image": np.zeros((t, 8, 8, 3), np.uint8),
        "action": np.zeros(t, np.int64),
        "pose": np.zeros((t, 3)),
        "time": np.arange(t, dtype=np.float64),
        "local_map": np.zeros((t, 64, 64), np.uint8),
        "status": "goal",
    }
    for change, match in (
        ({"image": np.zeros((t, 8, 8), np.uint8)}, "image has shape"),
        ({"image": np.zeros((t, 8, 8, 4), np.uint8)}, "image has shape"),
        ({"action": np.zeros((t, 1), np.int64)}, "action has shape"),
        ({"status": "lost"}, "status must be"),
    ):
        with pytest.raises(DatasetError, match=match):
            write_episode(tmp_path, Episode(**{**good, **change}, name="ep_000000"))
    # an rgb episode whose image file does not match its episode.json
    ep_dir = recorded / "episodes" / "ep_000001"
    saved = (ep_dir / "image.npy").read_bytes()
    try:
        np.save(ep_dir / "image.npy", np.zeros((2, 32, 32, 3), np.float32))
        with pytest.raises(DatasetError, match="image.npy is float32"):
            open_dataset(recorded)
    finally:
        (ep_dir / "image.npy").write_bytes(saved)
    meta = json.loads((recorded / "meta.json").read_text())
    (tmp_path / "meta.json").write_text(json.dumps({**meta, "observation": "sonar"}))
    with pytest.raises(DatasetError, match="unknown observation 'sonar'"):
        open_dataset(tmp_path)


def test_cli_record_view_bench(tmp_path):
    runner = CliRunner()
    out = tmp_path / "ds"
    r = runner.invoke(app, ["sim", "habitat", "record", "--map", "procedural", "--episodes", "2", "--image-size", "24",
                            "--out", str(out), "--seed", "2", "--max-goal-distance", "6"])  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "recorded 2 episodes" in r.output and open_dataset(out).sensor["width"] == 24
    r = runner.invoke(app, ["sim", "habitat", "view", str(out), "--out", str(tmp_path / "v.png"), "--frames", "3"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "v.png").read_bytes()[:4] == b"\x89PNG"
    r = runner.invoke(app, ["sim", "habitat", "record", "--map", "procedural", "--episodes", "1", "--out", str(out)])
    assert r.exit_code == 2 and "not empty" in r.output
    r = runner.invoke(app, ["sim", "habitat", "bench", "--frames", "10", "--size", "16"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["fps_16x16_per_core"] > 0


def test_dart_perturbs_the_executed_moves_and_keeps_expert_labels(recorded, small_office, tmp_path):
    cfg = HabitatRecordConfig(episodes=3, seed=4, image_size=32, min_goal_distance=3.0, max_goal_distance=8.0,
                              dart_prob=0.3)  # fmt: skip
    record_dataset(small_office, tmp_path / "dart", cfg, map_source="procedural", progress=False)
    clean, dart = open_dataset(recorded), open_dataset(tmp_path / "dart")
    for name in clean.episode_names():
        a, b = clean.load(name), dart.load(name)
        assert a.expert_action is None and b.expert_action.dtype == np.int64 and len(b.expert_action) == len(b)
        assert a.info["start"] == b.info["start"] and a.info["goal"] == b.info["goal"]  # own RNG stream
        swapped = int((np.asarray(b.action) != np.asarray(b.expert_action)).sum())
        assert 0 < swapped <= b.info["perturbed_steps"] and b.expert_action[-1] == b.action[-1] == STOP
        pose = np.asarray(b.pose, np.float64)
        moved = np.hypot(*np.diff(pose[:, :2], axis=0).T) > 1e-6
        blocked = moved != (np.asarray(b.action[:-1]) == FORWARD)  # executed actions explain the motion,
        assert blocked.sum() <= b.info["collisions"]  # except forward steps a wall stopped
    with pytest.raises(ValueError, match="dart_prob"):
        HabitatRecordConfig(dart_prob=1.0)
