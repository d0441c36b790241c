"""`pact train pretrain|finetune|joint|dagger|bench` and `pact eval`: the model package's subcommands.

Torch and the training stack are imported inside the commands so `pact --help` stays fast.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import typer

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

DATA_HELP = "dataset directory recorded by `pact sim record` (meta.json + episodes/)"
NOISE_HELP = (
    "std (rad) of noise on the trunk's input actions while training (discrete actions: the probability each is "
    "swapped for a random one): stops the policy copying a_{t-1}"
)
OUT_HELP = (
    "run directory: config.json, model.safetensors, metrics.json, metrics.jsonl, validation.jsonl, "
    "training_curves.png, train_state.pt"
)


def _model_config(preset_name: str, **overrides: object):
    """The preset with the CLI's overrides (an option left unset is None and keeps the preset's)."""
    from model.configuration_pact import preset

    return preset(preset_name, **{k: v for k, v in overrides.items() if v is not None})


def _from_scratch(mode: str, o: dict):
    """The TrainSettings and model config of `pretrain` or `joint` from the command's options ``o``
    (the two commands take the same loop and architecture options)."""
    from model.training import TrainSettings

    settings = TrainSettings(mode, o["data"], str(o["out"]), objective=o["objective"], steps=o["steps"],
                             batch_size=o["batch_size"], lr=o["lr"], seed=o["seed"], workers=o["workers"],
                             ckpt_every=o["ckpt_every"], log_every=o["log_every"], max_episodes=o["max_episodes"],
                             resume=o["resume"], action_noise=o["action_noise"], stream_prefix=o["stream_prefix"],
                             add_data=tuple(o["add_data"] or ()), device=o["device"])  # fmt: skip
    cfg = _model_config(o["preset_name"], n_layer=o["layers"], context_steps=o["context"],
                        beam_stride=o["beam_stride"], pointnet_sectors=o["sectors"], dropout=o["dropout"],
                        policy_bins=o["policy_bins"], mapping_decoder=o["mapping_decoder"],
                        mapping_range_weight=o["mapping_range_weight"],
                        mapping_polar_bins=o["mapping_polar_bins"], trunk=o["trunk"],
                        state_target=o["state_target"], lidar_tokenizer=o["tokenizer"],
                        tokenizer_init=o["tokenizer_init"])  # fmt: skip
    return settings, cfg


def _publish(run: Path, target: Path) -> None:
    """Copy a run's loadable files (config, weights, metrics) into ``target``."""
    from model.checkpoint import CONFIG_FILE, METRICS_FILE, WEIGHTS_FILE

    target.mkdir(parents=True, exist_ok=True)
    for name in (CONFIG_FILE, WEIGHTS_FILE, METRICS_FILE):
        shutil.copyfile(run / name, target / name)
    typer.echo(f"published {run} -> {target}")


def _load(run: Path):
    """Load a run directory or exit with the checkpoint's own error message."""
    from model.checkpoint import CheckpointError, load_checkpoint

    try:
        return load_checkpoint(run)
    except CheckpointError as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(code=2) from None


def _store_eval(run: Path, metrics: dict, result: dict) -> None:
    """Keep an evaluation beside the training metrics in RUN/metrics.json (atomically)."""
    from model.checkpoint import METRICS_FILE, atomic_write_bytes

    atomic_write_bytes(run / METRICS_FILE, (json.dumps({**metrics, "eval": result}, indent=2) + "\n").encode())


def _run(
    settings, cfg, evaluate: bool, deployments: int, max_steps: int, publish: Path | None, eval_data: str | None = None
) -> None:
    from model.training import train, training_device

    try:  # bad settings are the user's to fix: a one-line reason, not a traceback
        settings.validate()
        training_device(settings.device, int(os.environ.get("WORLD_SIZE", "1")))
    except ValueError as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(code=2) from None
    run = train(settings, cfg)
    if int(os.environ.get("RANK", "0")) != 0:
        return
    if evaluate:
        from model.evaluation import evaluate_run

        model, metrics = _load(run)
        result = evaluate_run(model, eval_data or settings.data, deployments=deployments, max_steps=max_steps)
        _store_eval(run, metrics, result)
        typer.echo(json.dumps(result, indent=2))
    if publish:
        _publish(run, publish)


