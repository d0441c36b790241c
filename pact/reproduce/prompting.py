"""Prompting (the paper's generative property): closed-loop runs that all start from the same
pose, whose first 15 actions are a prompt, straight or turning, that the car really drives;
then the default pretrained policy drives on, its window still holding the prompt. The state
distributions of the two prompt kinds are what the paper's heatmaps show.

Runs differ only in their prompt: straight = N(0, 0.02) rad per step; turning = a constant
steer of 0.15-0.35 rad, left and right alternating. Poses are stored in the start pose's frame
(x forward, y left), so the heatmap needs no map.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pact.reproduce.common import Context, Unit, load
from pact.reproduce.pretraining import default_pretrain_id
from pact.reproduce.scale import Scale

UNIT = "prompting"
PROMPT_STEPS = 15
KINDS = ("straight", "turning")


def prompt(kind: str, i: int, rng: np.random.Generator) -> np.ndarray:
    if kind == "straight":
        return rng.normal(0.0, 0.02, PROMPT_STEPS)
    sign = 1.0 if i % 2 == 0 else -1.0
    return np.full(PROMPT_STEPS, sign * rng.uniform(0.15, 0.35))


def to_start_frame(poses: np.ndarray, start: np.ndarray) -> np.ndarray:
    c, s = np.cos(start[2]), np.sin(start[2])
    d = poses[:, :2] - start[:2]
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)


def drive_prompted(sim, policy, start: np.ndarray, goal: np.ndarray, actions: np.ndarray, steps: int):
    """Drive ``actions`` then the policy for ``steps`` more; -> (xy in start frame, policy actions, crashed)."""
    sim.reset(start=start, goal=goal)
    policy.reset()
    poses, generated = [sim.pose.copy()], []
    for t in range(len(actions) + steps):
        a = policy.act(sim.scan())
        if t < len(actions):
            a = float(actions[t])
        else:
            generated.append(a)
        policy.applied(a)
        result = sim.step(a)
        poses.append(np.asarray(result.pose, dtype=np.float64))
        if result.crashed:
            return to_start_frame(np.array(poses), start), generated, True
    return to_start_frame(np.array(poses), start), generated, False


def run(ctx: Context) -> dict[str, Any]:
    from model.evaluation import RollingPolicy, simulator_factory

    s = ctx.scale
    policy = RollingPolicy(load(ctx.result(default_pretrain_id(s))["run"]))
    make_sim = simulator_factory(str(ctx.data), None)
    sim = make_sim(ctx.seed + 20_000)
    start = sim.reset(min_distance=10.0)
    goal = sim.goal.copy()
    rng = np.random.default_rng(ctx.seed)
    out: dict[str, Any] = {"start_pose": start.tolist(), "prompt_steps": PROMPT_STEPS, "steps_after": s.prompt_steps}
    for kind in KINDS:
        runs = []
        for i in range(s.prompt_runs):
            p = prompt(kind, i, rng)
            xy, generated, crashed = drive_prompted(sim, policy, start, goal, p, s.prompt_steps)
            runs.append({"prompt": np.round(p, 4).tolist(), "xy": np.round(xy, 3).tolist(),
                         "generated": np.round(generated, 4).tolist(), "crashed": crashed})  # fmt: skip
        gen = [abs(a) for r in runs for a in r["generated"][:PROMPT_STEPS]]
        out[kind] = {
            "runs": runs,
            "mean_abs_steer_next15_rad": float(np.mean(gen)) if gen else None,
            "crash_rate": float(np.mean([r["crashed"] for r in runs])),
            "mean_abs_lateral_m": float(np.mean([abs(y) for r in runs for _, y in r["xy"]])),
        }
    return out


def units(scale: Scale) -> list[Unit]:
    return [Unit(UNIT, "prompting", run)]
