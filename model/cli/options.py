"""The options of `pact train pretrain|finetune|joint`, each declared once.

The three commands share the data, architecture, loop and after-training options; which of
them a command takes, and the few help texts that differ, follow from its mode
(:func:`training_options`). Defaults come from their owners: the loop's from
``model.training.TrainSettings`` (read from its source, :func:`settings_defaults`: importing
it would import torch, and `pact --help` must stay light), the architecture's from the preset
(an option left unset is None and keeps the preset's value).
"""

from __future__ import annotations

import ast
import functools
import inspect
from collections.abc import Callable
from pathlib import Path
from typing import Any

import typer

from model.configuration_pact import EXPERIMENTAL, LIDAR_TOKENIZER_HELP, PAIRED_TOKENIZERS, PactConfig

DATA_HELP = "dataset directory recorded by `pact sim record` (meta.json + episodes/)"
NOISE_HELP = (
    "std (rad) of noise on the trunk's input actions while training (discrete actions: the probability each is "
    "swapped for a random one): stops the policy copying a_{t-1}"
)
OUT_HELP = (
    "run directory: config.json, model.safetensors, metrics.json, metrics.jsonl, validation.jsonl, "
    "training_curves.png, train_state.pt"
)
# Where the CLI's default differs from TrainSettings' (the library's) on purpose.
CLI_WORKERS = 1  # DataLoader workers: one, so a 2-core machine keeps a core for the training step
CLI_ACTION_NOISE = 0.2  # the causal-confusion guard is on unless asked off (model/training.py)
FINETUNE_STEPS = 1000
EVAL_DATA_HELP = (
    "dataset whose val+test splits (and map) --eval uses (default: --data); e.g. clean expert data when --data was "
    "recorded with --dart-noise"
)
# TrainSettings.base_lr with no --lr, by mode (tests/test_cli_defaults.py holds the two equal).
PEAK_LR = {"finetune": "6e-5", "pretrain": "6e-4", "joint": "6e-4"}
# Option name -> the PactConfig field it overrides (shapes a model built from scratch).
CONFIG_FIELD = {
    "layers": "n_layer",
    "context": "context_steps",
    "beam_stride": "beam_stride",
    "sectors": "pointnet_sectors",
    "tokenizer": "lidar_tokenizer",
    "bev_size": "bev_size",
    "bev_extent": "bev_extent_m",
    "resnet_width": "resnet_base_width",
    "tokenizer_init": "tokenizer_init",
    "trunk": "trunk",
    "state_target": "state_target",
    "dropout": "dropout",
    "policy_bins": "policy_bins",
    "action_none_token": "action_none_token",
    "mapping_decoder": "mapping_decoder",
    "mapping_range_weight": "mapping_range_weight",
    "mapping_polar_bins": "mapping_polar_bins",
    "mapping_reads_scan": "mapping_reads_scan",
    "mapping_memory_scans": "mapping_memory_scans",
    "odometry_registers_scans": "odometry_registers_scans",
}
# The TrainSettings fields every training command sets from its options of the same name.
LOOP_FIELDS = ("steps", "batch_size", "lr", "seed", "workers", "ckpt_every", "log_every", "max_episodes", "resume",
               "action_noise", "device")  # fmt: skip


@functools.cache
def settings_defaults() -> dict[str, Any]:
    """TrainSettings' literal field defaults, read from model/training.py without importing it."""
    source = Path(__file__).resolve().parents[1] / "training.py"
    tree = ast.parse(source.read_text(encoding="utf-8"))
    settings = next(node for node in tree.body if isinstance(node, ast.ClassDef) and node.name == "TrainSettings")
    defaults = {}
    for node in settings.body:
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and node.value is not None:
            try:
                defaults[node.target.id] = ast.literal_eval(node.value)
            except ValueError:  # not a literal (e.g. a default_factory): no CLI option takes it from here
                continue
    return defaults


def experimental_note(name: str) -> str | None:
    """Why option ``name`` is experimental (measured, not adopted; :data:`EXPERIMENTAL`), else None."""
    where = EXPERIMENTAL.get(CONFIG_FIELD.get(name, ""))
    return f"experimental, measured and not adopted ({where})" if where else None


def _option(name: str, annotation: type, default: Any, *decls: str, **kwargs: Any) -> inspect.Parameter:
    note = experimental_note(name)
    if note:
        kwargs["help"] = f"{note[0].upper()}{note[1:]}: {kwargs['help']}"
    return inspect.Parameter(
        name, inspect.Parameter.KEYWORD_ONLY, default=typer.Option(default, *decls, **kwargs), annotation=annotation
    )


