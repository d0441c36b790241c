"""Two runs (or two settings, each trained with several seeds) evaluated on the same held-out
trajectories and the same closed-loop starts, and compared pair by pair (``pact compare A B
--data DIR``; ``A1,A2,A3`` for seeds).

A paired difference removes what the trajectories and starts share (a hard corridor is hard for
both), so its standard error is the honest yardstick for "is B worse than A": B is *worse beyond
the standard error* on a metric when the mean difference in the bad direction exceeds one SE,
the rule the streaming trunk's adoption uses; the 95 % interval (± 1.96 SE) is reported beside
it. Beside it, a bootstrap interval over items and seeds (``model.stats``) and its verdict on
"B beats A", the rule the reproduction's claims use. Deployments start from the same seeds
(``DEPLOYMENT_SEED`` + i) for both runs.
"""

from __future__ import annotations

import math

import numpy as np

from model.evaluation import (
    DEPLOYMENT_SEED,
    RollingPolicy,
    closed_loop,
    heldout_open_loop,
    per_trajectory,
    simulator_factory,
)
from model.modeling_pact import PactModel
from model.stats import paired_bootstrap

# Metric -> +1 when higher is better, -1 when lower is.
DIRECTION = {"ate_m": -1, "action_mae_rad": -1, "map_mse": -1, "closed_loop_metres": +1}


def per_item(model: PactModel, data: str, deployments: int, max_steps: int, map_source: str | None) -> dict:
    """Each metric per trajectory (closed loop: per deployment), in a fixed order."""
    _, _, results = heldout_open_loop(model, data, ("val", "test"), 100, None)
    out = per_trajectory(results)
    if deployments:
        make_sim = simulator_factory(data, map_source)
        drives = closed_loop(make_sim, RollingPolicy(model), deployments, max_steps, seed=DEPLOYMENT_SEED)
        out["closed_loop_metres"] = drives["metres"]
    return out


def paired(metric: str, a, b) -> dict:
    """Mean and standard error of b - a over the items, and whether b is worse beyond one SE.

    ``a``/``b``: per-item values, or [seeds, items] for several seeds of one setting; the SE is
    then over the seed-averaged items, and ``diff_95_bootstrap`` (``model.stats``) also resamples
    the seeds. ``b_better`` is the interval's verdict on "b beats a": holds | contradicted | inconclusive.
    """
    a2, b2 = np.atleast_2d(np.asarray(a, np.float64)), np.atleast_2d(np.asarray(b, np.float64))
    diff = b2.mean(axis=0) - a2.mean(axis=0)
    sem = float(diff.std(ddof=1) / math.sqrt(len(diff))) if len(diff) > 1 else math.nan
    worse_by = -DIRECTION[metric] * float(diff.mean())  # > 0: b is worse
    out = {
        "pairs": len(diff),
        "seeds": [len(a2), len(b2)],
        "a_mean": float(a2.mean()),
        "b_mean": float(b2.mean()),
        "diff_mean": float(diff.mean()),
        "diff_sem": sem,
        "diff_95": [float(diff.mean() - 1.96 * sem), float(diff.mean() + 1.96 * sem)],
        "b_worse_beyond_sem": bool(worse_by > sem),
    }
    if len(diff) > 1:
        interval = paired_bootstrap(a2, b2)
        out |= {
            "diff_95_bootstrap": [interval.low, interval.high],
            "b_better": interval.verdict("higher" if DIRECTION[metric] > 0 else "lower"),
        }
    return out


def compare_runs(
    a: PactModel | list[PactModel],
    b: PactModel | list[PactModel],
    data: str,
    deployments: int = 50,
    max_steps: int = 2600,
    map_source: str | None = None,
) -> dict:
    """Every metric of ``a`` and ``b`` on ``data``'s val and test trajectories (and the closed
    loop on its map, or ``map_source``), paired. Either side may be several models: one setting
    trained with several seeds."""
    sides = [x if isinstance(x, list) else [x] for x in (a, b)]
    items = [[per_item(m, data, deployments, max_steps, map_source) for m in side] for side in sides]
    shared = [k for k in DIRECTION if all(k in it for side in items for it in side)]
    return {
        "data": data,
        "map": map_source,
        "metrics": {k: paired(k, *([it[k] for it in side] for side in items)) for k in shared},
    }
