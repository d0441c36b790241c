"""Each CLI default has one source: the serving commands' options (typer's and the typer-free head
parser's) and the training options hold their owners' constants, read off the command objects
rather than scraped from the --help text; the help texts that name a default are built from it."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import pytest
import typer.main

from model.cli.options import CLI_ACTION_NOISE, CLI_WORKERS, FINETUNE_STEPS, LOOP_FIELDS, PEAK_LR, settings_defaults
from server.backbone import DEFAULT_MAX_TOKENIZE, BackboneConfig
from server.cli import serve_app
from server.cli import up as up_command
from server.head_cli import THREADS, parser
from server.heads import DEFAULT_STATE_TTL_S
from server.launch import SMALL_MACHINE_CPUS, StackPlan
from server.monitor import MonitorConfig


def field_defaults(cls) -> dict[str, object]:
    return {f.name: f.default for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING}


def options(command) -> dict[str, object]:
    """A click command's parameters by name."""
    return {param.name: param for param in command.params}


def serve_command(name: str):
    return typer.main.get_command(serve_app).commands[name]


def up_options() -> dict[str, object]:
    app = typer.Typer()
    app.command("up")(up_command)
    return options(typer.main.get_command(app))


def test_backbone_options_are_backbone_config_defaults():
    params = options(serve_command("backbone"))
    fields = field_defaults(BackboneConfig)
    shared = set(params) & set(fields)
    assert {"batch_wait_ms", "max_batch", "max_tokenize", "session_ttl_s", "max_gap", "threads", "trunk_tokenizes",
            "variant", "max_rate_hz"} <= shared  # fmt: skip
    assert {name: params[name].default for name in shared} == {name: fields[name] for name in shared}


def test_backbone_max_tokenize_help_names_each_variants_default():
    """--max-tokenize defaults to None (the variant picks); its help states what each variant's is."""
    help_text = " ".join(options(serve_command("backbone"))["max_tokenize"].help.split())
    for variant, scans in DEFAULT_MAX_TOKENIZE.items():
        assert f"{variant} {scans}" in help_text
        assert BackboneConfig(variant=variant).max_tokenize == scans


def test_head_options_are_the_head_constants_in_typer_and_the_typer_free_parser():
    params = options(serve_command("head"))
    assert params["threads"].default == THREADS
    assert params["state_ttl_s"].default == DEFAULT_STATE_TTL_S
    lean = {action.dest: action.default for action in parser()._actions}
    assert lean["threads"] == THREADS
    assert lean["state_ttl_s"] == DEFAULT_STATE_TTL_S


def test_monitor_options_are_monitor_config_defaults():
    params = options(serve_command("monitor"))
    config = MonitorConfig()
    assert params["rate_hz"].default == config.rate_hz
    assert params["window_s"].default == config.window_s
    assert params["metrics_port"].default == field_defaults(StackPlan)["metrics_port"]
    assert f"{config.rate_hz:g} Hz: {config.budget_ms:.1f} ms" in " ".join(params["rate_hz"].help.split())


def test_gateway_and_up_take_the_stack_plans_ports_and_the_backbones_defaults():
    plan, backbone = field_defaults(StackPlan), field_defaults(BackboneConfig)
    assert options(serve_command("gateway"))["port"].default == plan["gateway_port"]
    params = up_options()
    assert params["gateway_port"].default == plan["gateway_port"]
    assert params["metrics_port"].default == plan["metrics_port"]
    assert params["threads"].default == backbone["threads"]
    assert params["variant"].default == backbone["variant"]
    assert f"machine of {SMALL_MACHINE_CPUS} cores or fewer" in " ".join(params["heads_together"].help.split())


def test_train_settings_defaults_read_from_the_source_are_the_dataclasses():
    from model.training import TrainSettings

    read = settings_defaults()
    assert read == {name: value for name, value in field_defaults(TrainSettings).items() if name in read}
    assert set(LOOP_FIELDS) - {"workers", "action_noise"} <= set(read)


@pytest.mark.parametrize("mode", ["pretrain", "finetune", "joint"])
def test_training_options_defaults_are_train_settings_or_the_clis_own(mode):
    from model.training import TrainSettings
    from pact.cli import build_app

    command = typer.main.get_command(build_app("train")).commands["train"].commands[mode]
    params = options(command)
    settings = field_defaults(TrainSettings)
    own = {"workers": CLI_WORKERS, "action_noise": CLI_ACTION_NOISE}  # the CLI's on purpose (model/cli/options.py)
    if mode == "finetune":
        own["steps"] = FINETUNE_STEPS
    assert {name: params[name].default for name in LOOP_FIELDS} == {
        name: own.get(name, settings[name]) for name in LOOP_FIELDS
    }
    if mode != "finetune":
        assert params["objective"].default == settings["objective"]
        assert params["stream_prefix"].default == settings["stream_prefix"]
    assert f"(default {PEAK_LR[mode]})" in params["lr"].help
    assert float(PEAK_LR[mode]) == TrainSettings(mode, "d", "o").base_lr


def test_experimental_knobs_are_tagged_and_warned_about_and_a_missing_dataset_is_one_line(tmp_path):
    """Each field of EXPERIMENTAL is tagged in `pact train joint --help`; setting one warns (one run
    checks that and the error for a dataset that is not there)."""
    from model.cli.options import CONFIG_FIELD, experimental_note, training_options
    from model.configuration_pact import EXPERIMENTAL

    flags = {name for name, field in CONFIG_FIELD.items() if field in EXPERIMENTAL}
    assert {CONFIG_FIELD[n] for n in flags} == set(EXPERIMENTAL)  # every one has an option
    helps = {o.name: o.default.help for o in training_options("joint")}
    for name in flags:
        assert helps[name].startswith("Experimental, measured and not adopted ("), name
        assert experimental_note(name)[len("experimental") :] in helps[name], name
    run = subprocess.run(
        [sys.executable, "-m", "pact", "train", "joint", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "o"),
         "--policy-bins", "27"], capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert "warning: --policy-bins is experimental, measured and not adopted" in run.stderr
    # A missing dataset is the user's mistake: one line and exit code 2, no traceback, no run left.
    assert run.returncode == 2 and "Traceback" not in run.stderr, run.stderr[-2000:]
    assert run.stderr.strip().splitlines()[-1] == f"error: {tmp_path / 'none'} is not a dataset: no meta.json"
    assert not (tmp_path / "o").exists()
