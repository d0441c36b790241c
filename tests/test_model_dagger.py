"""DAgger rounds: the policy drives, the expert labels every state it visits, the recording says
which weights drove, and a later run trains on the union (``--add-data``)."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from model_fixtures import record, tiny_config

from model.checkpoint import load_checkpoint, save_checkpoint
from model.dagger import DaggerConfig, record_dagger
from model.evaluation import RollingPolicy
from model.modeling_pact import PactModel
from model.training import TrainSettings, train
from sim.dataset import open_dataset
from sim.record import RecordConfig, record_dataset


@pytest.fixture(scope="module")
def policy_run(tmp_path_factory):
    torch.manual_seed(0)
    model = PactModel(tiny_config()).eval()
    with torch.no_grad():  # a policy that really steers, so its actions differ from the expert's
        model.heads["policy"].net[-1].bias.fill_(0.2)
    return save_checkpoint(tmp_path_factory.mktemp("runs") / "policy", model)


def _dagger(office, out, run, beta=0.0, episodes=2):
    cfg = DaggerConfig(episodes=episodes, seed=4, max_steps=40, min_goal_distance=8.0, policy=str(run), beta=beta,
                       expert="wander")  # fmt: skip
    return record_dagger(office, out, cfg, map_source="procedural", progress=False)


def test_the_policy_drives_and_the_expert_labels(small_office, policy_run, tmp_path):
    meta = _dagger(small_office, tmp_path / "d", policy_run)
    assert meta["record"]["policy"] == str(policy_run) and len(meta["record"]["policy_sha256"]) == 64
    ep = open_dataset(tmp_path / "d").load("ep_000000")
    action, label = np.asarray(ep.action)[:, 0], np.asarray(ep.expert_action)[:, 0]
    policy = RollingPolicy(load_checkpoint(policy_run)[0])
    limit = meta["car"]["max_steer"]
    for scan, executed in zip(np.array(ep.ranges), action, strict=True):  # the same scans, the same actions
        assert executed == pytest.approx(np.clip(policy.act(scan), -limit, limit), abs=1e-5)
        policy.applied(executed)
    assert not np.allclose(action, label)  # the expert labelled, it did not drive


def test_beta_executes_the_experts_steering_on_that_share_of_steps(small_office, policy_run, tmp_path):
    _dagger(small_office, tmp_path / "mixed", policy_run, beta=0.5, episodes=1)
    ep = open_dataset(tmp_path / "mixed").load("ep_000000")
    same = np.isclose(np.asarray(ep.action)[:, 0], np.asarray(ep.expert_action)[:, 0], atol=1e-6)
    assert 0.2 < same.mean() < 0.8, same.mean()


def test_a_policy_that_cannot_be_loaded_is_refused_before_anything_is_written(small_office, tmp_path):
    with pytest.raises(ValueError, match="policy .*not found"):
        _dagger(small_office, tmp_path / "never", tmp_path / "no_such_run")
    assert not (tmp_path / "never").exists()
    with pytest.raises(ValueError, match="DART"):
        DaggerConfig(policy="run", dart_noise=0.1)
    with pytest.raises(ValueError, match="beta"):
        DaggerConfig(policy="run", beta=1.0)


def test_training_reads_the_added_rounds_episodes(small_office, policy_run, tmp_path):
    base = tmp_path / "base"
    record_dataset(small_office, base, RecordConfig(episodes=2, max_steps=40, min_goal_distance=8.0),
                   map_source="procedural", progress=False)  # fmt: skip
    _dagger(small_office, tmp_path / "round", policy_run, episodes=2)
    common = dict(steps=1, batch_size=4, workers=0, log_every=1, ckpt_every=100)
    alone = train(TrainSettings("joint", str(base), str(tmp_path / "alone"), **common), tiny_config())
    union = train(TrainSettings("joint", str(base), str(tmp_path / "union"), add_data=(str(tmp_path / "round"),),
                                **common), tiny_config())  # fmt: skip
    metrics = {run: json.loads((run / "metrics.json").read_text()) for run in (alone, union)}
    assert metrics[union]["settings"]["add_data"] == [str(tmp_path / "round")]
    added = len(open_dataset(tmp_path / "round").episode_names("train"))
    assert metrics[union]["data"]["train_episodes"] == metrics[alone]["data"]["train_episodes"] + added
    assert metrics[union]["data"]["train_windows"] > metrics[alone]["data"]["train_windows"]


def test_added_data_from_another_kind_of_sensor_is_refused(tmp_path):
    """Any LiDAR trains one model (its scans resampled onto the model's beams); a camera's
    frames cannot join a LiDAR run."""
    from sim.habitat.record import HabitatRecordConfig, record_dataset
    from sim.simulator import load_map

    lidar = record(tmp_path / "lidar", episodes=2, max_steps=20)
    other = tmp_path / "camera"
    cfg = HabitatRecordConfig(episodes=1, seed=3, image_size=16, max_steps=10, min_goal_distance=2.0)
    record_dataset(load_map("procedural", seed=1), other, cfg, map_source="procedural", progress=False)
    settings = TrainSettings("joint", str(lidar), str(tmp_path / "run"), add_data=(str(other),), steps=1, workers=0)
    with pytest.raises(ValueError, match="another sensor"):
        train(settings, tiny_config())


def _pact_train_dagger(*args):
    return subprocess.run([sys.executable, "-m", "pact", "train", "dagger", *args], capture_output=True, text=True,
                          timeout=180)  # fmt: skip


def test_pact_train_dagger_records_a_round(policy_run, tmp_path):
    out = tmp_path / "round"
    result = _pact_train_dagger("--policy", str(policy_run), "--beta", "0.5", "--map", "procedural", "--episodes", "1",
                                "--out", str(out), "--max-steps", "20", "--expert", "wander")  # fmt: skip
    assert result.returncode == 0, result.stderr
    record = json.loads((out / "meta.json").read_text())["record"]
    assert record["policy"] == str(policy_run) and record["beta"] == 0.5 and len(record["policy_sha256"]) == 64


def test_pact_train_dagger_refuses_a_missing_run_as_a_usage_error(tmp_path):
    out = tmp_path / "never"
    result = _pact_train_dagger("--policy", str(tmp_path / "no_such_run"), "--map", "procedural", "--episodes", "1",
                                "--out", str(out))  # fmt: skip
    assert result.returncode == 2 and "not found" in result.stderr
    assert not out.exists()
