"""Checkpoint round trip, and clear errors for checkpoints and configs that cannot load."""

import json

import pytest
import torch
from model_fixtures import tiny_config

from model.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from model.modeling_pact import PactModel


@pytest.fixture()
def saved(tmp_path):
    torch.manual_seed(0)
    model = PactModel(tiny_config()).eval()
    return save_checkpoint(tmp_path / "run", model, {"note": "x"}), model


def test_round_trip_gives_the_same_model_and_outputs(saved):
    run, model = saved
    loaded, metrics = load_checkpoint(run)
    assert metrics == {"note": "x"} and loaded.cfg == model.cfg and not loaded.training
    scans, actions = torch.rand(2, model.cfg.context_steps, 720) * 10, torch.rand(2, model.cfg.context_steps, 1)
    with torch.no_grad():
        assert torch.equal(model(scans, actions), loaded(scans, actions))
    assert sorted(p.name for p in run.iterdir()) == ["config.json", "metrics.json", "model.safetensors"]


def test_missing_directory_and_files(tmp_path, saved):
    run, _ = saved
    with pytest.raises(CheckpointError, match="directory not found"):
        load_checkpoint(tmp_path / "nope")
    (run / "model.safetensors").unlink()
    with pytest.raises(CheckpointError, match="weights not found"):
        load_checkpoint(run)


def test_corrupt_weights(saved):
    run, _ = saved
    (run / "model.safetensors").write_bytes(b"\x00" * 64)
    with pytest.raises(CheckpointError, match="unreadable"):
        load_checkpoint(run)


def test_weights_that_do_not_match_the_config(saved):
    run, _ = saved
    cfg = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**cfg, "n_layer": 2}))
    with pytest.raises(CheckpointError, match="do not match its config"):
        load_checkpoint(run)


@pytest.mark.parametrize(
    "text,message",
    [
        ("{not json", "not valid JSON"),
        ("[1, 2]", "JSON object"),
        ('{"n_layer": 0}', "n_layer must be >= 1"),
        ('{"colour": "red"}', "unknown config keys: colour"),
        ('{"scan": {"beams": 3}}', "unknown scan config keys: beams"),
    ],
)
def test_bad_config_is_a_clear_error(saved, text, message):
    run, _ = saved
    (run / "config.json").write_text(text)
    with pytest.raises(CheckpointError, match=message):
        load_checkpoint(run)


def test_checkpoint_files_are_readable_by_other_users(saved):
    """Atomic writes go through mkstemp (mode 0600); a server run by another user must still read them."""
    run_dir, _ = saved
    for name in ("config.json", "model.safetensors", "metrics.json"):
        assert (run_dir / name).stat().st_mode & 0o044 == 0o044, name


def test_a_checkpoint_written_with_the_odometry_heads_old_name_loads_and_saves_the_new_one(tmp_path, saved):
    """Checkpoints from before the rename say "localization" in config keys and weight names."""
    from safetensors.torch import load_file, save_file

    run, model = saved
    config = json.loads((run / "config.json").read_text())
    old = {k.replace("odometry", "localization"): v for k, v in config.items()}
    (run / "config.json").write_text(json.dumps(old))
    weights = {k.replace("odometry", "localization"): v for k, v in load_file(run / "model.safetensors").items()}
    save_file(weights, run / "model.safetensors")
    loaded, _ = load_checkpoint(run)
    assert loaded.cfg == model.cfg and list(loaded.heads) == ["policy", "odometry", "mapping"]
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in loaded.state_dict().items())
    resaved = save_checkpoint(tmp_path / "resaved", loaded)
    assert "localization" not in (resaved / "config.json").read_text()
    assert not [k for k in load_file(resaved / "model.safetensors") if "localization" in k]
