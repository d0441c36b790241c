"""`pact sim record --sensor PRESET`: a real scanner's scans in its own layout, one step per scan
(dt = 1 / its rate, and the car really drives that long), the preset in meta; the default stays
the simulated MuSHR LiDAR at 13 Hz."""

import dataclasses
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from sim.car import bicycle_step
from sim.dataset import open_dataset
from sim.record import RecordConfig
from sim.scanners import SCANNERS
from sim.sensor import SCAN_RATE_HZ, sensor_config


def record(*args):
    return subprocess.run(
        [sys.executable, "-m", "pact", "sim", "record", "--map", "procedural", "--seed", "3", *args],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip


def test_a_hokuyo_recording_has_its_beams_rate_and_errors(tmp_path):
    out = tmp_path / "hokuyo"
    result = record("--sensor", "hokuyo-utm30lx", "--episodes", "2", "--max-steps", "120", "--out", str(out))
    assert result.returncode == 0, result.stderr
    ds = open_dataset(out)
    preset = SCANNERS["hokuyo-utm30lx"]
    assert ds.sensor == dataclasses.asdict(preset.layout()) and ds.sensor["num_beams"] == 1081
    assert ds.meta["scan_rate_hz"] == 40.0 and ds.meta["dt"] == 1 / 40
    assert ds.meta["scanner"]["preset"] == "hokuyo-utm30lx" and ds.meta["record"]["sensor"] == "hokuyo-utm30lx"
    assert ds.meta["scanner"]["errors"] == json.loads(json.dumps(dataclasses.asdict(preset.errors)))
    for name in ds.episode_names():
        ep = ds.load(name)
        assert ep.ranges.shape == (len(ep), 1081) and ep.ranges.dtype == np.float32
        assert np.allclose(np.diff(ep.time), 1 / 40)
        finite = ep.ranges[np.isfinite(ep.ranges)]
        assert ((finite >= preset.range_min) & (finite <= preset.range_max)).all()
        assert np.isposinf(ep.ranges).mean() > 0.001  # dropouts (the office is inside 30 m)
        pose, action = np.asarray(ep.pose, np.float64), np.asarray(ep.action[:, 0], np.float64)
        for t in range(len(ep) - 1):  # the car drove 1/40 s between scans with the recorded steering
            nxt = bicycle_step(*pose[t], action[t], 2.5, 0.33, 1 / 40)
            assert np.allclose(nxt[:2], pose[t + 1, :2], atol=1e-4)


def test_rate_overrides_the_presets_and_an_unknown_sensor_is_refused(tmp_path):
    out = tmp_path / "sick"
    result = record("--sensor", "sick-lms5xx", "--rate", "50", "--episodes", "1", "--max-steps=30", "--out", str(out))
    assert result.returncode == 0, result.stderr
    meta = open_dataset(out).meta
    assert meta["scan_rate_hz"] == 50.0 and meta["dt"] == 0.02 and meta["scanner"]["rate_hz"] == 25.0
    assert meta["sensor"]["num_beams"] == 361
    bad = record("--sensor", "velodyne", "--episodes", "1", "--out", str(tmp_path / "bad"))
    assert bad.returncode == 2 and all(name in bad.stderr for name in SCANNERS)
    assert not (tmp_path / "bad").exists()


def test_the_default_is_the_simulated_lidar_at_13_hz():
    cfg = RecordConfig()
    assert cfg.sensor == "sim" and cfg.dt == 1 / 13 == 1 / SCAN_RATE_HZ
    assert dataclasses.asdict(SCANNERS["sim"].layout()) == sensor_config()
    assert RecordConfig(sensor="rplidar-a1").dt == 1 / 5.5
    with pytest.raises(ValueError, match="presets: sim, sick-lms5xx"):
        RecordConfig(sensor="velodyne")
    with pytest.raises(ValueError, match="dt"):
        RecordConfig(dt=-math.inf)
