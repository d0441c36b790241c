"""Training: windows and batches, the weight-decay split, the schedule, the collapse guard,
overfitting a tiny batch, frozen finetuning, and resuming after a kill."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from model_fixtures import fit_one_batch, tiny_config
from safetensors.torch import load_file

from model.checkpoint import load_checkpoint
from model.configuration_pact import ConfigError
from model.data import StepBatchSampler, WindowDataset, integrate_deltas, load_episodes, mapped_steps, pose_deltas
from model.modeling_pact import PactModel
from model.training import (
    PactLosses,
    TrainSettings,
    lr_at,
    param_groups,
    train,
    training_device,
    validation_losses,
    validation_windows,
    variance_floor,
)


def test_pose_deltas_integrate_back_to_the_trajectory():
    rng = np.random.default_rng(0)
    pose = np.cumsum(rng.normal(0, 0.2, (50, 3)), axis=0)
    pose[:, 2] = (pose[:, 2] + np.pi) % (2 * np.pi) - np.pi
    back = integrate_deltas(pose_deltas(pose), pose[0])
    assert np.allclose(back[:, :2], pose[:, :2], atol=1e-4)


def test_windows_are_k_steps_of_one_episode(dataset):
    episodes = load_episodes(dataset, "train")
    data = WindowDataset(episodes, 4)
    assert len(data) == sum(len(e) - 3 for e in episodes)
    item = data[len(episodes[0]) - 4]  # the last window of episode 0
    assert item["ranges"].shape == (4, 720) and item["action"].shape == (4, 1)
    assert np.array_equal(item["ranges"].numpy(), episodes[0].ranges[-4:])
    assert item["local_map"].shape == (mapped_steps(4), 64, 64) == (2, 64, 64)
    assert np.array_equal(item["local_map"].numpy(), episodes[0].local_map[-2:])
    assert np.allclose(item["delta"][1:].numpy(), pose_deltas(episodes[0].pose)[-3:])


def test_batches_are_a_function_of_seed_and_step_and_ranks_split_them():
    full = list(StepBatchSampler(100, 8, steps=30, seed=3))
    assert full == list(StepBatchSampler(100, 8, steps=30, seed=3))
    assert full[17:] == list(StepBatchSampler(100, 8, steps=30, seed=3, start_step=17))  # resume
    ranks = [list(StepBatchSampler(100, 8, steps=30, seed=3, rank=r, world=2)) for r in range(2)]
    for step in range(30):
        assert sorted(ranks[0][step] + ranks[1][step]) == sorted(full[step])
    assert full[0] != list(StepBatchSampler(100, 8, steps=1, seed=4))[0]


def test_weight_decay_split_follows_the_paper():
    model = PactModel(tiny_config())
    groups = {g["name"]: g for g in param_groups(model, 0.1, 1e-4)}
    ids = {name: {id(p) for p in g["params"]} for name, g in groups.items()}
    assert groups["transformer"]["weight_decay"] == 0.1 and groups["other"]["weight_decay"] == 1e-4
    assert groups["no_decay"]["weight_decay"] == 0.0
    block = model.trunk.blocks[0]
    assert id(block.attn.qkv.weight) in ids["transformer"] and id(block.mlp[0].weight) in ids["transformer"]
    assert id(block.attn.qkv.bias) in ids["no_decay"] and id(block.ln_1.weight) in ids["no_decay"]
    assert id(model.trunk.global_pos.weight) in ids["no_decay"] and id(model.trunk.ln_f.weight) in ids["no_decay"]
    assert id(model.heads["mapping"].fc.weight) in ids["other"]
    assert id(model.state_tokenizer.point_mlp[0].weight) in ids["other"]
    assert sum(len(v) for v in ids.values()) == len(list(model.parameters()))


def test_schedule_warms_up_over_five_percent_then_decays():
    s = TrainSettings("pretrain", "d", "o", steps=1000)
    lrs = [lr_at(i, s) for i in range(1000)]
    assert lrs[0] < lrs[25] < lrs[49] == pytest.approx(6e-4)
    assert all(a >= b for a, b in zip(lrs[49:], lrs[50:], strict=False))
    assert lrs[-1] == pytest.approx(6e-5, rel=0.01)
    assert TrainSettings("finetune", "d", "o", task="mapping").base_lr == 6e-5


def test_constant_tokenizer_cannot_zero_the_state_loss():
    tokens = torch.randn(1, 1, 32).expand(16, 8, 32)  # every observation -> the same token
    assert variance_floor(tokens).item() == pytest.approx(0.5, abs=1e-4)
    assert variance_floor(torch.randn(16, 8, 32)).item() < 0.05


def _batch(dataset, k, n=16, prefix_steps=0):
    data = WindowDataset(load_episodes(dataset, "train"), k, prefix_steps=prefix_steps)
    return torch.utils.data.default_collate([data[i] for i in range(0, 8 * n, 8)])


def _streaming_model() -> PactModel:
    torch.manual_seed(0)
    return PactModel(tiny_config(trunk="streaming"))


@pytest.mark.parametrize("policy_bins", [0, 27], ids=["regressed-policy", "binned-policy"])
def test_tiny_model_overfits_a_tiny_batch(dataset, policy_bins):
    torch.manual_seed(0)
    model = PactModel(tiny_config(policy_bins=policy_bins))
    losses = PactLosses(model, ("state", "action", "odometry", "mapping"))
    first, last = fit_one_batch(losses, _batch(dataset, model.cfg.context_steps), 300)
    assert last["loss"] < 0.4 * first["loss"], (first, last)
    for term in ("action", "state", "odometry", "mapping"):
        assert last[term] < 0.7 * first[term], (term, first[term], last[term])


def test_scan_state_target_is_the_next_scan_over_its_returns_only(dataset):
    torch.manual_seed(0)
    model = PactModel(tiny_config(state_target="scan"))
    cfg = model.cfg
    batch = _batch(dataset, cfg.context_steps, n=4)
    losses = PactLosses(model, ("state",)).eval()
    with torch.no_grad():
        xs, xa = model.split(model(batch["ranges"], batch["action"]))
        pred = model.state_head(xs[:, :-1], xa[:, :-1])
        assert pred.shape[-1] == cfg.num_points
        ranges = batch["ranges"][:, 1:, :: cfg.beam_stride]
        returns = torch.isfinite(ranges) & (ranges <= cfg.scan.range_max)
        assert returns.any() and not returns.all()  # the recorded scans have beams with no return
        scans = torch.nan_to_num(batch["ranges"][..., :: cfg.beam_stride], posinf=0.0) / cfg.scan.range_max
        error = (pred - scans[:, 1:]).square()
        out = losses(batch)
        assert float(out["state"]) == pytest.approx(float(error[returns].mean()), rel=1e-5)
        # Logged beside it: predicting each next scan as the current one (a no-return beam as 0).
        copy = (scans[:, :-1] - scans[:, 1:]).square()
        assert float(out["state_copy"]) == pytest.approx(float(copy[returns].mean()), rel=1e-5)
        assert float(out["loss"]) == pytest.approx(float(out["state"]))  # the reference is not trained
        # A return made out of range has no target either: what the head says there cannot matter.
        blind = dict(batch, ranges=batch["ranges"].clone())
        blind["ranges"][:, 2:, 0] = cfg.scan.range_max + 5.0
        returns[:, 1:, 0] = False
        assert float(losses(blind)["state"]) == pytest.approx(float(error[returns].mean()), rel=1e-5)
    first, last = fit_one_batch(PactLosses(model, ("state", "action")), batch, 100)
    assert last["state"] < 0.5 * first["state"], (first, last)


def test_scan_state_target_is_for_lidar_only():
    with pytest.raises(ConfigError, match="state_target scan needs lidar"):
        tiny_config(observation="rgb", state_target="scan")


def test_tiny_polar_mapping_head_fits_a_tiny_batch_through_its_renderer(dataset):
    torch.manual_seed(0)
    model = PactModel(tiny_config(mapping_decoder="polar"))
    first, last = fit_one_batch(PactLosses(model, ("mapping",)), _batch(dataset, model.cfg.context_steps, n=8), 40)
    assert last["loss"] == pytest.approx(last["mapping"] + last["mapping_range"])  # both terms train
    assert last["mapping"] < 0.7 * first["mapping"], (first, last)
    assert last["mapping_range"] < first["mapping_range"] - 0.5, (first, last)  # nats: ranges placed, scales shrunk


def test_a_mapping_head_that_reads_the_scan_fits_the_scan_at_once_and_a_finetune_gives_a_run_one(dataset, tmp_path):
    """Reading the scan, the polar head's ranges start at the scan's returns (its range NLL is
    already low) and the map fits; finetuning an --init run with mapping_reads_scan keeps every
    weight but the head's range MLP, which is new."""
    torch.manual_seed(0)
    batch = _batch(dataset, 4, n=8)
    plain = PactLosses(PactModel(tiny_config(mapping_decoder="polar")), ("mapping",))
    reader = PactLosses(PactModel(tiny_config(mapping_decoder="polar", mapping_reads_scan=True)), ("mapping",))
    with torch.no_grad():
        assert reader(batch)["mapping_range"] < plain(batch)["mapping_range"] - 1.0  # nats: the ranges are the scan's
    first, last = fit_one_batch(reader, batch, 40)
    assert last["mapping"] < 0.7 * first["mapping"], (first, last)

    common = dict(batch_size=8, workers=0, log_every=1, ckpt_every=100)
    pre = train(TrainSettings("joint", str(dataset), str(tmp_path / "joint"), steps=2, **common),
                tiny_config(mapping_decoder="polar"))  # fmt: skip
    ft = train(TrainSettings("finetune", str(dataset), str(tmp_path / "ft"), task="mapping", freeze=True,
                             init=str(pre), mapping_reads_scan=True, mapping_memory_scans=3, steps=2, lr=1e-3,
                             **common))  # fmt: skip
    assert load_checkpoint(ft)[0].cfg.mapping_reads_scan and not load_checkpoint(pre)[0].cfg.mapping_reads_scan
    assert load_checkpoint(ft)[0].cfg.mapping_memory_scans == 3  # not learned: the published config carries it
    before, after = _weights(pre), _weights(ft)
    assert set(after) - set(before) == {
        "heads.mapping.cell_hit_logit",
        "heads.mapping.cell_free_logit",
    }  # the scan's cells
    grown = {k for k in before if before[k].shape != after[k].shape}
    assert grown == {"heads.mapping.ranges.0.weight"}
    assert all(torch.equal(before[k], after[k]) for k in before if not k.startswith("heads.mapping."))
    with pytest.raises(ValueError, match="task mapping"):
        TrainSettings("finetune", "d", "o", task="odometry", init=str(pre), mapping_reads_scan=True).validate()


