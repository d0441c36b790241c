"""Evaluation of rgb/discrete (Habitat stand-in) models: the open-loop metrics of
``model.evaluation`` plus closed-loop PointNav in ``sim.habitat.HabitatSim``.

Closed loop: each deployment is a fresh random start and goal (the distances the dataset was
recorded with) on the dataset's map; the policy sees the first-person frame, reads its logits
at the newest state and takes the argmax; the episode ends when it calls stop or after
``max_steps`` (Habitat: 500). Success = stop within GOAL_RADIUS (0.5 m) of the goal; SPL =
success x shortest path / max(walked, shortest path). Every policy drives the same start/goal
pairs. Baselines, both given an *oracle* stop (stop is called for them as soon as they are within
0.5 m, which the model must decide from the image itself): uniformly random forward/left/right,
and always forward. The expert (A* follower) is the upper bound.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from model.evaluation import DEPLOYMENT_SEED, RollingPolicy, heldout_open_loop
from model.modeling_pact import PactModel

RGB_MAX_STEPS = 500  # Habitat PointNav's episode step limit


class RollingDiscretePolicy(RollingPolicy):
    """RollingPolicy for frames and discrete actions: act() returns the argmax action index and
    applied() takes the index of the action taken."""

    def act(self, image: np.ndarray) -> int:
        return int(self._policy_output(image).argmax())


class RandomPolicy:
    """Baseline: forward, left or right uniformly at random (seeded per deployment)."""

    def __init__(self, seed: int = 0):
        self.seed, self.rng = seed, np.random.default_rng(seed)

    def reset(self) -> None:
        self.seed += 1
        self.rng = np.random.default_rng(self.seed)

    def act(self, image: np.ndarray) -> int:
        from sim.habitat.agent import FORWARD, LEFT, RIGHT

        return int(self.rng.choice([FORWARD, LEFT, RIGHT]))

    def applied(self, action: int) -> None: ...


class ConstantPolicy:
    """Baseline: always the same action (forward)."""

    def __init__(self, action: int):
        self.action = action

    def reset(self) -> None: ...

    def act(self, image: np.ndarray) -> int:
        return self.action

    def applied(self, action: int) -> None: ...


class ExpertPolicy:
    """Upper bound: the simulator's own shortest-path expert."""

    def __init__(self, sim):
        self.sim = sim

    def reset(self) -> None: ...

    def act(self, image: np.ndarray) -> int:
        return self.sim.expert_action()

    def applied(self, action: int) -> None: ...


def navigate(sim, policy, max_steps: int, *, oracle_stop: bool = False) -> dict:
    """One PointNav episode from the sim's current start; -> its metrics plus ``reached`` (came
    within the goal radius at some step, whether or not it stopped there)."""
    from sim.habitat.agent import GOAL_RADIUS, STOP

    policy.reset()
    reached = sim.distance_to_goal < GOAL_RADIUS
    for _ in range(max_steps):
        action = policy.act(sim.image())
        if oracle_stop and sim.distance_to_goal < GOAL_RADIUS:
            action = STOP
        policy.applied(action)
        result = sim.step(action)
        reached |= result.reached_goal
        if result.done:
            break
    return {**sim.metrics().as_dict(), "reached": bool(reached)}


def summarize_runs(runs: list[dict], max_steps: int) -> dict:
    return {
        "deployments": len(runs),
        "success_rate": float(np.mean([r["success"] for r in runs])),
        "spl": float(np.mean([r["spl"] for r in runs])),
        "reached_rate": float(np.mean([r["reached"] for r in runs])),
        "steps_mean": float(np.mean([r["steps"] for r in runs])),
        "collisions_mean": float(np.mean([r["collisions"] for r in runs])),
        "max_steps": max_steps,
    }


def closed_loop_pointnav(
    make_sim: Callable[[int], object], model: PactModel | None, deployments: int, max_steps: int, seed: int,
    distances: tuple[float, float],
) -> dict:  # fmt: skip
    """Success, SPL, reached rate of the model and of the baselines and the expert, on the same
    ``deployments`` start/goal pairs (``make_sim(seed + i)``, reset within ``distances`` m)."""
    from sim.habitat.agent import FORWARD

    random, forward = RandomPolicy(seed), ConstantPolicy(FORWARD)
    agents: dict[str, tuple[Callable, bool]] = {  # name -> (policy for a sim, oracle stop)
        "closed_loop_random": (lambda sim: random, True),
        "closed_loop_forward": (lambda sim: forward, True),
        "closed_loop_expert": (ExpertPolicy, False),
    }
    if model is not None:
        rolling = RollingDiscretePolicy(model)
        agents = {"closed_loop": (lambda sim: rolling, False), **agents}
    out = {}
    for name, (policy_for, oracle_stop) in agents.items():
        runs = []
        for i in range(deployments):
            sim = make_sim(seed + i)
            sim.reset(min_distance=distances[0], max_distance=distances[1])
            runs.append(navigate(sim, policy_for(sim), max_steps, oracle_stop=oracle_stop))
        out[name] = {**summarize_runs(runs, max_steps), "oracle_stop": oracle_stop}
    return out


def evaluate_rgb_run(
    model: PactModel,
    data: str,
    splits: tuple[str, ...] = ("val", "test"),
    trajectory_steps: int = 100,
    max_trajectories: int | None = None,
    deployments: int = 10,
    max_steps: int = RGB_MAX_STEPS,
    delay_s: float = 0.0,
    map_source: str | None = None,
    seed: int = DEPLOYMENT_SEED,
    figures_dir: str | None = None,
) -> dict:
    """Open-loop ATE / map MSE / action error rate on held-out trajectories and closed-loop
    PointNav, each beside its baseline (see the module docstring); ``max_steps`` is capped at 500."""
    from model.data import dataset_observation
    from sim.habitat.simulator import HabitatSim
    from sim.simulator import load_map

    if delay_s:
        raise ValueError("injected delays are not supported for rgb/discrete models")
    kind, sensor, _ = dataset_observation(data)
    if kind != "rgb" or sensor["height"] != model.cfg.image_size:
        raise ValueError(f"{data} is not an rgb dataset of {model.cfg.image_size}x{model.cfg.image_size} images")
    metrics, _, results = heldout_open_loop(model, data, splits, trajectory_steps, max_trajectories)
    metrics["action_error_rate"] = metrics.pop("action_mae_rad")
    metrics["action_error_rate_always_forward"] = metrics.pop("action_mae_straight_rad")
    if deployments:
        from model.data import open_sim_dataset

        record = open_sim_dataset(data).meta["record"]
        occ = load_map(map_source or str(Path(data) / "map.yaml"), seed=0)
        size, fov = model.cfg.image_size, float(sensor.get("fov_deg", 90.0))
        make_sim = lambda s: HabitatSim(occ, image_size=size, fov_deg=fov, seed=s)  # noqa: E731
        distances = (record["min_goal_distance"], record["max_goal_distance"])
        metrics.update(
            closed_loop_pointnav(make_sim, model, deployments, min(max_steps, RGB_MAX_STEPS), seed, distances)
        )
    if figures_dir:
        from model import figures

        figures.open_loop(results, Path(figures_dir))
    return metrics
