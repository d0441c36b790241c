"""`pact data relabel`: a dataset drawn with an earlier label convention is refused by training
and evaluation with the command that fixes it, and relabelling redraws every map from the
dataset's own map.yaml and poses."""

import json
import subprocess
import sys

import numpy as np
import pytest
from model_fixtures import record

from model.data import open_sim_dataset
from sim.dataset import DatasetError
from sim.localmap import local_map_at
from sim.maps import load_map_yaml

OLD_CONVENTION = "local_map[r, c]: centre at robot-frame x=(r+0.5)*res-extent/2, y=(c+0.5)*res-extent/2"


def _age(root):
    """Make ``root`` look like a dataset of an earlier convention, with maps that say so."""
    meta = json.loads((root / "meta.json").read_text())
    meta["local_map"]["convention"] = OLD_CONVENTION
    (root / "meta.json").write_text(json.dumps(meta))
    for episode in (root / "episodes").iterdir():
        np.save(episode / "local_map.npy", np.zeros_like(np.load(episode / "local_map.npy")))


def test_an_old_convention_is_refused_then_relabelled_from_the_map_and_poses(tmp_path):
    root = record(tmp_path / "ds", episodes=2, max_steps=30)
    _age(root)
    with pytest.raises(DatasetError, match=r"earlier label convention.*pact data relabel"):
        open_sim_dataset(root)
    done = subprocess.run([sys.executable, "-m", "pact", "data", "relabel", str(root)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["maps"] == sum(len(np.load(e / "pose.npy")) for e in (root / "episodes").iterdir())
    ds = open_sim_dataset(root)  # current now
    occ = load_map_yaml(root / "map.yaml")
    episode = ds.load(ds.episode_names()[0])
    for t in (0, len(episode.pose) - 1):
        np.testing.assert_array_equal(episode.local_map[t], local_map_at(occ, episode.pose[t]))
    assert not list(root.rglob(".tmp-*"))  # nothing half written left behind


def test_relabel_says_why_in_one_line_without_a_map(tmp_path):
    root = record(tmp_path / "ds", episodes=2, max_steps=20)
    (root / "map.yaml").unlink()
    done = subprocess.run([sys.executable, "-m", "pact", "data", "relabel", str(root)], capture_output=True, text=True)
    assert done.returncode == 2 and "no map.yaml" in done.stderr and "Traceback" not in done.stderr
