"""Two runs evaluated on the same held-out trajectories and the same closed-loop starts, and
compared pair by pair (``pact compare A B --data DIR``).

A paired difference removes what the trajectories and starts share (a hard corridor is hard for
both), so its standard error is the honest yardstick for "is B worse than A": B is *worse beyond
the standard error* on a metric when the mean difference in the bad direction exceeds one SE,
the rule the streaming trunk's adoption uses; the 95 % interval (± 1.96 SE) is reported beside
it. Deployments start from the same seeds (``DEPLOYMENT_SEED`` + i) for both runs.
"""

from __future__ import annotations

import math

import numpy as np

from model.evaluation import DEPLOYMENT_SEED, RollingPolicy, closed_loop, heldout_open_loop, simulator_factory
from model.modeling_pact import PactModel

# Metric -> +1 when higher is better, -1 when lower is.
DIRECTION = {"ate_m": -1, "action_mae_rad": -1, "map_mse": -1, "closed_loop_metres": +1}


def per_item(model: PactModel, data: str, deployments: int, max_steps: int, map_source: str | None) -> dict:
    """Each metric per trajectory (closed loop: per deployment), in a fixed order."""
    _, _, results = heldout_open_loop(model, data, ("val", "test"), 100, None)
    out = {
        "ate_m": [r.ate_m for r in results],
        "action_mae_rad": [float(r.action_abs_err.mean()) for r in results],
    }
    if all(len(r.map_true) for r in results):
        out["map_mse"] = [float(np.mean((r.map_probs - r.map_true) ** 2)) for r in results]
    if deployments:
        make_sim = simulator_factory(data, map_source)
        drives = closed_loop(make_sim, RollingPolicy(model), deployments, max_steps, seed=DEPLOYMENT_SEED)
        out["closed_loop_metres"] = drives["metres"]
    return out


def paired(metric: str, a: list[float], b: list[float]) -> dict:
    """Mean and standard error of b - a over the pairs, and whether b is worse beyond one SE."""
    diff = np.asarray(b, np.float64) - np.asarray(a, np.float64)
    sem = float(diff.std(ddof=1) / math.sqrt(len(diff))) if len(diff) > 1 else math.nan
    worse_by = -DIRECTION[metric] * float(diff.mean())  # > 0: b is worse
    return {
        "pairs": len(diff),
        "a_mean": float(np.mean(a)),
        "b_mean": float(np.mean(b)),
        "diff_mean": float(diff.mean()),
        "diff_sem": sem,
        "diff_95": [float(diff.mean() - 1.96 * sem), float(diff.mean() + 1.96 * sem)],
        "b_worse_beyond_sem": bool(worse_by > sem),
    }


def compare_runs(
    a: PactModel, b: PactModel, data: str, deployments: int = 50, max_steps: int = 2600, map_source: str | None = None
) -> dict:
    """Every metric of ``a`` and ``b`` on ``data``'s val and test trajectories (and the closed
    loop on its map, or ``map_source``), paired."""
    items = [per_item(m, data, deployments, max_steps, map_source) for m in (a, b)]
    return {
        "data": data,
        "map": map_source,
        "metrics": {k: paired(k, items[0][k], items[1][k]) for k in DIRECTION if k in items[0] and k in items[1]},
    }
