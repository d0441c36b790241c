"""DAgger (Ross, Gordon & Bagnell 2011): drive a trained policy in the simulator and label every
state it visits with the expert's steering.

Behaviour cloning sees only the expert's states (and, with DART, small perturbations of them).
A policy that under-steers drifts into states no recording shows, and nothing there teaches it
the way back. A DAgger round records the policy's own states, each labelled by the expert, and
the next policy trains on the union (``pact train ... --add-data``). With ``beta`` > 0 the
expert's steering is executed instead of the policy's at that share of the steps (the paper's
mixture), which keeps a weak policy driving long enough to reach the states that matter.

The recording is an ordinary dataset (``expert_action`` = the labels, ``action`` = what moved
the car), written by ``sim.record`` with the policy as its driver; ``meta.json`` names the
policy's checkpoint and its hash under ``record``.
"""

from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.dataset import Episode
from sim.maps import OccupancyMap
from sim.record import RecordConfig, make_simulator, record_dataset, rollout

_MODELS: dict[str, object] = {}  # run directory -> loaded model, one per recording worker


@dataclass(frozen=True)
class DaggerConfig(RecordConfig):
    policy: str = ""  # run directory whose policy drives
    beta: float = 0.0  # share of steps that execute the expert's steering instead
    policy_sha256: str = ""  # filled in by record_dagger: which weights drove

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.policy:
            raise ValueError("a DAgger recording needs the run directory of the policy that drives")
        if not 0 <= self.beta < 1:
            raise ValueError(f"beta must be in [0, 1), got {self.beta}")
        if self.dart_noise:
            raise ValueError("a DAgger recording is driven by the policy; DART noise does not apply")


class PolicyDriver:
    """A ``sim.record.Driver``: the policy's steering, or at random steps the expert's."""

    def __init__(self, policy, beta: float, rng: np.random.Generator):
        self.policy, self.beta, self.rng = policy, beta, rng

    def steer(self, scan: np.ndarray, label: float) -> float:
        action = self.policy.act(scan)  # the policy sees every scan, so its window stays whole
        return label if self.rng.random() < self.beta else action

    def applied(self, steering: float) -> None:
        self.policy.applied(steering)


def _policy(run: str):
    """The run's policy as a fresh rolling window (the model is loaded once per process)."""
    import torch

    from model.checkpoint import load_checkpoint
    from model.evaluation import RollingPolicy

    if run not in _MODELS:
        torch.set_num_threads(1)  # one recording worker per core
        _MODELS[run] = load_checkpoint(run)[0]
    return RollingPolicy(_MODELS[run])


def dagger_episode(occ: OccupancyMap, cfg: DaggerConfig, index: int, name: str) -> Episode:
    """Episode ``index`` of a DAgger round (what each worker process runs); the mixture draws
    from its own stream (seed, index, 2), so starts do not depend on ``beta``."""
    driver = PolicyDriver(_policy(cfg.policy), cfg.beta, np.random.default_rng([cfg.seed, index, 2]))
    sim = make_simulator(occ, cfg, index)
    return rollout(sim, cfg.max_steps, cfg.min_goal_distance, name, driver, cfg.waypoint_radius)


def record_dagger(occ: OccupancyMap, out: Path, cfg: DaggerConfig, *, map_source: str, progress: bool = True) -> dict:
    """Record a DAgger round into the new directory ``out``; returns its meta. A policy that cannot
    be loaded raises ValueError (the checkpoint's reason) before anything is written."""
    from model.checkpoint import WEIGHTS_FILE, CheckpointError, load_checkpoint

    try:
        load_checkpoint(cfg.policy)
    except CheckpointError as e:
        raise ValueError(f"policy {cfg.policy}: {e}") from e
    weights = Path(cfg.policy) / WEIGHTS_FILE
    cfg = dataclasses.replace(cfg, policy_sha256=hashlib.sha256(weights.read_bytes()).hexdigest())
    return record_dataset(occ, out, cfg, map_source=map_source, progress=progress, make_episode=dagger_episode)
