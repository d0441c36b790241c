"""H2: joint multi-head training from scratch (policy + localization + mapping + the
pretraining terms, one network) against the frozen PACT representation with lightweight heads,
at the three data sizes (the paper's Table III).

The frozen-PACT side is H1's PACT F runs: with the backbone frozen the heads do not interact,
so training them one at a time is training them together.
"""

from __future__ import annotations

from typing import Any

from pact.reproduce import h1
from pact.reproduce.common import Context, Unit, load, open_loop, run_summary, train_run
from pact.reproduce.pretraining import DATA_UNIT
from pact.reproduce.scale import Scale


def unit_id(episodes: int) -> str:
    return f"h2.joint.n{episodes}"


def _joint_unit(scale: Scale, episodes: int) -> Unit:
    uid, cfg = unit_id(episodes), scale.model_config()

    def run(ctx: Context) -> dict[str, Any]:
        ctx.result(DATA_UNIT)
        path = train_run(ctx, uid, cfg=cfg, curve=False, mode="joint", steps=ctx.scale.joint_steps,
                         max_episodes=episodes, action_noise=ctx.scale.action_noise)  # fmt: skip
        metrics = open_loop(load(path), ctx.heldout())
        frozen = {t: ctx.result(h1.unit_id(t, "pact-F", episodes))["value"] for t in h1.TASKS}
        return {
            "episodes": episodes,
            "steps": ctx.scale.joint_steps,
            "eval": metrics,
            "joint": {"ate_m": metrics["ate_m"], "map_mse": metrics["map_mse"]},
            "pact-F": {"ate_m": frozen["localization"], "map_mse": frozen["mapping"]},
            **run_summary(path),
        }

    return Unit(uid, "h2", run, ((cfg, "full", scale.batch_size, scale.joint_steps),))


def units(scale: Scale) -> list[Unit]:
    return [_joint_unit(scale, n) for n in scale.data_sizes]
