"""`pact sim record | view | bench` as real processes: bad inputs, a killed recorder, a picture, a benchmark."""

import json
import os
import signal
import subprocess
import sys
import time
import warnings

import numpy as np
import yaml
from PIL import Image

from sim.dataset import open_dataset


def pact(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "pact", "sim", *args], capture_output=True, text=True, timeout=timeout)


def _write_map(tmp_path, pixels, name="m"):
    Image.fromarray(pixels).save(tmp_path / f"{name}.png")
    (tmp_path / f"{name}.yaml").write_text(
        yaml.safe_dump({"image": f"{name}.png", "resolution": 0.05, "origin": [0, 0, 0]})
    )
    return tmp_path / f"{name}.yaml"


def test_malformed_yaml_exits_nonzero_and_writes_nothing(tmp_path):
    (tmp_path / "bad.yaml").write_text("image: [oops\n")
    out = tmp_path / "out"
    result = pact("record", "--map", str(tmp_path / "bad.yaml"), "--episodes", "1", "--out", str(out))
    assert result.returncode == 2 and "not valid YAML" in result.stderr
    assert not out.exists()


def test_map_with_no_free_space_exits_nonzero_and_writes_nothing(tmp_path):
    path = _write_map(tmp_path, np.zeros((40, 40), np.uint8))  # all black = all occupied
    out = tmp_path / "out"
    result = pact("record", "--map", str(path), "--episodes", "1", "--out", str(out))
    assert result.returncode == 2 and "no free space" in result.stderr
    assert not out.exists()


def test_map_too_small_for_the_goal_distance_is_refused(tmp_path):
    pixels = np.full((60, 60), 254, np.uint8)  # a 3 x 3 m room: no start 20 m from any goal
    pixels[0, :] = pixels[-1, :] = pixels[:, 0] = pixels[:, -1] = 0
    out = tmp_path / "out"
    result = pact("record", "--map", str(_write_map(tmp_path, pixels)), "--episodes", "1", "--out", str(out))
    assert result.returncode == 2 and "too small" in result.stderr
    assert not out.exists()


def test_non_empty_output_directory_is_refused_and_left_alone(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "precious.txt").write_text("keep")
    result = pact("record", "--map", "procedural", "--episodes", "1", "--out", str(out))
    assert result.returncode == 2 and "not empty" in result.stderr
    assert [p.name for p in out.iterdir()] == ["precious.txt"]


def test_killed_recorder_leaves_only_valid_episodes(tmp_path):
    out = tmp_path / "ds"
    proc = subprocess.Popen(
        [sys.executable, "-m", "pact", "sim", "record", "--map", "procedural", "--episodes", "200",
         "--workers", "2", "--out", str(out)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            done = [p for p in (out / "episodes").glob("ep_*")] if (out / "episodes").exists() else []
            if len(done) >= 3:
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the recorder finished before it could be killed"
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the recorder and its workers, mid-episode
        proc.wait()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = open_dataset(out)
    assert ds.meta["complete"] is False
    assert 3 <= len(ds) < 200
    for name in ds.episode_names():
        ep = ds.load(name)
        assert ep.ranges.shape[0] == ep.action.shape[0] == ep.local_map.shape[0] == ds.episodes[name]["steps"]
    assert all(name.startswith(".tmp-") for name, _ in ds.skipped)


def test_record_then_view(tmp_path):
    out = tmp_path / "ds"
    rec = pact("record", "--map", "procedural", "--episodes", "2", "--out", str(out), "--seed", "3", "--max-steps=60")
    assert rec.returncode == 0, rec.stderr
    assert "recorded 2 episodes" in rec.stdout
    png = tmp_path / "view.png"
    result = pact("view", str(out), "--episode", "1", "--out", str(png))
    assert result.returncode == 0, result.stderr
    assert Image.open(png).size[0] > 800
    bad = pact("view", str(out), "--episode", "5", "--out", str(png))
    assert bad.returncode == 2 and "out of range" in bad.stderr


def test_bench_prints_one_json_line():
    result = pact("bench", "--steps", "300")
    assert result.returncode == 0, result.stderr
    numbers = json.loads(result.stdout.strip().splitlines()[-1])
    assert numbers["steps_per_s_per_core"] > 0 and numbers["steps"] == 300
