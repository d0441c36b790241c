"""Pretraining, finetuning and joint training of PACT, single-process or DDP under torchrun.

Losses (each O(1) at initialisation so they can be summed unweighted):

- ``action``: policy head on X(s_t) -> a_t. Continuous: MSE in units of ``action_scale``, or
  with ``policy_bins`` cross-entropy on the nearest steering bin's index; discrete:
  cross-entropy on the one-hot's index.
- ``state``: state head on (X(s_t), X(a_t)) -> the tokenizer's token of s_{t+1}, MSE in token
  space. The target can collapse (a constant tokenizer makes the prediction trivial), so two
  guards: the target is ``layer_norm(token.detach())`` -- a stop-gradient, so the tokenizer is
  never pulled towards whatever the predictor finds easy, normalised per token so shrinking
  every token cannot drive the loss to zero -- and a variance floor (VICReg's hinge),
  ``mean_d relu(VAR_FLOOR - std_batch(layer_norm(token))_d)``, which a constant tokenizer pays in
  full. The variance of the raw tokens across the batch is logged as ``token_var``; a value
  falling towards zero is the sign of collapse. With ``state_target: scan`` the head predicts
  s_{t+1}'s ranges at the tokenizer's beams instead (over range_max, MSE over the beams with a
  return): a fixed target, so nothing can collapse and no guard is needed, and one that moves
  with the robot's motion, which a pooled token barely does. ``state_copy`` logs what predicting
  the next scan as the current one would score: a head below it has learned some motion.
- ``odometry``: MSE of the pose delta (dx, dy, dtheta) in units of ``odometry_scale``.
- ``mapping``: binary cross-entropy of the 64x64 occupancy logits of the newest half of the
  window's states, over the cells whose label is known (free or occupied, ``sim.localmap``): a
  cell no scan can see has no target (evaluation reports the paper's MSE of the probabilities
  at the newest state, on the same cells).
  Skipped for data without map labels (``"map_labels": false``, a robot log imported with no map):
  zeros there would teach the head that the world is empty.
- ``mapping_range`` (polar mapping head on LiDAR only): the logistic NLL of each angle bin's
  nearest return in those states' scans under the head's predicted range, times
  ``mapping_range_weight`` (the BCE alone barely moves the ranges; docs/model.md).

Causal-confusion guard: the expert steers smoothly, so a policy that sees a_{t-1} can score well
by copying it and never learn to read the scan (measured: with the history zeroed, such a
policy is no better than driving straight, and it crashes as soon as it drives itself). With
``action_noise`` > 0 the trunk's *input* actions get Gaussian noise of that std (rad) during
training, so copying stops paying; the targets stay clean. Noise goes on every other window of
the batch only: the policy loss reads the noisy windows, the state and odometry losses the
clean ones (they need the true actions: odometry from a steering angle is most of the signal).
A streaming trunk's cached prefix (the steps before a window) gets the same noise in the same
windows: a clean cached past would let the policy copy its last actions from there.

A run directory holds ``config.json`` + ``model.safetensors`` + ``metrics.json`` (what
``load_checkpoint`` reads), ``train_state.pt`` (model, optimizer, step: what ``--resume``
reads), ``metrics.jsonl`` (one line per logged step) and, where the data has a "val" split,
``validation.jsonl``: the same loss terms on a fixed set of validation windows at every
checkpoint (no action noise, dropout off), the curve that says when pretraining has plateaued;
``training_curves.png`` draws both.
Batches are a function of
``(seed, step)`` and the RNG is re-seeded from ``(seed, step, rank)`` every step, so a run killed
and resumed from its last checkpoint ends with the same weights as one that never stopped.

``device``: ``auto`` trains a single-process run on the GPU when PyTorch sees one, else on the
CPU; checkpoints are always saved as CPU tensors, so a run trained on a GPU loads anywhere.
Multi-process runs (torchrun) train on CPUs over gloo.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from model.augmentation import Se2Jitter, jitter_window
from model.checkpoint import METRICS_FILE, atomic_write_bytes, load_checkpoint, save_checkpoint, save_torch_state
from model.configuration_pact import ConfigError, PactConfig, ScanConfig
from model.data import (
    OBSERVATION_KEYS,
    StepBatchSampler,
    WindowDataset,
    commands_not_the_models,
    dataset_observation,
    dataset_sensor,
    episode_reading,
    load_episodes,
    open_sim_dataset,
)
from model.modeling_pact import PactModel, PolarMappingHead
from sim.dataset import DatasetError
from sim.labels import LABEL_OCCUPIED, LABEL_UNKNOWN

MODES = ("pretrain", "finetune", "joint")
DEVICES = ("auto", "cpu", "cuda")
OBJECTIVES = {"state+action": ("state", "action"), "state": ("state",), "action": ("action",)}
TASK_LOSS = {"policy": "action", "odometry": "odometry", "mapping": "mapping"}
TRAIN_STATE_FILE = "train_state.pt"
VAR_FLOOR = 0.5  # per-dimension std (across the batch) below which normalised tokens are penalised
METRICS_LOG_FILE = "metrics.jsonl"
VALIDATION_LOG_FILE = "validation.jsonl"
CURVES_FILE = "training_curves.png"
VALIDATION_WINDOWS = 1024  # validation windows scored at each checkpoint, evenly spread over the val split


@dataclass(frozen=True)
class TrainSettings:
    """One training run; stored in the run's metrics so a result says how it was made."""

    mode: str  # pretrain | finetune | joint
    data: str
    out: str
    add_data: tuple[str, ...] = ()  # more training episodes on the same sensor (e.g. DAgger rounds)
    objective: str = "state+action"  # pretraining terms (pretrain, and joint's extra terms)
    task: str | None = None  # finetune: policy | odometry | mapping
    freeze: bool = False  # finetune: F (only the head trains) vs T (everything trains)
    init: str | None = None  # finetune: a run directory, or None for scratch
    # finetune --task mapping from a run whose mapping head does not read the scan: give it one that
    # does (the polar head's range MLP starts fresh, everything else is the run's; build_model)
    mapping_reads_scan: bool = False
    # finetune --task odometry likewise: give the run's odometry head the scan registration (its MLP
    # becomes the prior and stays; the prior's precision starts fresh)
    odometry_registers_scans: bool = False
    # finetune of an --init run: its map's memory of earlier scans (not learned: evaluation and
    # serving add it, model/scan_memory.py); None keeps the run's
    mapping_memory_scans: int | None = None
    # finetune --task odometry: move every training scan's pose by up to this much (uniform in x, y
    # and heading) and re-project it, its deltas moved alike (model/augmentation.py); 0 is off
    augment_shift_m: float = 0.0
    augment_turn_deg: float = 0.0
    steps: int = 2000
    batch_size: int = 32
    lr: float | None = None  # None: 6e-4 for pretrain/joint, 6e-5 for finetune (the paper's)
    warmup_frac: float = 0.05
    min_lr_frac: float = 0.1
    wd_transformer: float = 0.1
    wd_other: float = 1e-4
    grad_clip: float = 1.0
    seed: int = 0
    workers: int = 2
    log_every: int = 10
    ckpt_every: int = 200
    max_episodes: int | None = None
    action_noise: float = 0.0  # std (rad) of noise on the trunk's input actions (see module docstring)
    stream_prefix: int | None = None  # streaming trunk: steps cached before each window (None: K)
    resume: bool = False
    device: str = "auto"  # auto | cpu | cuda (see module docstring)

    def validate(self) -> TrainSettings:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {tuple(OBJECTIVES)}, got {self.objective!r}")
        if self.mode == "finetune" and self.task not in TASK_LOSS:
            raise ValueError(f"finetune needs --task in {tuple(TASK_LOSS)}, got {self.task!r}")
        if self.mapping_reads_scan and not (self.mode == "finetune" and self.task == "mapping" and self.init):
            raise ValueError("--mapping-reads-scan on an --init run is a finetune of --task mapping")
        if self.odometry_registers_scans and not (self.mode == "finetune" and self.task == "odometry" and self.init):
            raise ValueError("--odometry-registers-scans on an --init run is a finetune of --task odometry")
        if self.augment_shift_m < 0 or self.augment_turn_deg < 0:
            raise ValueError("--augment-shift-m and --augment-turn-deg are sizes: >= 0")
        if self.jitter.active and not (self.mode == "finetune" and self.task == "odometry"):
            raise ValueError("--augment-shift-m/--augment-turn-deg move the scans under the odometry loss alone: "
                             "they need finetune --task odometry")  # fmt: skip
        if self.steps < 1 or self.batch_size < 1:
            raise ValueError("steps and batch_size must be >= 1")
        if self.stream_prefix is not None and self.stream_prefix < 0:
            raise ValueError(f"stream_prefix must be >= 0 steps, got {self.stream_prefix}")
        if self.device not in DEVICES:
            raise ValueError(f"device must be one of {DEVICES}, got {self.device!r}")
        return self

    @property
    def jitter(self) -> Se2Jitter:
        return Se2Jitter(self.augment_shift_m, math.radians(self.augment_turn_deg))

    @property
    def base_lr(self) -> float:
        return self.lr if self.lr is not None else (6e-5 if self.mode == "finetune" else 6e-4)

    def loss_terms(self) -> tuple[str, ...]:
        if self.mode == "pretrain":
            return OBJECTIVES[self.objective]
        if self.mode == "finetune":
            return (TASK_LOSS[self.task],)
        return (*OBJECTIVES[self.objective], "odometry", "mapping")


