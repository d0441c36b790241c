"""The rgb/discrete model path: the rgb_small preset's shapes, the frame tokenizer's input
convention, cross-entropy and the discrete action guard, loading rgb datasets, a tiny overfit,
and a tiny end-to-end train + evaluation (open loop and closed-loop PointNav) on recorded data."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from typer.testing import CliRunner

from model.configuration_pact import preset
from model.data import WindowDataset, load_episodes
from model.modeling_pact import PactModel
from model.training import PactLosses, TrainSettings, corrupt_actions, train
from pact.cli import app
from sim.habitat.record import HabitatRecordConfig, record_dataset
from sim.simulator import load_map

SIZE = 32


def tiny_rgb(**overrides):
    base = dict(image_size=SIZE, resnet_base_width=4, n_embd=32, n_head=2, n_layer=1, context_steps=4, dropout=0.0)
    return preset("rgb_small", **{**base, **overrides})


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Tiny models on one intra-op thread: on a busy machine two spinning threads made a step ~25x slower."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def rgb_data(tmp_path_factory) -> Path:
    """20 expert episodes (18 train, 1 val, 1 test) at 32x32 on a procedural office."""
    out = tmp_path_factory.mktemp("rgb") / "ds"
    cfg = HabitatRecordConfig(episodes=20, seed=3, image_size=SIZE, max_steps=60, min_goal_distance=2.0,
                              max_goal_distance=5.0)  # fmt: skip
    record_dataset(load_map("procedural", seed=1), out, cfg, map_source="procedural", progress=False)
    return out


def test_rgb_small_shapes_and_frame_convention():
    cfg = preset("rgb_small")
    assert (cfg.observation, cfg.action, cfg.image_size, cfg.action_input_dim) == ("rgb", "discrete", 64, 4)
    model = PactModel(cfg).eval()
    frames = torch.randint(0, 256, (2, cfg.context_steps, 64, 64, 3), dtype=torch.uint8)
    actions = F.one_hot(torch.randint(0, 4, (2, cfg.context_steps)), 4).float()
    with torch.no_grad():
        emb = model(frames, actions)
        assert emb.shape == (2, 2 * cfg.context_steps, cfg.n_embd)
        assert model.heads["policy"](model.split(emb)[0]).shape == (2, cfg.context_steps, 4)
        # uint8 and float32 0..255 HWC frames give the same token (the exported graph takes float32)
        flat = frames.flatten(0, 1)
        assert torch.allclose(model.state_tokenizer(flat), model.state_tokenizer(flat.float()), atol=1e-6)


def test_cross_entropy_and_discrete_action_guard():
    torch.manual_seed(0)
    model = PactModel(tiny_rgb())
    batch = {
        "image": torch.randint(0, 256, (3, 4, SIZE, SIZE, 3), dtype=torch.uint8),
        "action": F.one_hot(torch.randint(0, 4, (3, 4)), 4).float(),
        "delta": torch.zeros(3, 4, 3),
        "local_map": torch.zeros(3, 2, 64, 64),
    }
    losses = PactLosses(model, ("action",)).eval()
    with torch.no_grad():
        out = losses(batch)
        xs, _ = model.split(model(batch["image"], batch["action"]))
        by_hand = F.cross_entropy(model.heads["policy"](xs).flatten(0, 1), batch["action"].argmax(-1).flatten())
    assert torch.isclose(out["action"], by_hand)
    cfg, actions = model.cfg, F.one_hot(torch.zeros(4000, dtype=torch.long), 4).float()
    assert torch.equal(corrupt_actions(actions, 0.0, cfg), actions)
    noisy = corrupt_actions(actions, 0.5, cfg)
    assert torch.equal(noisy.sum(-1), torch.ones(4000))  # still one-hot
    changed = (noisy.argmax(-1) != 0).float().mean()  # half swapped, 3/4 of those to another action
    assert 0.33 < changed < 0.42


def test_rgb_datasets_load_as_frames_and_one_hot_actions(rgb_data):
    episodes = load_episodes(rgb_data, "train")
    ep = episodes[0]
    assert ep.ranges is None and ep.image.shape == (len(ep), SIZE, SIZE, 3) and ep.image.dtype == np.uint8
    assert ep.action.shape == (len(ep), 4) and np.array_equal(ep.action.sum(-1), np.ones(len(ep)))
    assert ep.action[-1].argmax() == 0  # the expert's last action is stop
    item = WindowDataset(episodes, 4)[0]
    assert item["image"].shape == (4, SIZE, SIZE, 3) and item["action"].shape == (4, 4) and "ranges" not in item


def test_tiny_overfit_of_the_discrete_policy(rgb_data):
    torch.manual_seed(0)
    data = WindowDataset(load_episodes(rgb_data, "train"), 4)
    batch = torch.utils.data.default_collate([data[i] for i in range(0, len(data), max(1, len(data) // 16))][:16])
    model = PactModel(tiny_rgb())
    losses = PactLosses(model, ("action",))
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    first = None
    for _ in range(60):
        loss = losses(batch)["action"]
        first = float(loss.detach()) if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss.detach()) < 0.25 * first


def test_tiny_end_to_end_train_and_eval(rgb_data, tmp_path):
    settings = TrainSettings("joint", str(rgb_data), str(tmp_path / "run"), steps=4, batch_size=4, workers=0,
                             log_every=2, ckpt_every=4)  # fmt: skip
    run = train(settings, tiny_rgb())
    assert (run / "model.safetensors").is_file()
    log = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert {"action", "state", "odometry", "mapping"} <= set(log[-1])
    cli = CliRunner().invoke(app, ["eval", str(run), "--data", str(rgb_data), "--trajectory-steps", "20",
                                   "--deployments", "2", "--max-steps", "20", "--save"])  # fmt: skip
    assert cli.exit_code == 0, cli.output
    result = json.loads((run / "metrics.json").read_text())["eval"]
    assert result["trajectories"] >= 2 and 0 <= result["action_error_rate"] <= 1
    assert result["map_mse"] > 0 and result["ate_zero_motion_m"] > 0
    expert = result["closed_loop_expert"]
    assert expert["deployments"] == 2 and expert["oracle_stop"] is False
    for name in ("closed_loop", "closed_loop_random", "closed_loop_forward"):
        assert 0 <= result[name]["success_rate"] <= 1 and 0 <= result[name]["spl"] <= 1


def test_bad_model_dataset_pairs_are_refused(rgb_data, tmp_path):
    settings = TrainSettings("joint", str(rgb_data), str(tmp_path / "x"), steps=1, batch_size=2, workers=0)
    with pytest.raises(ValueError, match="holds 32x32 images, the model takes 64x64"):
        train(settings, tiny_rgb(image_size=64))
    with pytest.raises(ValueError, match="takes lidar observations but .* is a rgb dataset"):
        train(settings, preset("small"))


def test_dart_data_train_the_policy_on_expert_labels(tmp_path):
    cfg = HabitatRecordConfig(episodes=3, seed=3, image_size=SIZE, max_steps=60, min_goal_distance=2.0,
                              max_goal_distance=5.0, dart_prob=0.4)  # fmt: skip
    record_dataset(load_map("procedural", seed=1), tmp_path / "dart", cfg, map_source="procedural", progress=False)
    data = WindowDataset(load_episodes(tmp_path / "dart", None), 4)
    assert not np.array_equal(data.target, data.action)  # executed moves (trunk input) != expert labels
    batch = torch.utils.data.default_collate([data[i] for i in range(8)])
    torch.manual_seed(0)
    model = PactModel(tiny_rgb())
    with torch.no_grad():
        out = PactLosses(model, ("action",)).eval()(batch)
        xs, _ = model.split(model(batch["image"], batch["action"]))
        logits = model.heads["policy"](xs).flatten(0, 1)
    assert torch.isclose(out["action"], F.cross_entropy(logits, batch["action_target"].argmax(-1).flatten()))
