"""Small generated datasets and a tiny config for the model tests. Data is recorded with the real
simulator, expert and recorder (``sim.record``), so the tests read exactly the on-disk format."""

from __future__ import annotations

from pathlib import Path

from sim.record import RecordConfig, record_dataset
from sim.simulator import load_map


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
