"""Dataset: record -> open -> load round trip, consistency of the recorded steps, atomic writes."""

import json
import warnings

import numpy as np
import pytest

from sim.car import bicycle_step
from sim.dataset import DatasetError, Episode, check_output_dir, open_dataset, split_of, write_episode
from sim.localmap import local_map_at
from sim.maps import load_map_yaml
from sim.record import RecordConfig, record_dataset
from sim.sensor import sensor_config


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, small_office):
    out = tmp_path_factory.mktemp("ds") / "office"
    cfg = RecordConfig(episodes=3, seed=11, workers=1, max_steps=300, min_goal_distance=8.0)
    record_dataset(small_office, out, cfg, map_source="procedural", progress=False)
    return out


def test_round_trip_meta_and_arrays(recorded):
    ds = open_dataset(recorded)
    assert ds.meta["complete"] is True and ds.sensor == sensor_config()
    assert ds.episode_names() == ["ep_000000", "ep_000001", "ep_000002"] and not ds.skipped
    assert ds.meta["total_steps"] == ds.total_steps() > 0
    for name in ds.episode_names():
        ep = ds.load(name)
        t = len(ep)
        assert isinstance(ep.ranges, np.memmap)
        assert (ep.ranges.dtype, ep.ranges.shape) == (np.float32, (t, 720))
        assert (ep.action.dtype, ep.action.shape) == (np.float32, (t, 1))
        assert (ep.pose.dtype, ep.pose.shape) == (np.float32, (t, 3))
        assert (ep.speed.dtype, ep.time.dtype, ep.local_map.dtype) == (np.float32, np.float64, np.uint8)
        assert ep.local_map.shape == (t, 64, 64) and ep.status in ("goal", "crash", "timeout")
        assert np.allclose(np.diff(ep.time), 1 / 13) and np.all(ep.speed == 2.5)
        assert np.abs(ep.action).max() <= np.radians(21.75) + 1e-6


def test_recorded_steps_are_consistent(recorded):
    """pose[t+1] = the car driving dt with action[t] from pose[t]; local_map[t] is the map at pose[t]."""
    ds = open_dataset(recorded)
    occ = load_map_yaml(recorded / "map.yaml")
    ep = ds.load("ep_000000")
    pose = np.asarray(ep.pose, dtype=np.float64)
    for t in range(len(ep) - 1):
        nxt = bicycle_step(*pose[t], float(ep.action[t, 0]), 2.5, 0.33, 1 / 13)
        assert np.allclose(nxt[:2], pose[t + 1, :2], atol=1e-4)
        assert abs(np.angle(np.exp(1j * (nxt[2] - pose[t + 1, 2])))) < 1e-4
    for t in range(0, len(ep), 25):
        truth = local_map_at(occ, pose[t])
        assert (truth == ep.local_map[t]).mean() > 0.995  # float32 poses may flip a boundary cell
        ranges = np.asarray(ep.ranges[t])
        assert np.isfinite(ranges).mean() > 0.5 and np.nanmin(ranges) > 0.1


def test_the_same_seed_gives_the_same_data_with_more_workers(tmp_path, recorded, small_office):
    cfg = RecordConfig(episodes=3, seed=11, workers=2, max_steps=300, min_goal_distance=8.0)
    record_dataset(small_office, tmp_path / "again", cfg, map_source="procedural", progress=False)
    a, b = open_dataset(recorded), open_dataset(tmp_path / "again")
    for name in a.episode_names():
        np.testing.assert_array_equal(a.load(name).ranges, b.load(name).ranges)
        np.testing.assert_array_equal(a.load(name).action, b.load(name).action)


def test_splits_are_by_episode():
    splits = [split_of(i) for i in (0, 17, 18, 19, 20, 38, 39)]
    assert splits == ["train", "train", "val", "test", "train", "val", "test"]


def _episode(steps=5, name="ep_000000"):
    return Episode(
        ranges=np.ones((steps, 720), np.float32), action=np.zeros((steps, 1), np.float32),
        pose=np.zeros((steps, 3), np.float32), speed=np.full(steps, 2.5, np.float32),
        time=np.arange(steps) / 13, local_map=np.zeros((steps, 64, 64), np.uint8), status="goal", name=name,
        info={"split": "train"},
    )  # fmt: skip


def _meta(root):
    (root / "meta.json").write_text(json.dumps({"format": "pact-sim-dataset", "sensor": sensor_config()}))


def test_half_written_and_corrupt_episodes(tmp_path):
    _meta(tmp_path)
    write_episode(tmp_path, _episode(name="ep_000000"))
    write_episode(tmp_path, _episode(name="ep_000001"))
    (tmp_path / "episodes" / ".tmp-ep_000002-999").mkdir()  # what a killed writer leaves
    with pytest.warns(UserWarning, match="skipped 1"):
        ds = open_dataset(tmp_path)
    assert ds.episode_names() == ["ep_000000", "ep_000001"]
    assert ds.skipped[0][0] == ".tmp-ep_000002-999"
    npy = tmp_path / "episodes" / "ep_000001" / "ranges.npy"
    npy.write_bytes(npy.read_bytes()[:1000])  # truncated on disk
    with pytest.raises(DatasetError, match="ep_000001: ranges.npy"):
        open_dataset(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert open_dataset(tmp_path, skip_corrupt=True).episode_names() == ["ep_000000"]


def test_a_failing_write_leaves_nothing(tmp_path, monkeypatch):
    calls = []

    def failing_save(f, value):
        calls.append(1)
        if len(calls) == 3:
            raise OSError("disk full")
        np.lib.format.write_array(f, value)

    monkeypatch.setattr("sim.dataset.np.save", failing_save)
    with pytest.raises(OSError, match="disk full"):
        write_episode(tmp_path, _episode())
    assert list((tmp_path / "episodes").iterdir()) == []


def test_bad_episodes_and_directories_are_refused(tmp_path):
    bad = _episode()
    bad.action = np.zeros((4, 1), np.float32)
    with pytest.raises(DatasetError, match="action has shape"):
        write_episode(tmp_path, bad)
    (tmp_path / "x.txt").write_text("keep me")
    with pytest.raises(DatasetError, match="not empty"):
        check_output_dir(tmp_path)
    with pytest.raises(DatasetError, match="no meta.json"):
        open_dataset(tmp_path)