# ----------------------------------------------------------------------------------------------
# Losses.


def token_target(tokens: torch.Tensor) -> torch.Tensor:
    """The state head's target: stop-gradient, then per-token normalisation (the collapse guard)."""
    t = tokens.detach()
    return F.layer_norm(t, t.shape[-1:])


def variance_floor(tokens: torch.Tensor) -> torch.Tensor:
    """Hinge on the across-batch std of each normalised token dimension: 0 for spread-out tokens,
    up to VAR_FLOOR for a tokenizer that maps every observation to the same token.

    A batch statistic, so under DDP the tokens of every rank are gathered first (with autograd):
    the loss and its gradient are then those of the whole global batch, as in one process.
    """
    z = F.layer_norm(tokens, tokens.shape[-1:]).flatten(0, -2)
    if dist.is_initialized() and dist.get_world_size() > 1:
        from torch.distributed.nn.functional import all_gather

        z = torch.cat(all_gather(z))
    return F.relu(VAR_FLOOR - z.std(dim=0)).mean()


def mapping_loss(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Binary cross-entropy of occupancy ``logits`` [N, S, S] against uint8 ``labels``
    (``sim.localmap``), unknown cells contributing nothing, averaged over every cell: a divisor
    that does not depend on how many cells of a batch are known keeps data-parallel ranks (each
    averaging its own batch, then DDP averaging them) equal to one process."""
    known = labels != LABEL_UNKNOWN
    target = (labels == LABEL_OCCUPIED).to(logits.dtype)
    bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    return (bce * known).sum() / known.numel()


def corrupt_actions(actions: torch.Tensor, noise: float, cfg: PactConfig) -> torch.Tensor:
    """The causal-confusion guard's input actions: continuous ones plus Gaussian noise of std
    ``noise`` (rad); discrete (one-hot) ones each replaced, with probability ``noise``, by a
    uniformly random action -- an expert's runs of 'forward' are as easy to copy as smooth steering."""
    if cfg.action == "continuous":
        return actions + noise * torch.randn_like(actions)
    swap = torch.rand(actions.shape[:-1], device=actions.device) < noise
    random = F.one_hot(torch.randint_like(swap, cfg.num_discrete_actions, dtype=torch.long), cfg.num_discrete_actions)
    return torch.where(swap.unsqueeze(-1), random.to(actions.dtype), actions)


class PactLosses(nn.Module):
    """Wraps a PactModel so one ``forward(batch)`` returns every loss term (DDP wraps this)."""

    def __init__(
        self, model: PactModel, terms: tuple[str, ...], frozen_backbone: bool = False, action_noise: float = 0.0
    ):
        super().__init__()
        self.model, self.terms, self.frozen_backbone = model, terms, frozen_backbone
        self.action_noise = action_noise

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        model, cfg = self.model, self.model.cfg
        actions, actions_in = batch["action"], batch["action"]
        policy_rows = dynamics_rows = slice(None)
        prefix_actions = batch.get("prefix_action")
        if self.training and self.action_noise > 0 and len(actions) >= 2:
            noisy = torch.arange(len(actions), device=actions.device) % 2 == 0
            actions_in = self._corrupt(actions, noisy)
            if prefix_actions is not None:  # the cached past too, or the policy copies its clean actions from there
                prefix_actions = self._corrupt(prefix_actions, noisy)
            policy_rows, dynamics_rows = noisy, ~noisy
        # Windows of a robot commanded otherwise (sim.dataset.foreign_commands) have no policy target.
        if "commanded" in batch:
            policy_rows = batch["commanded"] if isinstance(policy_rows, slice) else policy_rows & batch["commanded"]
        observations = batch[OBSERVATION_KEYS[cfg.observation]]
        scans = observations[..., 1, :] if cfg.pairs_scans else observations  # lidar: each step's own scan
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.frozen_backbone):
            tokens = model.tokenize(observations)
            xs, xa = model.split(model.trunk(tokens, actions_in, *streamed_prefix(model, batch, prefix_actions)))
        out: dict[str, torch.Tensor] = {}
        if "action" in self.terms and (isinstance(policy_rows, slice) or bool(policy_rows.any())):
            labels = batch.get("action_target", actions)  # rgb DART data: the expert's, not the executed action
            head, x, target = model.heads["policy"], xs[policy_rows], labels[policy_rows]
            if cfg.action == "continuous" and not cfg.policy_bins:
                out["action"] = F.mse_loss(head(x) / cfg.action_scale, target / cfg.action_scale)
            else:  # classes: the discrete action, or the nearest steering bin
                classes = target.argmax(-1) if cfg.action == "discrete" else head.bin_index(target)
                out["action"] = F.cross_entropy(head.logits(x).flatten(0, 1), classes.flatten())
        xs_d, xa_d = xs[dynamics_rows], xa[dynamics_rows]
        if "state" in self.terms:
            pred = model.state_head(xs_d[:, :-1], xa_d[:, :-1])
            if cfg.state_target == "scan":
                # The next scan as the tokenizer reads it; a beam with no return has no target.
                target, valid = model.state_tokenizer.returns(scans[dynamics_rows])
                target, valid, now = target[:, 1:], valid[:, 1:], target[:, :-1]
                count = valid.sum().clamp(min=1)
                out["state"] = ((pred - target).square() * valid).sum() / count
                # The reference a state head must beat: the next scan predicted as this one (logged only).
                out["state_copy"] = ((now - target).square() * valid).sum() / count
            else:
                out["state"] = F.mse_loss(pred, token_target(tokens[dynamics_rows][:, 1:])) + variance_floor(tokens)
        if "odometry" in self.terms:
            head = model.heads["odometry"]
            target = batch["delta"][dynamics_rows][:, 1:] / head.scale
            prior = head.prior(xs_d[:, :-1], xa_d[:, :-1], xs_d[:, 1:])
            out["odometry"] = F.mse_loss(prior / head.scale, target)
            if head.reads_scan:
                # The MLP fits the motion (above); the registered pose trains only the prior's precision,
                # under a Huber loss: on a log where a match fails by metres, a squared error of that
                # would swamp every other gradient through the norm clip.
                moved = scans[dynamics_rows]
                registered = head.registration(
                    moved[:, :-1].flatten(0, 1),
                    moved[:, 1:].flatten(0, 1),
                    prior.detach().flatten(0, 1),
                    head.log_precision.exp(),
                )
                out["odometry_registered"] = F.smooth_l1_loss(registered.view_as(prior) / head.scale, target)
                out["odometry"] = out["odometry"] + out["odometry_registered"]
        if "mapping" in self.terms and "local_map" in batch:
            labels = batch["local_map"]  # uint8 [B, M, 64, 64]
            head, x = model.heads["mapping"], xs[:, -labels.shape[1] :].flatten(0, 1)
            newest = scans[:, -labels.shape[1] :].flatten(0, 1) if cfg.observation == "lidar" else None
            out["mapping"] = mapping_loss(head(x, newest) if head.reads_scan else head(x), labels.flatten(0, 1))
            if isinstance(head, PolarMappingHead) and newest is not None:  # its ranges also fit the scan
                out["mapping_range"] = head.range_loss(x, newest)
        present = [out[k] for k in self.terms if k in out]
        # A batch may hold none of ``terms`` (a policy loss over windows without commands): a zero that backward takes.
        out["loss"] = sum(present) if present else sum(p.sum() * 0.0 for p in self.parameters() if p.requires_grad)
        if "mapping_range" in out:
            out["loss"] = out["loss"] + cfg.mapping_range_weight * out["mapping_range"]
        out["token_var"] = tokens.detach().var(dim=(0, 1)).mean()
        return out

    def _corrupt(self, actions: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """``actions`` [B, T, A] with ``rows`` [B] corrupted (``corrupt_actions``)."""
        noisy = corrupt_actions(actions, self.action_noise, self.model.cfg)
        return torch.where(rows.view(-1, 1, 1), noisy, actions)


@torch.no_grad()
def streamed_prefix(model: PactModel, batch: dict[str, torch.Tensor], actions: torch.Tensor | None) -> tuple:
    """A streaming trunk's cache after the steps before each window (``prefix_*``, from
    WindowDataset; ``actions``: their actions as the trunk takes them), computed without
    gradients: Transformer-XL's stopped gradient at the segment boundary, so the window sees a
    past as a served robot's does. () otherwise."""
    if "prefix_valid" not in batch:
        return ()
    observations = batch[f"prefix_{OBSERVATION_KEYS[model.cfg.observation]}"]
    tokens = model.tokenize(observations)
    return (model.trunk.encode(tokens, actions, valid=batch["prefix_valid"])[1],)


def validation_windows(settings: TrainSettings, cfg: PactConfig) -> WindowDataset | None:
    """The "val" split's windows the checkpoints are scored on; None for data without one."""
    try:
        episodes = load_episodes(settings.data, "val", **episode_reading(cfg))
        return WindowDataset(
            episodes, cfg.context_steps, prefix_steps=stream_prefix_steps(cfg, settings), scan_pairs=cfg.pairs_scans
        )
    except ValueError:  # no val episodes, or none as long as a window
        return None


@torch.no_grad()
def validation_losses(losses: PactLosses, data: WindowDataset, batch_size: int) -> dict[str, float]:
    """Mean loss terms over ``VALIDATION_WINDOWS`` windows of ``data`` (the same ones every time),
    in eval mode. Every DDP rank scores all of them: the variance floor gathers across ranks."""
    index = np.unique(np.linspace(0, len(data) - 1, min(len(data), VALIDATION_WINDOWS)).astype(int))
    device = next(losses.parameters()).device
    was_training = [m.training for m in losses.modules()]
    losses.eval()
    sums: dict[str, float] = {}
    counts: dict[str, int] = {}  # windows per term: a chunk without commands has no policy term
    for chunk in np.array_split(index, max(1, math.ceil(len(index) / batch_size))):
        batch = to_device(torch.utils.data.default_collate([data[int(i)] for i in chunk]), device)
        for k, v in losses(batch).items():
            sums[k] = sums.get(k, 0.0) + float(v) * len(chunk)
            counts[k] = counts.get(k, 0) + len(chunk)
    for m, mode in zip(losses.modules(), was_training, strict=True):
        m.training = mode
    return {k: float(f"{v / counts[k]:.5g}") for k, v in sums.items()}


# ----------------------------------------------------------------------------------------------
# What trains, with which weight decay, at which learning rate.


def stream_prefix_steps(cfg: PactConfig, settings: TrainSettings) -> int:
    """Steps before each training window a streaming trunk caches first: ``stream_prefix``, by
    default K, one window's worth (the previous segment, as in Transformer-XL). The cache is
    then what a served robot's would be in the first layer; in all L layers only from a prefix
    of L x (W - 1) tokens on, (L x (W - 1) + 1) // 2 steps (23 for `small`'s 3 layers, W = 16),
    as block i's keys depend on i x (W - 1) tokens before them. 0 for the window trunk."""
    if cfg.trunk != "streaming":
        return 0
    return cfg.context_steps if settings.stream_prefix is None else settings.stream_prefix


def trainable_modules(model: PactModel, settings: TrainSettings) -> list[nn.Module]:
    """The parts of the model a run updates; everything else keeps requires_grad False."""
    backbone = [model.state_tokenizer, model.trunk]
    terms = settings.loss_terms()
    heads = [model.heads[task] for task, term in TASK_LOSS.items() if term in terms]
    state = [model.state_head] if "state" in terms else []
    if settings.mode == "finetune" and settings.freeze:
        return heads
    return backbone + state + heads


def set_trainable(model: PactModel, modules: list[nn.Module]) -> None:
    model.requires_grad_(False)
    for m in modules:
        m.requires_grad_(True)


def param_groups(model: PactModel, wd_transformer: float, wd_other: float) -> list[dict[str, Any]]:
    """The paper's weight-decay split: ``wd_transformer`` on the transformer blocks' weights,
    ``wd_other`` on every other weight, none on biases, norms and embeddings."""
    block_params = {id(p) for p in model.trunk.blocks.parameters()}
    no_decay_types = (nn.LayerNorm, nn.BatchNorm2d, nn.Embedding)
    groups: dict[str, list[nn.Parameter]] = {"transformer": [], "other": [], "no_decay": []}
    for module in model.modules():
        for name, p in module.named_parameters(recurse=False):
            if not p.requires_grad:
                continue
            if name == "bias" or isinstance(module, no_decay_types):
                groups["no_decay"].append(p)
            elif id(p) in block_params:
                groups["transformer"].append(p)
            else:
                groups["other"].append(p)
    decay = {"transformer": wd_transformer, "other": wd_other, "no_decay": 0.0}
    return [{"params": ps, "weight_decay": decay[k], "name": k} for k, ps in groups.items() if ps]


def lr_at(step: int, settings: TrainSettings) -> float:
    """Linear warm-up over the first ``warmup_frac`` of the steps, then cosine decay to ``min_lr_frac``."""
    base, warm = settings.base_lr, max(1, int(settings.warmup_frac * settings.steps))
    if step < warm:
        return base * (step + 1) / warm
    progress = (step - warm) / max(1, settings.steps - warm)
    low = settings.min_lr_frac * base
    return low + 0.5 * (base - low) * (1 + math.cos(math.pi * min(1.0, progress)))


# ----------------------------------------------------------------------------------------------
# Building the model for a run.


def scan_from_sensor(sensor: dict) -> ScanConfig:
    keys = ("num_beams", "angle_min", "angle_increment", "range_min", "range_max")
    return ScanConfig(**{k: (int(sensor[k]) if k == "num_beams" else float(sensor[k])) for k in keys})


def check_rgb_dataset(cfg: PactConfig, data: str) -> None:
    """An rgb/discrete model trains only on an rgb dataset of its image size and action count."""
    kind, sensor, actions = dataset_observation(data)
    if kind != cfg.observation:
        raise ValueError(f"the model takes {cfg.observation} observations but {data} is a {kind} dataset")
    if (sensor["height"], sensor["width"]) != (cfg.image_size, cfg.image_size):
        raise ValueError(
            f"{data} holds {sensor['height']}x{sensor['width']} images, the model takes {cfg.image_size}x"
            f"{cfg.image_size} (record with --image-size {cfg.image_size} or set image_size)"
        )
    if cfg.action != "discrete" or len(actions) != cfg.num_discrete_actions:
        raise ValueError(f"{data} has {len(actions)} discrete actions; the model needs action='discrete' with as many")


def build_model(settings: TrainSettings, cfg: PactConfig | None) -> PactModel:
    """The starting model: a finetune's ``init`` run, or ``cfg`` with the dataset's LiDAR geometry
    (rgb: checked against the dataset's camera and actions instead)."""
    if dataset_observation(settings.data)[0] == "rgb":
        if settings.init:
            model, _ = load_checkpoint(settings.init)
            check_rgb_dataset(model.cfg, settings.data)
            return model.train()
        if cfg is None:
            raise ValueError("a run from scratch needs a model config")
        check_rgb_dataset(cfg, settings.data)
        return PactModel(cfg)
    scan = scan_from_sensor(dataset_sensor(settings.data))
    actions = dataset_observation(settings.data)[2] or ["steering"]  # the robot's command (sim/robots.py)
    if settings.init:  # its beam layout stays: the data is resampled onto it (model.data.load_episodes)
        model, _ = load_checkpoint(settings.init)
        if settings.mapping_reads_scan and not model.cfg.mapping_reads_scan:
            model = with_scan_reading_mapping_head(model)
        if settings.odometry_registers_scans and not model.cfg.odometry_registers_scans:
            model = with_changed_config(model, "heads.odometry.log_precision", odometry_registers_scans=True)
        if settings.mapping_memory_scans is not None:
            model.cfg = model.cfg.replace(mapping_memory_scans=settings.mapping_memory_scans)
        if "action" in settings.loss_terms() and (why := commands_not_the_models(settings.data, model.cfg)):
            raise DatasetError(
                f"{settings.init}'s policy cannot learn from {settings.data}: {why}. Train this robot's policy from "
                "scratch, or finetune odometry or mapping from it"
            )
        return model.train()
    if cfg is None:
        raise ValueError("a run from scratch needs a model config")
    return PactModel(cfg.replace(scan=scan, **({"action_dim": len(actions)} if cfg.action == "continuous" else {})))


def with_scan_reading_mapping_head(model: PactModel) -> PactModel:
    """``model`` with a polar mapping head that reads the newest scan: every weight is the
    model's but the head's range MLP, whose input grows by the scan's bins and which starts fresh,
    and the logits of the scan's own cells, which start at their init."""
    if model.cfg.mapping_decoder != "polar":
        raise ConfigError(f"--mapping-reads-scan needs a polar mapping head; this run's is {model.cfg.mapping_decoder}")
    return with_changed_config(model, ("heads.mapping.ranges.", "heads.mapping.cell_"), mapping_reads_scan=True)


def with_changed_config(model: PactModel, fresh: str | tuple[str, ...], **changes: Any) -> PactModel:
    """``model`` rebuilt with its config's ``changes``, every weight kept but those whose names
    start with ``fresh`` (a prefix or several: new or reshaped by the change), which start from their init."""
    new = PactModel(model.cfg.replace(**changes))
    kept = {k: v for k, v in model.state_dict().items() if not k.startswith(fresh)}
    missing, unexpected = new.load_state_dict(kept, strict=False)
    assert not unexpected and all(k.startswith(fresh) for k in missing), (missing, unexpected)
    return new.train()


def trained_sensors(settings: TrainSettings, lineage: dict | None) -> list[dict]:
    """Every sensor and scan rate the model has learned from: its ``init`` run's (``lineage``,
    :func:`init_lineage`) and this run's datasets'. The checkpoint's metrics and the exported
    bundle's manifest carry the list, so a user sees what a model knows before serving it a new
    scanner. ``backbone`` says whether the backbone learned from it too: not from the datasets of
    a frozen finetune, which trained one head (the served ``untrained_rate`` warning is about the
    backbone's rates)."""
    seen = list((lineage or {}).get("data", {}).get("sensors", []))
    backbone = not (settings.mode == "finetune" and settings.freeze)
    for data in (settings.data, *settings.add_data):
        meta = open_sim_dataset(data).meta
        seen.append({"sensor": dict(meta["sensor"]), "scan_rate_hz": meta.get("scan_rate_hz"), "data": str(data),
                     "backbone": backbone})  # fmt: skip
    unique: dict[str, dict] = {}  # one entry per sensor and rate: the first that names it
    for s in seen:
        unique.setdefault(json.dumps([s["sensor"], s.get("scan_rate_hz")], sort_keys=True), s)
    return list(unique.values())


# ----------------------------------------------------------------------------------------------
# The loop.


def training_device(requested: str, world: int) -> torch.device:
    """The device a run trains on: ``auto`` is the GPU for a single-process run where PyTorch sees
    one, else the CPU; ``cuda`` where none is seen, or under torchrun, is refused with the reason."""
    if requested == "auto":
        requested = "cuda" if world == 1 and torch.cuda.is_available() else "cpu"
    if requested == "cuda" and not torch.cuda.is_available():
        raise ValueError("device cuda: this PyTorch sees no CUDA GPU (torch.cuda.is_available() is False)")
    if requested == "cuda" and world > 1:
        raise ValueError("device cuda trains one process; runs under torchrun train on CPUs (gloo)")
    return torch.device(requested)


def to_device(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def step_seed(seed: int, step: int, rank: int) -> int:
    """The RNG seed of one step on one rank (dropout masks), so resuming needs no saved RNG state."""
    return (seed * 1_000_003 + step) * 1009 + rank


def _dist_info() -> tuple[int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("gloo")
    return (dist.get_rank(), world) if world > 1 else (0, 1)


def _append_jsonl(path: Path, record: dict[str, Any]) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


def _truncate_jsonl(path: Path, after_step: int) -> None:
    """Drop log lines written after the checkpoint a resumed run restarts from."""
    if path.is_file():
        lines = [ln for ln in path.read_text().splitlines() if ln and json.loads(ln)["step"] <= after_step]
        atomic_write_bytes(path, "".join(ln + "\n" for ln in lines).encode())


def draw_curves(run: Path) -> None:
    """RUN/training_curves.png, redrawn at each checkpoint so a long run shows where it is."""
    from model import figures  # matplotlib: only once there is something to draw

    figures.training_curves(run, run / CURVES_FILE)


def init_lineage(init: str | None) -> dict | None:
    """What a finetune started from: the ``init`` run's own training record (settings, data, last
    logged step and its init's, recursively; not its evaluation, which the finetune changes), so a
    finetuned run's metrics.json still says how its backbone was made."""
    if not init:
        return None
    path = Path(init) / METRICS_FILE
    metrics = json.loads(path.read_text()) if path.is_file() else {}
    return {"run": str(init), **{k: metrics[k] for k in ("settings", "data", "train", "init_run") if k in metrics}}


def _save(
    out: Path, model: PactModel, optimizer: torch.optim.Optimizer, step: int, record: dict, settings, data: dict,
    lineage: dict | None, validation: dict | None,
) -> None:  # fmt: skip
    save_torch_state(
        out / TRAIN_STATE_FILE,
        {"step": step, "model": model.state_dict(), "optimizer": optimizer.state_dict(), "config": model.cfg.to_dict()},
    )
    metrics = {"train": {"step": step, **record}, "settings": asdict(settings), "data": data}
    metrics |= {"validation": {"step": step, **validation}} if validation else {}
    save_checkpoint(out, model, metrics | ({"init_run": lineage} if lineage else {}))


def train(
    settings: TrainSettings,
    cfg: PactConfig | None = None,
    on_checkpoint: Callable[[int, PactModel], None] | None = None,
) -> Path:
    """Run ``settings`` (with ``cfg`` for runs from scratch); returns the run directory.

    ``on_checkpoint(step, model)`` runs on rank 0 after each checkpoint is saved (convergence
    curves evaluate there), with the model on the CPU whatever it trains on; it must leave the
    model's train/eval modes as it found them.
    """
    settings.validate()
    rank, world = _dist_info()
    device = training_device(settings.device, world)
    out = Path(settings.out)
    torch.manual_seed(settings.seed)
    model = build_model(settings, cfg).to(device)
    jitter = settings.jitter
    if jitter.active and model.cfg.observation != "lidar":
        raise ConfigError(f"--augment-shift-m/--augment-turn-deg move LiDAR scans, not {model.cfg.observation}")
    lineage = init_lineage(settings.init)
    modules = trainable_modules(model, settings)
    set_trainable(model, modules)
    optimizer = torch.optim.AdamW(
        param_groups(model, settings.wd_transformer, settings.wd_other), lr=settings.base_lr, betas=(0.9, 0.95)
    )
    start = 0
    state_path = out / TRAIN_STATE_FILE
    if settings.resume and state_path.is_file():
        state = torch.load(state_path, weights_only=False, map_location=device)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        start = state["step"]
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        for log in (METRICS_LOG_FILE, VALIDATION_LOG_FILE):
            if start:
                _truncate_jsonl(out / log, start)
            else:
                (out / log).unlink(missing_ok=True)

    reading = episode_reading(model.cfg)
    episodes = load_episodes(settings.data, "train", settings.max_episodes, **reading)
    for extra in settings.add_data:  # any LiDAR: resampled onto the model's beams; cameras must match
        if dataset_observation(extra)[0] != dataset_observation(settings.data)[0] or (
            model.cfg.observation != "lidar"
            and dataset_observation(extra)[:2] != dataset_observation(settings.data)[:2]
        ):
            raise ValueError(f"--add-data {extra} was recorded with another sensor than {settings.data}")
        episodes += load_episodes(extra, "train", **reading)
    if rank == 0:
        for data in (settings.data, *settings.add_data):
            if "action" in settings.loss_terms() and (why := commands_not_the_models(data, model.cfg)):
                print(f"{data}: {why}; it trains everything but the policy", file=sys.stderr)
    data = WindowDataset(
        episodes,
        model.cfg.context_steps,
        prefix_steps=stream_prefix_steps(model.cfg, settings),
        scan_pairs=model.cfg.pairs_scans,
    )
    if data.local_map is None and settings.loss_terms() == ("mapping",):
        raise ValueError(f"{settings.data} has no map labels (imported without --map): nothing to finetune mapping on")
    maps = data.local_map is not None
    val_data = validation_windows(settings, model.cfg)
    data_summary = {"train_episodes": len(episodes), "train_windows": len(data), "map_labels": maps}
    data_summary["sensors"] = trained_sensors(settings, lineage)
    data_summary |= {"val_windows": min(len(val_data), VALIDATION_WINDOWS)} if val_data else {}
    sampler = StepBatchSampler(len(data), settings.batch_size, settings.steps, settings.seed, start, rank, world)
    loader = torch.utils.data.DataLoader(
        data,
        batch_sampler=sampler,
        num_workers=settings.workers,
        generator=torch.Generator().manual_seed(settings.seed),
        prefetch_factor=4 if settings.workers else None,
        pin_memory=device.type == "cuda",
    )
    frozen = settings.mode == "finetune" and settings.freeze
    losses = PactLosses(model, settings.loss_terms(), frozen_backbone=frozen, action_noise=settings.action_noise)
    step_fn = torch.nn.parallel.DistributedDataParallel(losses) if world > 1 else losses
    params = [p for g in optimizer.param_groups for p in g["params"]]
    tokens_per_step = settings.batch_size * 2 * model.cfg.context_steps

    model.train()
    if frozen:  # a frozen representation also keeps dropout and batch-norm statistics fixed
        model.state_tokenizer.eval()
        model.trunk.eval()
    bar = tqdm(total=settings.steps, initial=start, disable=rank != 0, desc=f"{settings.mode}", unit="step")
    record: dict[str, Any] = {}
    t_last, steps_since = time.perf_counter(), 0
    for step, batch in enumerate(loader, start=start):
        torch.manual_seed(step_seed(settings.seed, step, rank))
        lr = lr_at(step, settings)
        for g in optimizer.param_groups:
            g["lr"] = lr
        batch = to_device(batch, device)
        if jitter.active:
            batch = jitter_window(batch, jitter, model.cfg.scan.layout(), model.cfg.pairs_scans)
        parts = step_fn(batch)
        optimizer.zero_grad(set_to_none=True)
        parts["loss"].backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(params, settings.grad_clip)
        optimizer.step()
        steps_since += 1
        done = step + 1
        if done % settings.log_every == 0 or done == settings.steps:
            now = time.perf_counter()
            tok_s = tokens_per_step * steps_since / (now - t_last)
            t_last, steps_since = now, 0
            record = {k: float(f"{float(v.detach()):.5g}") for k, v in parts.items()}
            record.update(lr=lr, grad_norm=round(float(grad_norm), 4), tokens_per_s=round(tok_s, 1), device=device.type)
            if rank == 0:
                _append_jsonl(out / METRICS_LOG_FILE, {"step": done, **record})
                bar.set_postfix(loss=f"{record['loss']:.4f}", tok_s=f"{tok_s:.0f}")
        bar.update(1)
        if done % settings.ckpt_every == 0 or done == settings.steps:
            val = validation_losses(losses, val_data, settings.batch_size) if val_data else None
            if rank == 0:
                if val:
                    _append_jsonl(out / VALIDATION_LOG_FILE, {"step": done, **val})
                    bar.write(f"step {done}: validation loss {val['loss']:.5g}")
                _save(out, model, optimizer, done, record, settings, data_summary, lineage, val)
                draw_curves(out)
                if on_checkpoint is not None:
                    on_checkpoint(done, model.cpu())
                    model.to(device)
    bar.close()
    if world > 1:
        dist.barrier()
    return out
