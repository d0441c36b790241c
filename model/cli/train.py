"""`pact train pretrain|finetune|joint|dagger|bench|curves`.

The training commands take the options of model/cli/options.py (declared once for the three);
torch and the training stack are imported inside the commands so `pact --help` stays fast.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import typer

from model.cli.evaluate import load_run, store_eval
from model.cli.options import CONFIG_FIELD, LOOP_FIELDS, command, experimental_note, option_flag, training_options
from sim.cli_options import (
    DATASET_OUT,
    DROPOUT,
    EPISODES,
    EXPERT,
    MAP,
    MAX_STEPS,
    MIN_GOAL_DISTANCE,
    RANGE_NOISE,
    SEED,
    SPEED,
    WAYPOINT_RADIUS,
    WORKERS,
    record_car,
)


def _model_config(o: dict[str, Any]):
    """The --preset with the command's architecture options (one left unset is None and keeps the preset's)."""
    from model.configuration_pact import preset

    overrides = {field: o[name] for name, field in CONFIG_FIELD.items() if o.get(name) is not None}
    for name in CONFIG_FIELD:
        if o.get(name) not in (None, False) and (note := experimental_note(name)):  # a flag left off is not set
            typer.echo(f"warning: --{name.replace('_', '-')} is {note}", err=True)
    return preset(o["preset_name"], **overrides)


def _settings(mode: str, o: dict[str, Any], **extra: Any):
    """The TrainSettings of `pact train MODE` from its options ``o`` (and the mode's own ``extra`` fields)."""
    from model.training import TrainSettings

    loop = {name: o[name] for name in LOOP_FIELDS}
    return TrainSettings(mode, o["data"], str(o["out"]), add_data=tuple(o["add_data"] or ()), **loop, **extra)


def _from_scratch(mode: str, o: dict[str, Any]):
    """The TrainSettings and model config of `pretrain` or `joint` (the same loop and architecture options)."""
    return _settings(mode, o, objective=o["objective"], stream_prefix=o["stream_prefix"]), _model_config(o)


def _publish(run: Path, target: Path) -> None:
    """Copy a run's loadable files (config, weights, metrics) into ``target``."""
    from model.checkpoint import CONFIG_FILE, METRICS_FILE, WEIGHTS_FILE

    target.mkdir(parents=True, exist_ok=True)
    for name in (CONFIG_FILE, WEIGHTS_FILE, METRICS_FILE):
        shutil.copyfile(run / name, target / name)
    typer.echo(f"published {run} -> {target}")


def _run(settings, cfg, o: dict[str, Any]) -> None:
    """Train, then (rank 0, where the command has the options) evaluate and publish."""
    from model.training import train, training_device

    try:  # bad settings are the user's to fix: a one-line reason, not a traceback
        settings.validate()
        training_device(settings.device, int(os.environ.get("WORLD_SIZE", "1")))
    except ValueError as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(code=2) from None
    from model.checkpoint import CheckpointError
    from model.configuration_pact import ConfigError
    from sim.dataset import DatasetError

    try:  # data, an --init run or a config that cannot be used: found as training opens them
        run = train(settings, cfg)
    except (DatasetError, ConfigError, CheckpointError) as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(code=2) from None
    if int(os.environ.get("RANK", "0")) != 0:
        return
    if o.get("evaluate"):
        from model.evaluation import evaluate_run

        model, metrics = load_run(run)
        result = evaluate_run(
            model, o["eval_data"] or settings.data, deployments=o["deployments"], max_steps=o["max_steps"]
        )
        store_eval(run, metrics, result)
        typer.echo(json.dumps(result, indent=2))
    if o.get("publish"):
        _publish(run, o["publish"])


def register(app: typer.Typer) -> None:
    """Add `pact train …` to the root app."""
    train_app = typer.Typer(
        help="Pretrain PACT, finetune its heads, or train every head jointly from scratch. "
        "Runs under torchrun for data-parallel training (gloo).",
        no_args_is_help=True,
    )
    app.add_typer(train_app, name="train")

    @command(train_app, "pretrain", training_options("pretrain"))
    def pretrain(o: dict[str, Any]) -> None:
        """Self-supervised pretraining: predict a_t from X(s_t) and s_{t+1} (its token, or --state-target scan: its
        ranges) from (X(s_t), X(a_t))."""
        _run(*_from_scratch("pretrain", o), o)

    finetune_options = training_options("finetune")
    # What finetune's architecture options are: they shape a model only with --init scratch.
    architecture = [opt for opt in finetune_options if opt.name == "preset_name" or opt.name in CONFIG_FIELD]

    @command(train_app, "finetune", finetune_options)
    def finetune(o: dict[str, Any]) -> None:
        """Train one head on a pretrained (or random) representation, frozen (F) or trainable (T)."""
        scratch = o["init"] == "scratch"
        given = {opt.name: o[opt.name] != "small" if opt.name == "preset_name" else o[opt.name] for opt in architecture}
        if o["task"] == "mapping":  # a new head on the run's backbone: see TrainSettings.mapping_reads_scan
            given["mapping_reads_scan"] = scratch and given["mapping_reads_scan"]
        if o["task"] == "odometry":  # likewise: TrainSettings.odometry_registers_scans
            given["odometry_registers_scans"] = scratch and given["odometry_registers_scans"]
        if not scratch:  # not learned: set on the --init run itself (TrainSettings.mapping_memory_scans)
            given["mapping_memory_scans"] = None
        ignored = [option_flag(opt) for opt in architecture if given[opt.name] not in (None, False)]
        if ignored and not scratch:
            typer.echo(
                f"error: {', '.join(ignored)} shape a model from scratch; --init {o['init']} keeps its own", err=True
            )
            raise typer.Exit(code=2)
        settings = _settings(
            "finetune", o, task=o["task"], freeze=o["freeze"], init=None if scratch else o["init"],
            mapping_reads_scan=bool(o["mapping_reads_scan"]) and not scratch,
            odometry_registers_scans=bool(o["odometry_registers_scans"]) and not scratch,
            mapping_memory_scans=None if scratch else o["mapping_memory_scans"],
            augment_shift_m=o["augment_shift_m"], augment_turn_deg=o["augment_turn_deg"],
        )  # fmt: skip
        _run(settings, _model_config(o) if scratch else None, o)

    @command(train_app, "joint", training_options("joint"))
    def joint(o: dict[str, Any]) -> None:
        """Joint multi-head training from scratch: policy, odometry, mapping (+ the pretraining terms)."""
        _run(*_from_scratch("joint", o), o)

    @train_app.command("dagger")
    def dagger(
        policy: Path = typer.Option(
            ..., "--policy", help="run directory whose policy drives; the expert labels every state it visits"
        ),
        beta: float = typer.Option(
            0.0, "--beta", help="share of steps that execute the expert's steering instead of the policy's"
        ),
        map_source: str = MAP,
        episodes: int = EPISODES,
        out: Path = DATASET_OUT,
        workers: int = WORKERS,
        seed: int = SEED,
        max_steps: int = MAX_STEPS,
        min_goal_distance: float = MIN_GOAL_DISTANCE,
        speed: float = SPEED,
        range_noise: float = RANGE_NOISE,
        dropout: float = DROPOUT,
        waypoint_radius: float = WAYPOINT_RADIUS,
        expert: str = EXPERT,
    ) -> None:
        """Record a DAgger round: the --policy run drives the simulated car, the expert labels
        (expert_action); train the next policy on the union with `--add-data`."""
        from model.dagger import DaggerConfig, record_dagger

        settings = dict(
            episodes=episodes, seed=seed, workers=workers, max_steps=max_steps, min_goal_distance=min_goal_distance,
            speed=speed, range_noise_std=range_noise, dropout=dropout, waypoint_radius=waypoint_radius,
            expert=expert, policy=str(policy), beta=beta,
        )  # fmt: skip
        record_car(
            map_source, seed, out, lambda occ: record_dagger(occ, out, DaggerConfig(**settings), map_source=map_source)
        )

    @train_app.command("bench")
    def bench(
        only: list[str] = typer.Option(None, "--only", help="first word of a candidate to time (repeatable)"),
        repeats: int = typer.Option(5, help="timed steps per config (median reported)"),
    ) -> None:
        """Time one training step (batch 32, all losses) of the paper config, `small`, and its variants."""
        from model.bench import run

        run(only, repeats)

    @train_app.command("curves")
    def curves(
        groups: list[str] = typer.Argument(
            ..., help="LABEL=RUN[,RUN...] per setting, e.g. scratch=runs/s0,runs/s1 pretrained=runs/p0,runs/p1"
        ),
        term: str = typer.Option("loss", help="validation term: loss | action | state | odometry | mapping | ..."),
        out: Path = typer.Option(..., "--out", "-o", help="the PNG to write"),
        json_out: Path = typer.Option(None, "--json", help="also write every run's curve here"),
    ) -> None:
        """Validation curves of several settings on one plot (seeds: their mean, and a band from
        lowest to highest), and each setting's last and best checkpoint: has it plateaued, and
        does a pretrained start learn faster than a scratch one?"""
        import numpy as np
        from rich.console import Console
        from rich.table import Table

        from model.figures import validation_curves

        parsed = {}
        for group in groups:
            label, sep, runs = group.partition("=")
            if not sep or not label or not runs:
                raise typer.BadParameter(f"{group!r} is not LABEL=RUN[,RUN...]", param_hint="GROUPS")
            parsed[label] = [Path(run) for run in runs.split(",")]
        try:
            result = validation_curves(parsed, term, out)
        except ValueError as err:
            raise typer.BadParameter(str(err), param_hint="GROUPS") from None
        table = Table(title=f"validation {term} ({out})")
        for column in ("setting", "runs", "last step", "last: mean (min-max)", "best step (mean)"):
            table.add_column(column, justify="right")
        for label, curve in result.items():
            values = np.array(list(curve["runs"].values()))
            mean, best = values.mean(0), int(np.argmin(values.mean(0)))
            last = f"{mean[-1]:.4g} ({values[:, -1].min():.4g}-{values[:, -1].max():.4g})"
            best_cell = f"{curve['steps'][best]} ({mean[best]:.4g})"
            table.add_row(label, str(len(values)), str(curve["steps"][-1]), last, best_cell)
        Console(width=120).print(table)
        if json_out:
            json_out.parent.mkdir(parents=True, exist_ok=True)
            json_out.write_text(json.dumps({"term": term, "curves": result}, indent=2) + "\n")