def _setting(name: str, annotation: type, help: str) -> inspect.Parameter:
    """An option of the TrainSettings field ``name``, with its default."""
    return _option(name, annotation, settings_defaults()[name], help=help)


def training_options(mode: str) -> list[inspect.Parameter]:
    """The options of `pact train MODE`, in their --help order."""
    finetune = mode == "finetune"
    defaults = settings_defaults()
    config = PactConfig()  # the field defaults; no preset overrides the ones named in help texts here
    scratch = "for --init scratch: " if finetune else ""  # finetune's architecture options shape only that
    options = []
    if finetune:
        options += [
            _option("task", str, ..., help="policy | odometry | mapping"),
            _option("init", str, ..., help="a pretrained run directory, or `scratch` for random weights"),
            _option("freeze", bool, True, "--freeze/--trainable", help="F: only the head trains; T: everything"),
        ]
    options += [
        _option("data", str, ..., "--data", help=DATA_HELP),
        _option(
            "add_data",
            list[str],
            None,
            "--add-data",
            help="another dataset whose training episodes join --data's (same sensor; repeatable), e.g. a DAgger "
            "round recorded with `pact train dagger --policy RUN`",
        ),
        _option("out", Path, ..., "--out", help=OUT_HELP),
        _option("preset_name", str, "small", "--preset", help=f"{scratch}model preset: small | paper | rgb_small"),
        _option("layers", int, None, "--layers", help=f"{scratch}override the number of transformer layers"),
        _option("context", int, None, "--context", help=f"{scratch}override K, the window length in steps"),
    ]
    if not finetune:
        options += [
            _option("beam_stride", int, None, "--beam-stride", help="override the tokenizer's beam subsampling"),
            _option(
                "sectors",
                int,
                None,
                "--sectors",
                help="PointNet: max-pool each of S angular sectors of the scan on its own (1 = global)",
            ),
        ]
    options += [
        _option(
            "tokenizer",
            str,
            None,
            "--tokenizer",
            help=f"{scratch}lidar state tokenizer: "
            + " | ".join(f"{name} ({what})" for name, what in LIDAR_TOKENIZER_HELP.items())
            + f". The server keeps each robot's previous scan for {' and '.join(PAIRED_TOKENIZERS)}",
        ),
        _option(
            "bev_size",
            int,
            None,
            "--bev-size",
            help=f"{scratch}bev tokenizers: the image's side in pixels (default {config.bev_size})",
        ),
        _option(
            "bev_extent",
            float,
            None,
            "--bev-extent",
            help=f"{scratch}bev tokenizers: metres the image covers, "
            f"centred on the robot (default {config.bev_extent_m:g})",
        ),
        _option(
            "resnet_width",
            int,
            None,
            "--resnet-width",
            help=f"{scratch}bev and rgb tokenizers: the ResNet-18's "
            "first stage width; the others are 2, 4 and 8 times it (default: the preset's)",
        ),
        _option(
            "tokenizer_init",
            str,
            None,
            "--tokenizer-init",
            help=f"{scratch}how a new model's state tokenizer starts: pytorch (PyTorch's fan-in default) | he (He "
            "normal for ReLU, zero biases: tokens keep their scale through the stack)",
        ),
    ]
    if not finetune:
        options += [
            _option(
                "trunk",
                str,
                None,
                "--trunk",
                help="window (the paper's: re-runs the K-step window every step) | streaming (rotary positions, "
                "sliding-window attention, an exact key/value cache: each served step computes only its new tokens)",
            ),
            _option(
                "stream_prefix",
                int,
                defaults["stream_prefix"],  # None: K
                "--stream-prefix",
                help="streaming trunk: steps before each training window run (without gradients) into the cache it "
                "attends to, as a served robot's past (default K)",
            ),
            _option(
                "state_target",
                str,
                None,
                "--state-target",
                help="what the state objective predicts of s_{t+1}: token (the paper's: its tokenizer token) | scan "
                "(lidar: its ranges, which shift with the robot's motion, so predicting them needs the speed)",
            ),
            _option("dropout", float, None, "--dropout", help="override dropout"),
        ]
    options += [
        _option(
            "policy_bins",
            int,
            None,
            "--policy-bins",
            help=f"{scratch}continuous actions: classify over N steering angles (27 = the expert's) instead of "
            "regressing",
        ),
        _option(
            "action_none_token",
            bool,
            False,
            "--action-none-token",
            help=f"{scratch}continuous actions: a learned token for a step with no command (a robot commanded "
            "otherwise, a log without commands) instead of reading it as the action 0",
        ),
        _option(
            "mapping_decoder",
            str,
            None,
            "--mapping-decoder",
            help=f"{scratch}mapping head: deconv | polar (per-direction free distance drawn into the grid) "
            f"(default {config.mapping_decoder})",
        ),
        _option(
            "mapping_range_weight",
            float,
            None,
            "--mapping-range-weight",
            help=f"{scratch}polar mapping head: weight of its range loss (default {config.mapping_range_weight:g})",
        ),
        _option(
            "mapping_polar_bins",
            int,
            None,
            "--mapping-polar-bins",
            help=f"{scratch}polar mapping head: number of directions (default {config.mapping_polar_bins}, "
            f"{360 / config.mapping_polar_bins:g} deg)",
        ),
        _option(
            "mapping_reads_scan",
            bool,
            False,
            "--mapping-reads-scan",
            help="polar mapping head: also read the newest scan itself (served: the scan rides with the embedding)"
            + ("; with --init RUN and --task mapping, RUN's head gets a fresh range MLP that does" if finetune else ""),
        ),
        _option(
            "mapping_memory_scans",
            int,
            None,
            "--mapping-memory-scans",
            help="mapping head that reads the scan: add the robot's last N scans, placed by its odometry head, to "
            f"the map (not learned: evaluation and serving apply it; 0 off; default {config.mapping_memory_scans}"
            + (", or the --init run's own" if finetune else "")
            + ")",
        ),
        _option(
            "odometry_registers_scans",
            bool,
            False,
            "--odometry-registers-scans",
            help="odometry head: also register scan t onto scan t-1 itself, from its learned estimate "
            "(served: both scans ride with the embedding)"
            + ("; with --init RUN and --task odometry, RUN's head gets the registration" if finetune else ""),
        ),
    ]
    if finetune:
        options += [
            _setting(
                "augment_shift_m",
                float,
                "--task odometry: move each training scan's pose up to this far (m) along x and along y and "
                "re-project its returns, the motion labels moved alike (SE(2) augmentation; 0 off)",
            ),
            _setting("augment_turn_deg", float, "--task odometry: and turn it up to this much (degrees; 0 off)"),
        ]
    if not finetune:
        trained = " trained with the heads" if mode == "joint" else ""
        options.append(_setting("objective", str, f"pretraining terms{trained}: state+action | state | action"))
    options += [
        _option("steps", int, FINETUNE_STEPS if finetune else defaults["steps"], help="optimizer steps"),
        _setting("batch_size", int, "global batch (split evenly over torchrun processes)"),
        _setting("lr", float, f"peak learning rate (default {PEAK_LR[mode]})"),
        _setting("seed", int, "seeds the model, the batches and dropout/noise"),
        _option("workers", int, CLI_WORKERS, help="DataLoader worker processes"),
        _setting("ckpt_every", int, "checkpoint every N steps (atomic; --resume continues)"),
        _setting("log_every", int, "append a metrics.jsonl line every N steps"),
        _setting("max_episodes", int, "train on the first N training episodes only (low-data studies)"),
        _setting("resume", bool, "continue from OUT/train_state.pt if it exists"),
        _setting(
            "device", str, "auto (the GPU where PyTorch sees one, else the CPU) | cpu | cuda; checkpoints load anywhere"
        ),
        _option("action_noise", float, CLI_ACTION_NOISE, help=NOISE_HELP),
    ]
    if mode != "pretrain":  # what happens after training
        options += [
            _option("evaluate", bool, False, "--eval", help="evaluate on val+test at the end (into metrics.json)"),
            _option("eval_data", str, None, help=EVAL_DATA_HELP),
            _option("deployments", int, 10, help="closed-loop deployments for --eval"),
            _option("max_steps", int, 2600, help="closed-loop step cap per deployment for --eval"),
            _option("publish", Path, None, help="copy config, weights and metrics here at the end"),
        ]
    return options


def command(app: typer.Typer, name: str, options: list[inspect.Parameter]) -> Callable:
    """Register ``body(o)`` as `app name`, taking ``options``; ``o`` maps each option's name to its value."""

    def register(body: Callable[[dict[str, Any]], None]) -> Callable[[dict[str, Any]], None]:
        def run(**o: Any) -> None:
            body(o)

        run.__signature__ = inspect.Signature(options)  # what typer reads the options from
        run.__annotations__ = {option.name: option.annotation for option in options}
        run.__doc__, run.__name__, run.__qualname__ = body.__doc__, body.__name__, body.__qualname__
        app.command(name)(run)
        return body

    return register


def option_flag(option: inspect.Parameter) -> str:
    """The first flag of an option (``--preset``)."""
    return option.default.param_decls[0]
