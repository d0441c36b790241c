"""Time one training step (batch 32, every loss, forward + backward + AdamW) for model configs:
the measurement behind the `small` preset. Run: `pact train bench` (prints a table)."""

from __future__ import annotations

import time

import torch

from model.configuration_pact import PactConfig, preset
from model.data import mapped_steps
from model.modeling_pact import PactModel
from model.training import PactLosses

# The candidates timed for the preset table (docs/journal/model.md): the paper's model, the chosen
# `small`, and the knobs that were tried one at a time on the way there.
CANDIDATES: dict[str, PactConfig] = {
    "paper": preset("paper"),
    "small (K=8, stride 4, PointNet 32-64-128)": preset("small"),
    "small with K=16": preset("small", context_steps=16),
    "small with every 2nd beam": preset("small", beam_stride=2),
    "small with PointNet 64-128-256": preset("small", pointnet_point_mlp=(64, 128, 256), pointnet_head_mlp=(256,)),
    "small with 12 layers": preset("small", n_layer=12),
}


def synthetic_batch(cfg: PactConfig, batch_size: int) -> dict[str, torch.Tensor]:
    """A random batch of the shapes training sees (rgb: uint8 frames and one-hot discrete actions)."""
    k = cfg.context_steps
    if cfg.observation == "rgb":
        obs = {"image": torch.randint(0, 256, (batch_size, k, cfg.image_size, cfg.image_size, 3), dtype=torch.uint8)}
        index = torch.randint(0, cfg.num_discrete_actions, (batch_size, k))
        action = torch.nn.functional.one_hot(index, cfg.num_discrete_actions).float()
    else:
        obs = {"ranges": torch.rand(batch_size, k, cfg.scan.num_beams) * cfg.scan.range_max}
        action = (torch.rand(batch_size, k, cfg.action_dim) - 0.5) * 0.6
    return {
        **obs,
        "action": action,
        "delta": torch.rand(batch_size, k, 3) * 0.1,
        "local_map": (torch.rand(batch_size, mapped_steps(k), cfg.map_size, cfg.map_size) < 0.1).to(torch.uint8),
    }


def time_step(cfg: PactConfig, batch_size: int = 32, repeats: int = 5) -> float:
    """Median seconds per training step of ``cfg`` (after one warm-up step)."""
    torch.manual_seed(0)
    model = PactModel(cfg).train()
    losses = PactLosses(model, ("state", "action", "odometry", "mapping"))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    batch = synthetic_batch(cfg, batch_size)
    times = []
    for _ in range(repeats + 1):
        t = time.perf_counter()
        out = losses(batch)
        opt.zero_grad(set_to_none=True)
        out["loss"].backward()
        opt.step()
        times.append(time.perf_counter() - t)
    return sorted(times[1:])[len(times[1:]) // 2]


def run(names: list[str] | None = None, repeats: int = 5) -> list[dict]:
    rows = []
    for name, cfg in CANDIDATES.items():
        if names and name.split()[0] not in names:
            continue
        s = time_step(cfg, repeats=repeats)
        rows.append(
            {
                "config": name,
                "params_M": round(PactModel(cfg).num_parameters() / 1e6, 2),
                "s_per_step": round(s, 3),
                "tokens_per_s": round(32 * 2 * cfg.context_steps / s),
                "steps_in_20_min": int(1200 / s),
            }
        )
        print(" | ".join(f"{k}={v}" for k, v in rows[-1].items()), flush=True)
    return rows