def test_a_registering_odometry_head_beats_its_prior_at_once_and_a_finetune_gives_a_run_one(dataset, tmp_path):
    """Registering the scans, an untrained odometry head's pose is already near the recorded
    motion (its prior is noise); its loss trains the prior and the precision; finetuning an
    --init run with odometry_registers_scans keeps every weight and adds the precision."""
    torch.manual_seed(0)
    batch = _batch(dataset, 4, n=8)
    losses = PactLosses(PactModel(tiny_config(odometry_registers_scans=True)), ("odometry",))
    with torch.no_grad():
        out = losses(batch)
    assert out["odometry_registered"] < 0.1 * (out["odometry"] - out["odometry_registered"]), out
    first, last = fit_one_batch(losses, batch, 20)
    assert last["odometry"] < first["odometry"], (first, last)

    common = dict(batch_size=8, workers=0, log_every=1, ckpt_every=100)
    pre = train(TrainSettings("joint", str(dataset), str(tmp_path / "joint"), steps=2, **common), tiny_config())
    ft = train(TrainSettings("finetune", str(dataset), str(tmp_path / "ft"), task="odometry", freeze=True,
                             init=str(pre), odometry_registers_scans=True, steps=2, lr=1e-3, **common))  # fmt: skip
    assert load_checkpoint(ft)[0].cfg.odometry_registers_scans
    before, after = _weights(pre), _weights(ft)
    assert set(after) - set(before) == {"heads.odometry.log_precision"}
    assert all(torch.equal(before[k], after[k]) for k in before if not k.startswith("heads.odometry."))
    with pytest.raises(ValueError, match="task odometry"):
        TrainSettings("finetune", "d", "o", task="mapping", init=str(pre), odometry_registers_scans=True).validate()


