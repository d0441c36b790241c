"""Recording PointNav expert episodes with first-person RGB into a dataset directory (rgb layout
of sim/dataset.py), in parallel worker processes.

Episode i is fully determined by (seed, i), so a dataset is the same whatever the worker count.
Step t holds the image, local map and pose *before* action t, and action t is the expert's;
the last step of a successful episode is the stop action. Images are rendered directly at the
recorded size (``image_size``), which is the size the model is trained and served at.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from sim.dataset import Episode, check_output_dir, write_meta
from sim.habitat.agent import ACTIONS, FORWARD, LEFT, RIGHT, STOP, agent_config
from sim.habitat.expert import LOOKAHEAD_M, PLAN_MARGIN, REPLAN_DISTANCE_M, TURN_TOLERANCE_DEG
from sim.habitat.simulator import HabitatSim, SimError
from sim.localmap import local_map_config
from sim.maps import OccupancyMap
from sim.recording import record_episodes


@dataclass(frozen=True)
class HabitatRecordConfig:
    episodes: int = 200
    seed: int = 0
    workers: int = 1
    max_steps: int = 500  # Habitat PointNav's episode limit
    image_size: int = 64
    fov_deg: float = 90.0
    min_goal_distance: float = 3.0  # m, straight line between start and goal
    max_goal_distance: float = 12.0
    dart_prob: float = 0.0  # probability that a step executes a random move instead of the expert's (DART)

    def __post_init__(self) -> None:
        if self.episodes < 1 or self.workers < 1 or self.max_steps < 1:
            raise ValueError("episodes, workers and max_steps must be >= 1")
        if not 0 <= self.dart_prob < 1:
            raise ValueError(f"dart_prob must be in [0, 1), got {self.dart_prob}")
        if not 0 < self.min_goal_distance <= self.max_goal_distance:
            raise ValueError(f"need 0 < min_goal_distance <= max_goal_distance, got {self.min_goal_distance}, "
                             f"{self.max_goal_distance}")  # fmt: skip


def make_sim(occ: OccupancyMap, cfg: HabitatRecordConfig, index: int) -> HabitatSim:
    return HabitatSim(occ, image_size=cfg.image_size, fov_deg=cfg.fov_deg, seed=[cfg.seed, index])


def rollout(sim: HabitatSim, cfg: HabitatRecordConfig, name: str = "", dart_seed=(0,)) -> Episode:
    """One expert episode from a random start to a random goal, until stop or ``cfg.max_steps``.

    With ``cfg.dart_prob`` > 0 (DART, as ``pact sim record --dart-noise`` for the car), each
    non-stop step executes, with that probability, a random forward/left/right instead of the
    expert's action: ``action`` holds what was executed (so every step's action explains the next
    pose, as the trunk and the odometry head need) and ``expert_action`` the expert's label
    (what the policy learns): the data then show states off the expert's path (facing a wall,
    bumping into one) with the expert's way back. The perturbations have their own RNG
    (``dart_seed``), so they do not change the episode's start and goal."""
    start = sim.reset(min_distance=cfg.min_goal_distance, max_distance=cfg.max_goal_distance)
    rng = np.random.default_rng(dart_seed)
    perturbed = 0
    n, (h, w) = cfg.max_steps, (sim.camera.height, sim.camera.width)
    image = np.empty((n, h, w, 3), np.uint8)
    action = np.empty(n, np.int64)
    label = np.empty(n, np.int64)
    pose = np.empty((n, 3), np.float32)
    local_map = np.empty((n, 64, 64), np.uint8)
    steps = n
    for t in range(n):
        pose[t] = sim.pose
        image[t] = sim.image()
        local_map[t] = sim.local_map()
        label[t] = action[t] = sim.expert_action()
        if label[t] != STOP and cfg.dart_prob > 0 and rng.random() < cfg.dart_prob:
            action[t], perturbed = int(rng.choice([FORWARD, LEFT, RIGHT])), perturbed + 1
        if sim.step(int(action[t])).done:
            steps = t + 1
            break
    m = sim.metrics()
    return Episode(
        image=image[:steps], action=action[:steps], pose=pose[:steps], time=np.arange(steps, dtype=np.float64),
        local_map=local_map[:steps], status="goal" if m.success else "timeout", name=name,
        expert_action=label[:steps] if cfg.dart_prob > 0 else None,
        info={"start": start.tolist(), "goal": sim.goal.tolist(), **m.as_dict(), "perturbed_steps": perturbed},
    )  # fmt: skip


def record_episode(occ: OccupancyMap, cfg: HabitatRecordConfig, index: int, name: str) -> Episode:
    """Episode ``index`` of a recording (what each worker process runs)."""
    return rollout(make_sim(occ, cfg, index), cfg, name, dart_seed=(cfg.seed, index, 1))


def base_meta(occ: OccupancyMap, cfg: HabitatRecordConfig, map_source: str, sim: HabitatSim) -> dict:
    return {
        "complete": False,
        "observation": "rgb",
        "sensor": sim.camera.meta(),
        "agent": agent_config(),
        "local_map": local_map_config(),
        "expert": {
            "kind": "A* shortest path on the grid inflated by the agent radius + margin, lookahead follower",
            "plan_margin_m": PLAN_MARGIN,
            "lookahead_m": LOOKAHEAD_M,
            "turn_tolerance_deg": TURN_TOLERANCE_DEG,
            "replan_distance_m": REPLAN_DISTANCE_M,
        },  # fmt: skip
        "map": {**occ.meta(), "source": map_source, "file": "map.yaml"},
        "record": asdict(cfg),
        "action": {"kind": "discrete", "names": list(ACTIONS)},
        "splits_rule": "index % 20 == 18 -> val, == 19 -> test, else train",
    }


def record_dataset(
    occ: OccupancyMap, out: Path, cfg: HabitatRecordConfig, *, map_source: str, progress: bool = True
) -> dict:
    """Record ``cfg.episodes`` expert episodes on ``occ`` into the new directory ``out``; returns meta."""
    out = Path(out)
    check_output_dir(out)
    probe = make_sim(occ, cfg, 0)  # fails here, before anything is written, on a map with no room
    try:
        probe.reset(min_distance=cfg.min_goal_distance, max_distance=cfg.max_goal_distance)
    except SimError as e:
        raise SimError(f"{e} (try other --min-goal-distance / --max-goal-distance)") from e
    meta, summaries = record_episodes(
        out, occ, cfg, base_meta(occ, cfg, map_source, probe), record_episode, desc="record rgb", progress=progress
    )
    meta["mean_spl"] = float(np.mean([s["spl"] for s in summaries]))
    write_meta(out, meta)
    return meta