def register(app: typer.Typer) -> None:
    """Add `pact train …` and `pact eval` to the root app."""
    train_app = typer.Typer(
        help="Pretrain PACT, finetune its heads, or train every head jointly from scratch. "
        "Runs under torchrun for data-parallel training (gloo).",
        no_args_is_help=True,
    )
    app.add_typer(train_app, name="train")

    common = {
        "data": typer.Option(..., "--data", help=DATA_HELP),
        "add_data": typer.Option(
            None,
            "--add-data",
            help="another dataset whose training episodes join --data's (same sensor; repeatable), e.g. a DAgger "
            "round recorded with `pact train dagger --policy RUN`",
        ),
        "out": typer.Option(..., "--out", help=OUT_HELP),
        # The loop options every training command shares (one definition, one help text).
        "batch_size": typer.Option(32, help="global batch (split evenly over torchrun processes)"),
        "seed": typer.Option(0, help="seeds the model, the batches and dropout/noise"),
        "workers": typer.Option(1, help="DataLoader worker processes"),
        "ckpt_every": typer.Option(200, help="checkpoint every N steps (atomic; --resume continues)"),
        "log_every": typer.Option(10, help="append a metrics.jsonl line every N steps"),
        "resume": typer.Option(False, help="continue from OUT/train_state.pt if it exists"),
        "device": typer.Option(
            "auto", help="auto (the GPU where PyTorch sees one, else the CPU) | cpu | cuda; checkpoints load anywhere"
        ),
        "policy_bins": typer.Option(
            None,
            "--policy-bins",
            help="continuous actions: classify over N steering angles (27 = the expert's) instead of regressing",
        ),
        "mapping_decoder": typer.Option(
            None,
            "--mapping-decoder",
            help="mapping head: deconv (default) | polar (per-direction free distance drawn into the grid)",
        ),
        "mapping_range_weight": typer.Option(
            None, "--mapping-range-weight", help="polar mapping head: weight of its range loss (default 1)"
        ),
        "mapping_polar_bins": typer.Option(
            None, "--mapping-polar-bins", help="polar mapping head: number of directions (default 90, 4 deg)"
        ),
        "sectors": typer.Option(
            None, "--sectors", help="PointNet: max-pool each of S angular sectors of the scan on its own (1 = global)"
        ),
        "tokenizer": typer.Option(
            None,
            "--tokenizer",
            help="lidar state tokenizer: pointnet (the paper's, one scan per token) | scan_pair (a convolution over "
            "s_{t-1} and s_t together, so the token can carry the motion; the server keeps each robot's previous scan)",
        ),
        "tokenizer_init": typer.Option(
            None,
            "--tokenizer-init",
            help="how a new model's state tokenizer starts: pytorch (PyTorch's fan-in default) | he (He normal for "
            "ReLU, zero biases: tokens keep their scale through the stack)",
        ),
        "stream_prefix": typer.Option(
            None,
            "--stream-prefix",
            help="streaming trunk: steps before each training window run (without gradients) into the cache it "
            "attends to, as a served robot's past (default K)",
        ),
        "state_target": typer.Option(
            None,
            "--state-target",
            help="what the state objective predicts of s_{t+1}: token (the paper's: its tokenizer token) | scan "
            "(lidar: its ranges, which shift with the robot's motion, so predicting them needs the speed)",
        ),
        "trunk": typer.Option(
            None,
            "--trunk",
            help="window (the paper's: re-runs the K-step window every step) | streaming (rotary positions, "
            "sliding-window attention, an exact key/value cache: each served step computes only its new tokens)",
        ),
        # What happens after training (joint and finetune).
        "evaluate": typer.Option(False, "--eval", help="evaluate on val+test at the end (into metrics.json)"),
        "eval_data": typer.Option(
            None,
            help="dataset whose val+test splits (and map) --eval uses (default: --data); e.g. clean expert "
            "data when --data was recorded with --dart-noise",
        ),
        "deployments": typer.Option(10, help="closed-loop deployments for --eval"),
        "max_steps": typer.Option(2600, help="closed-loop step cap per deployment for --eval"),
        "publish": typer.Option(None, help="copy config, weights and metrics here at the end"),
    }

    @train_app.command("pretrain")
    def pretrain(
        data: str = common["data"],
        add_data: list[str] = common["add_data"],
        out: Path = common["out"],
        preset_name: str = typer.Option("small", "--preset", help="model preset: small | paper | rgb_small"),
        layers: int = typer.Option(None, "--layers", help="override the number of transformer layers"),
        context: int = typer.Option(None, "--context", help="override K, the window length in steps"),
        beam_stride: int = typer.Option(None, "--beam-stride", help="override the tokenizer's beam subsampling"),
        sectors: int = common["sectors"],
        tokenizer: str = common["tokenizer"],
        tokenizer_init: str = common["tokenizer_init"],
        trunk: str = common["trunk"],
        stream_prefix: int = common["stream_prefix"],
        state_target: str = common["state_target"],
        dropout: float = typer.Option(None, "--dropout", help="override dropout"),
        policy_bins: int = common["policy_bins"],
        mapping_decoder: str = common["mapping_decoder"],
        mapping_range_weight: float = common["mapping_range_weight"],
        mapping_polar_bins: int = common["mapping_polar_bins"],
        objective: str = typer.Option("state+action", help="state+action | state | action"),
        steps: int = typer.Option(2000, help="optimizer steps"),
        batch_size: int = common["batch_size"],
        lr: float = typer.Option(None, help="peak learning rate (default 6e-4)"),
        seed: int = common["seed"],
        workers: int = common["workers"],
        ckpt_every: int = common["ckpt_every"],
        log_every: int = common["log_every"],
        max_episodes: int = typer.Option(None, help="train on the first N training episodes only"),
        resume: bool = common["resume"],
        device: str = common["device"],
        action_noise: float = typer.Option(0.2, help=NOISE_HELP),
    ) -> None:
        """Self-supervised pretraining: predict a_t from X(s_t) and s_{t+1} (its token, or --state-target scan: its
        ranges) from (X(s_t), X(a_t))."""
        _run(*_from_scratch("pretrain", locals()), False, 0, 0, None)

    @train_app.command("finetune")
    def finetune(
        task: str = typer.Option(..., help="policy | odometry | mapping"),
        init: str = typer.Option(..., help="a pretrained run directory, or `scratch` for random weights"),
        freeze: bool = typer.Option(True, "--freeze/--trainable", help="F: only the head trains; T: everything"),
        data: str = common["data"],
        add_data: list[str] = common["add_data"],
        out: Path = common["out"],
        preset_name: str = typer.Option("small", "--preset", help="model preset for --init scratch"),
        layers: int = typer.Option(None, "--layers", help="for --init scratch: number of layers"),
        context: int = typer.Option(None, "--context", help="for --init scratch: K"),
        tokenizer: str = common["tokenizer"],
        tokenizer_init: str = common["tokenizer_init"],
        policy_bins: int = common["policy_bins"],
        mapping_decoder: str = common["mapping_decoder"],
        mapping_range_weight: float = common["mapping_range_weight"],
        mapping_polar_bins: int = common["mapping_polar_bins"],
        steps: int = typer.Option(1000),
        batch_size: int = common["batch_size"],
        lr: float = typer.Option(None, help="peak learning rate (default 6e-5)"),
        seed: int = common["seed"],
        workers: int = common["workers"],
        ckpt_every: int = common["ckpt_every"],
        log_every: int = common["log_every"],
        max_episodes: int = typer.Option(None, help="finetune on the first N training episodes (low-data studies)"),
        resume: bool = common["resume"],
        device: str = common["device"],
        action_noise: float = typer.Option(0.2, help=NOISE_HELP),
        evaluate: bool = common["evaluate"],
        eval_data: str = common["eval_data"],
        deployments: int = common["deployments"],
        max_steps: int = common["max_steps"],
        publish: Path = common["publish"],
    ) -> None:
        """Train one head on a pretrained (or random) representation, frozen (F) or trainable (T)."""
        from model.training import TrainSettings

        scratch = init == "scratch"
        architecture = {
            "--preset": preset_name != "small",
            "--layers": layers,
            "--context": context,
            "--tokenizer": tokenizer,
            "--tokenizer-init": tokenizer_init,
            "--policy-bins": policy_bins,
            "--mapping-decoder": mapping_decoder,
            "--mapping-range-weight": mapping_range_weight,
            "--mapping-polar-bins": mapping_polar_bins,
        }
        ignored = [flag for flag, value in architecture.items() if value not in (None, False)]
        if ignored and not scratch:
            typer.echo(f"error: {', '.join(ignored)} shape a model from scratch; --init {init} keeps its own", err=True)
            raise typer.Exit(code=2)
        s = TrainSettings("finetune", data, str(out), task=task, freeze=freeze, init=None if scratch else init,
                          steps=steps, batch_size=batch_size, lr=lr, seed=seed, workers=workers,
                          ckpt_every=ckpt_every, log_every=log_every, max_episodes=max_episodes,
                          resume=resume, action_noise=action_noise,
                          add_data=tuple(add_data or ()), device=device)  # fmt: skip
        cfg = None
        if scratch:
            cfg = _model_config(preset_name, n_layer=layers, context_steps=context, lidar_tokenizer=tokenizer,
                                tokenizer_init=tokenizer_init,
                                policy_bins=policy_bins,
                                mapping_decoder=mapping_decoder, mapping_range_weight=mapping_range_weight,
                                mapping_polar_bins=mapping_polar_bins)  # fmt: skip
        _run(s, cfg, evaluate, deployments, max_steps, publish, eval_data)

    @train_app.command("joint")
    def joint(
        data: str = common["data"],
        add_data: list[str] = common["add_data"],
        out: Path = common["out"],
        preset_name: str = typer.Option("small", "--preset", help="model preset: small | paper | rgb_small"),
        layers: int = typer.Option(None, "--layers"),
        context: int = typer.Option(None, "--context"),
        beam_stride: int = typer.Option(None, "--beam-stride"),
        sectors: int = common["sectors"],
        tokenizer: str = common["tokenizer"],
        tokenizer_init: str = common["tokenizer_init"],
        trunk: str = common["trunk"],
        stream_prefix: int = common["stream_prefix"],
        state_target: str = common["state_target"],
        dropout: float = typer.Option(None, "--dropout"),
        policy_bins: int = common["policy_bins"],
        mapping_decoder: str = common["mapping_decoder"],
        mapping_range_weight: float = common["mapping_range_weight"],
        mapping_polar_bins: int = common["mapping_polar_bins"],
        objective: str = typer.Option("state+action", help="pretraining terms trained with the heads"),
        steps: int = typer.Option(2000),
        batch_size: int = common["batch_size"],
        lr: float = typer.Option(None, help="peak learning rate (default 6e-4)"),
        seed: int = common["seed"],
        workers: int = common["workers"],
        ckpt_every: int = common["ckpt_every"],
        log_every: int = common["log_every"],
        max_episodes: int = typer.Option(None),
        resume: bool = common["resume"],
        device: str = common["device"],
        action_noise: float = typer.Option(0.2, help=NOISE_HELP),
        evaluate: bool = common["evaluate"],
        eval_data: str = common["eval_data"],
        deployments: int = common["deployments"],
        max_steps: int = common["max_steps"],
        publish: Path = common["publish"],
    ) -> None:
        """Joint multi-head training from scratch: policy, odometry, mapping (+ the pretraining terms)."""
        _run(*_from_scratch("joint", locals()), evaluate, deployments, max_steps, publish, eval_data)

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

    @app.command("compare")
    def compare(
        run_a: str = typer.Argument(
            ..., help="the reference run directory (or model/default); several seeds of one setting: A1,A2,A3"
        ),
        run_b: str = typer.Argument(..., help="the run compared with it (likewise A1,A2,A3 for seeds)"),
        data: str = typer.Option(..., "--data", help=DATA_HELP),
        deployments: int = typer.Option(50, help="closed-loop deployments, the same starts for both (0: skip)"),
        max_steps: int = typer.Option(2600, help="closed-loop step cap per deployment"),
        map_source: str = typer.Option(
            None, "--map", help="closed-loop map: procedural | YAML (default: the dataset's)"
        ),
        json_out: Path = typer.Option(None, "--json", help="also write the comparison here"),
    ) -> None:
        """B against A on the same trajectories and starts: each metric's paired difference, its
        standard error, whether B is worse beyond it, and a 95 % bootstrap interval over
        trajectories and seeds with its verdict on "B beats A" (holds | contradicted | inconclusive)."""
        from model.compare import compare_runs

        sides = [[_load(Path(run))[0] for run in side.split(",")] for side in (run_a, run_b)]
        result = compare_runs(*sides, data, deployments, max_steps, map_source)
        result |= {"a": run_a.split(","), "b": run_b.split(",")}
        text = json.dumps(result, indent=2)
        typer.echo(text)
        if json_out:
            json_out.parent.mkdir(parents=True, exist_ok=True)
            json_out.write_text(text + "\n")

    @app.command("eval")
    def evaluate(
        run: Path = typer.Argument(..., help="run directory (or model/default)"),
        data: str = typer.Option(..., "--data", help=DATA_HELP),
        splits: str = typer.Option("val,test", help="comma-separated held-out splits"),
        trajectory_steps: int = typer.Option(100, help="steps per odometry trajectory"),
        max_trajectories: int = typer.Option(None, help="use only the first N trajectories"),
        deployments: int = typer.Option(10, help="closed-loop deployments (0: skip)"),
        max_steps: int = typer.Option(2600, help="closed-loop step cap per deployment"),
        delay: float = typer.Option(0.0, help="injected inference delay in seconds (closed loop)"),
        map_source: str = typer.Option(
            None, "--map", help="closed-loop map: procedural | YAML (default: the dataset's)"
        ),
        figures: Path = typer.Option(None, help="write model_*.png figures into this directory"),
        save: bool = typer.Option(False, help="store the result under `eval` in RUN/metrics.json"),
    ) -> None:
        """Odometry ATE and RPE beside zero motion, dead reckoning and ICP scan matching; mapping MSE,
        action MAE and closed-loop metres, each beside its baseline; every trajectory's values under
        ``per_trajectory``. Empty splits are skipped and named; a dataset without a map skips the
        closed loop and says why (``--map`` drives on another)."""
        import re

        from model.evaluation import evaluate_run

        model, metrics = _load(run)
        try:
            result = evaluate_run(model, data, tuple(splits.split(",")), trajectory_steps, max_trajectories,
                                  deployments, max_steps, delay, map_source,
                                  figures_dir=str(figures) if figures else None)  # fmt: skip
        except ValueError as err:  # an empty or unreadable dataset, a bad split or delay: the user's to fix
            typer.echo(f"error: {err}", err=True)
            raise typer.Exit(code=2) from None
        for key in ("empty_splits", "closed_loop_skipped", "action_metrics_left_out"):
            if key in result:
                typer.echo(f"note: {key.replace('_', ' ')}: {result[key]}", err=True)
        # every list of numbers on one line: per_trajectory holds one number per trajectory
        typer.echo(re.sub(r"\[\s+([^][{}]*?)\s+\]", lambda m: "[" + " ".join(m[1].split()) + "]",
                          json.dumps(result, indent=2)))  # fmt: skip
        if save:
            _store_eval(run, metrics, result)

    @app.command("probe")
    def probe(
        run: Path = typer.Argument(..., help="run directory (or model/default)"),
        data: str = typer.Option(..., "--data", help=DATA_HELP),
        train_episodes: int = typer.Option(40, help="training episodes the probes are fitted on"),
        splits: str = typer.Option("val,test", help="comma-separated held-out splits they are scored on"),
        seed: int = typer.Option(0, help="seeds the random model compared with RUN"),
        json_out: Path = typer.Option(None, "--json", help="also write the result here"),
    ) -> None:
        """Linear probes of RUN's frozen features and a random model's, at the tokenizer and the
        trunk: how well the pose delta and the input action read out of them (RMSE, 95 % interval)."""
        from model.data import load_episodes
        from model.probe import format_table, probe_models, random_like

        model, _ = _load(run)
        train = load_episodes(data, "train", limit=train_episodes, scan=model.cfg.scan)
        heldout = [ep for split in splits.split(",") for ep in load_episodes(data, split, scan=model.cfg.scan)]
        result = probe_models({"run": model, "random": random_like(model, seed)}, train, heldout)
        typer.echo(format_table(result))
        if json_out:
            json_out.parent.mkdir(parents=True, exist_ok=True)
            json_out.write_text(json.dumps({"run": str(run), "data": data, "probes": result}, indent=2) + "\n")