def _weights(run: Path) -> dict[str, torch.Tensor]:
    return load_file(run / "model.safetensors")


def test_frozen_finetune_changes_only_the_head(dataset, tmp_path):
    common = dict(batch_size=8, workers=0, log_every=1, ckpt_every=100)
    pre = train(TrainSettings("pretrain", str(dataset), str(tmp_path / "pre"), steps=4, **common), tiny_config())
    ft = train(TrainSettings("finetune", str(dataset), str(tmp_path / "ft"), task="odometry", freeze=True,
                             init=str(pre), steps=4, lr=1e-3, **common))  # fmt: skip
    before, after = _weights(pre), _weights(ft)
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(k.startswith("heads.odometry.") for k in changed), changed
    assert all(torch.equal(before[k], after[k]) for k in before if k.startswith(("state_tokenizer.", "trunk.")))
    rows = [json.loads(line) for line in (ft / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3, 4] and "odometry" in rows[0] and rows[0]["tokens_per_s"] > 0
    lineage = json.loads((ft / "metrics.json").read_text())["init_run"]  # how the frozen backbone was made
    assert lineage["run"] == str(pre) and lineage["settings"]["mode"] == "pretrain" and lineage["train"]["step"] == 4


def test_each_checkpoint_is_scored_on_the_validation_split(dataset, tmp_path):
    settings = TrainSettings("pretrain", str(dataset), str(tmp_path / "pre"), steps=4, batch_size=8, workers=0,
                             ckpt_every=2, action_noise=0.2)  # fmt: skip
    run = train(settings, tiny_config())
    rows = [json.loads(line) for line in (run / "validation.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [2, 4] and rows[0]["loss"] != rows[1]["loss"]
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["validation"] == rows[-1] and metrics["data"]["val_windows"] > 0
    assert (run / "training_curves.png").read_bytes().startswith(b"\x89PNG")
    model, _ = load_checkpoint(run)  # the logged number is the saved weights' loss on the val windows
    again = validation_losses(PactLosses(model, ("state", "action")), validation_windows(settings, model.cfg), 8)
    assert again["loss"] == pytest.approx(rows[-1]["loss"], rel=1e-4)


def test_curves_plot_each_settings_seeds_and_name_what_is_missing(dataset, tmp_path):
    from typer.testing import CliRunner

    from pact.cli import build_app

    runs = []
    for seed in (0, 1, 2):
        settings = TrainSettings("pretrain", str(dataset), str(tmp_path / f"s{seed}"), steps=4, batch_size=8,
                                 workers=0, ckpt_every=2, seed=seed)  # fmt: skip
        runs.append(str(train(settings, tiny_config())))
    png, out = tmp_path / "curves.png", tmp_path / "curves.json"
    args = ["train", "curves", f"two seeds={runs[0]},{runs[1]}", f"third={runs[2]}", "--term", "state"]
    result = CliRunner().invoke(build_app("train"), [*args, "--out", str(png), "--json", str(out)])
    assert result.exit_code == 0, result.output
    curves = json.loads(out.read_text())["curves"]
    logged = [
        [json.loads(line)["state"] for line in (Path(r) / "validation.jsonl").read_text().splitlines()] for r in runs
    ]
    assert curves["two seeds"]["steps"] == [2, 4] and list(curves["two seeds"]["runs"].values()) == logged[:2]
    assert "two seeds" in result.output and png.read_bytes().startswith(b"\x89PNG")
    for bad, reason in ((["odometry"], "validation 'odometry'"), ([], "LABEL=RUN")):
        argv = ["train", "curves", *(["x=" + runs[0], "--term", *bad] if bad else ["nolabel"]), "--out", str(png)]
        result = CliRunner().invoke(build_app("train"), argv)
        said = " ".join(result.output.replace("│", " ").split())  # the error box wraps its lines
        assert result.exit_code == 2 and reason in said, result.output


def _losses_logged(run: Path) -> list[dict]:
    """metrics.jsonl without the wall-clock column."""
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k != "tokens_per_s"} for r in rows]


TRAIN_SCRIPT = """
import sys
sys.path.insert(0, {tests!r})
from model_fixtures import tiny_config
from model.training import TrainSettings, train
train(TrainSettings("joint", {data!r}, sys.argv[1], steps=60, batch_size=8, workers=2, log_every=3, ckpt_every=3,
                    resume=True, seed=7), tiny_config(dropout=0.1))
"""


@pytest.mark.slow  # 13 s on a lightly loaded 2-core machine, ~60 s on a busy one
@pytest.mark.timeout(240)
def test_resume_after_kill_matches_an_uninterrupted_run(dataset, tmp_path):
    script = TRAIN_SCRIPT.format(tests=str(Path(__file__).parent), data=str(dataset))
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[1])}
    run = [sys.executable, "-c", script]
    subprocess.run([*run, str(tmp_path / "whole")], check=True, env=env, capture_output=True, timeout=200)

    killed = tmp_path / "killed"
    proc = subprocess.Popen([*run, str(killed)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if (killed / "train_state.pt").exists() and (killed / "metrics.jsonl").read_text().count("\n") >= 4:
            break
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)  # children (DataLoader workers) exit when their parent dies
    proc.wait()
    interrupted_at = torch.load(killed / "train_state.pt", weights_only=False)["step"]
    assert 0 < interrupted_at < 60, "the kill should land mid-run"
    load_checkpoint(killed)  # what is on disk after a kill is a whole checkpoint
    subprocess.run([*run, str(killed)], check=True, env=env, capture_output=True, timeout=200)

    a, b = _weights(tmp_path / "whole"), _weights(killed)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert _losses_logged(tmp_path / "whole") == _losses_logged(killed)
    validation = [(run / "validation.jsonl").read_text() for run in (tmp_path / "whole", killed)]
    assert validation[0] == validation[1] and validation[0].count("\n") == 20


def test_action_noise_trains_the_policy_on_noisy_windows_and_odometry_on_clean_ones(dataset):
    model = PactModel(tiny_config())
    losses = PactLosses(model, ("action", "odometry"), action_noise=0.2)
    batch = _batch(dataset, model.cfg.context_steps, n=4)
    changed = {**batch, "action": batch["action"].clone()}
    changed["action"][1::2] += 0.1  # odd windows: clean inputs, odometry only
    torch.manual_seed(0)
    a = losses(batch)
    torch.manual_seed(0)
    b = losses(changed)
    assert torch.equal(a["action"], b["action"]) and not torch.equal(a["odometry"], b["odometry"])


def test_episodes_without_map_labels_train_every_term_but_mapping(dataset):
    from dataclasses import replace

    episodes = load_episodes(dataset, "train", limit=3)
    unlabelled = [replace(e, local_map=None) for e in episodes]
    with pytest.raises(ValueError, match="some episodes have map labels and some do not"):
        WindowDataset([*episodes[:1], *unlabelled[1:]], 4)
    data = WindowDataset(unlabelled, 4)
    assert "local_map" not in data[0]
    batch = torch.utils.data.default_collate([data[i] for i in range(8)])
    model = PactModel(tiny_config())
    out = PactLosses(model, ("state", "action", "odometry", "mapping"))(batch)
    assert "mapping" not in out and torch.isclose(out["loss"], out["state"] + out["action"] + out["odometry"])
    out["loss"].backward()
    assert all(p.grad is None for p in model.heads["mapping"].parameters())


def test_a_streaming_trunks_windows_carry_the_steps_before_them(dataset):
    episodes = load_episodes(dataset, "train")
    data = WindowDataset(episodes, 4, prefix_steps=4)
    first, later = data[0], data[6]  # the episode's first window, and one 6 steps in
    assert first["prefix_valid"].tolist() == [False] * 4 and not first["prefix_ranges"].any()
    assert later["prefix_valid"].all() and first["prefix_action"].shape == (4, 1)
    assert np.array_equal(later["prefix_ranges"].numpy(), episodes[0].ranges[2:6])
    partial = data[2]  # two steps before it exist: front-padded
    assert partial["prefix_valid"].tolist() == [False, False, True, True]
    assert np.array_equal(partial["prefix_ranges"][2:].numpy(), episodes[0].ranges[:2])


def test_a_tiny_streaming_model_trains_with_its_cached_prefix(dataset):
    model = _streaming_model()
    k = model.cfg.context_steps
    batch = _batch(dataset, k, prefix_steps=k)
    losses = PactLosses(model, ("state", "action", "odometry", "mapping"))
    with torch.no_grad():  # the prefix is seen: the same window after another past embeds differently
        cut = {**batch, "prefix_valid": torch.zeros_like(batch["prefix_valid"])}
        assert losses.eval()(batch)["loss"] != losses(cut)["loss"]
    first, last = fit_one_batch(losses.train(), batch, 150)
    assert last["loss"] < 0.4 * first["loss"], (first, last)


def test_the_streaming_prefix_defaults_to_one_window_and_can_be_set():
    from model.training import stream_prefix_steps

    streaming, window = tiny_config(trunk="streaming"), tiny_config()
    settings = TrainSettings("joint", "d", "o")
    assert stream_prefix_steps(streaming, settings) == streaming.context_steps
    assert stream_prefix_steps(window, settings) == 0  # the window trunk sees no past beyond its window
    assert stream_prefix_steps(streaming, TrainSettings("joint", "d", "o", stream_prefix=23)) == 23
    with pytest.raises(ValueError, match="stream_prefix"):
        TrainSettings("joint", "d", "o", stream_prefix=-1).validate()


def test_action_noise_reaches_a_streaming_trunks_cached_prefix_in_the_policy_windows(dataset):
    model = _streaming_model()
    k = model.cfg.context_steps
    batch = _batch(dataset, k, n=8, prefix_steps=k)
    seen = []
    encode = model.trunk.encode
    model.trunk.encode = lambda tokens, actions, *args, **kwargs: (
        seen.append(actions) or encode(tokens, actions, *args, **kwargs)
    )
    PactLosses(model, ("action", "odometry"), action_noise=0.2).train()(batch)
    prefix_in = seen[0]  # the prefix is cached first, then the window runs after it
    clean = batch["prefix_action"]
    assert not torch.equal(prefix_in[0::2], clean[0::2])  # the policy's windows: their past is noisy too
    assert torch.equal(prefix_in[1::2], clean[1::2])  # the dynamics windows keep the true actions


def test_auto_device_is_the_gpu_where_pytorch_sees_one_and_is_recorded(dataset, tmp_path):
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert training_device("auto", 1).type == expected
    assert training_device("auto", 2).type == "cpu"  # torchrun trains on CPUs over gloo
    settings = TrainSettings("pretrain", str(dataset), str(tmp_path / "pre"), steps=2, batch_size=4, workers=0,
                             ckpt_every=2, log_every=1)  # fmt: skip
    run = train(settings, tiny_config())
    assert json.loads((run / "metrics.json").read_text())["train"]["device"] == expected
    model, _ = load_checkpoint(run)  # saved as CPU tensors whatever it trained on
    assert {p.device.type for p in model.parameters()} == {"cpu"}


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA GPU")
def test_asking_for_a_gpu_that_is_not_there_is_a_one_line_error(dataset, tmp_path):
    from typer.testing import CliRunner

    from pact.cli import build_app

    argv = ["train", "pretrain", "--data", str(dataset), "--out", str(tmp_path / "pre"), "--steps", "1"]
    result = CliRunner().invoke(build_app("train"), [*argv, "--device", "cuda"])
    assert result.exit_code == 2 and "sees no CUDA GPU" in result.output and not (tmp_path / "pre").exists()
    result = CliRunner().invoke(build_app("train"), [*argv, "--device", "tpu"])
    assert result.exit_code == 2 and "device must be one of" in result.output


def rescanned(src: Path, dst: Path, layout, rate_hz: float) -> Path:
    """``src``'s episodes as another scanner would have recorded them: its beams resampled onto
    ``layout`` (exact where the beams coincide), and the dataset saying so."""
    from sim.dataset import open_dataset, write_episode, write_meta
    from sim.sensor import BeamLayout, resample_ranges

    ds = open_dataset(src)
    dst.mkdir()
    meta = {**ds.meta, "sensor": dataclasses.asdict(layout), "scan_rate_hz": rate_hz}
    for name in ds.episode_names():
        ep = ds.load(name)
        ranges = resample_ranges(ep.ranges, BeamLayout.from_config(ds.sensor), layout)
        write_episode(dst, dataclasses.replace(ep, ranges=ranges), map_labels=ds.map_labels)
    write_meta(dst, meta)
    return dst


def test_a_model_finetunes_on_another_scanners_data_and_says_which_sensors_it_knows(dataset, tmp_path):
    """A 720-beam model finetuned on a 360-beam RPLIDAR's data reads it resampled onto its own
    beams (as the backbone serves it), and its metrics list both sensors with their rates."""
    from sim.scanners import scanner
    from sim.sensor import resample_ranges

    rplidar = scanner("rplidar-a1")
    other = rescanned(dataset, tmp_path / "rplidar", rplidar.layout(), rplidar.rate_hz)
    common = dict(batch_size=8, workers=0, log_every=1, ckpt_every=100)
    pre = train(TrainSettings("pretrain", str(dataset), str(tmp_path / "pre"), steps=2, **common), tiny_config())
    ft = train(TrainSettings("finetune", str(other), str(tmp_path / "ft"), task="odometry", init=str(pre), steps=2,
                             **common))  # fmt: skip
    model, metrics = load_checkpoint(ft)
    assert model.cfg.scan.num_beams == 720
    sensors = metrics["data"]["sensors"]
    assert [s["sensor"]["num_beams"] for s in sensors] == [720, 360] and sensors[1]["scan_rate_hz"] == 5.5
    (read,) = load_episodes(other, "test", scan=model.cfg.scan)
    (native,) = load_episodes(other, "test")
    expected = resample_ranges(native.ranges, rplidar.layout(), model.cfg.scan.layout())
    np.testing.assert_array_equal(read.ranges, expected)
    np.testing.assert_array_equal(read.ranges[:, ::2], native.ranges)  # 1-degree beams on the 0.5-degree grid
