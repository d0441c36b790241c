"""Small generated datasets and a tiny config for the model tests. Data is recorded with the real
simulator, expert and recorder (``sim.record``), so the tests read exactly the on-disk format."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from sim.record import RecordConfig, record_dataset
from sim.simulator import load_map

if TYPE_CHECKING:
    from model.training import PactLosses


def record(root: Path, episodes: int = 20, max_steps: int = 60, map_seed: int = 1, seed: int = 0) -> Path:
    """Record ``episodes`` expert episodes on procedural office ``map_seed`` into ``root``.

    The recorder's split rule puts episode 18 in val and 19 in test, so 20 episodes give both.
    """
    cfg = RecordConfig(episodes=episodes, seed=seed, max_steps=max_steps, min_goal_distance=10.0)
    record_dataset(load_map("procedural", seed=map_seed), root, cfg, map_source="procedural", progress=False)
    return root


def tiny_config(**overrides):
    """A model small enough that a training step takes milliseconds (structure of the real one)."""
    from model.configuration_pact import preset

    base = dict(
        n_layer=1, n_head=2, n_embd=32, context_steps=4, pointnet_point_mlp=(8, 16, 32), pointnet_head_mlp=(32,),
        beam_stride=8, dropout=0.0,
    )  # fmt: skip
    return preset("small", **{**base, **overrides})


def fit_one_batch(losses: PactLosses, batch: dict, steps: int) -> tuple[dict[str, float], dict[str, float]]:
    """Every loss term before and after ``steps`` AdamW steps on one batch."""
    import torch  # lazily, as tiny_config: the sim tests import this module too

    opt = torch.optim.AdamW(losses.parameters(), lr=3e-3)
    with torch.no_grad():
        first = {k: float(v) for k, v in losses(batch).items()}
    for _ in range(steps):
        out = losses(batch)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
    with torch.no_grad():
        last = {k: float(v) for k, v in losses(batch).items()}
    return first, last
