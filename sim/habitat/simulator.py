"""HabitatSim: the discrete-action agent with a first-person RGB camera on an occupancy map,
plus its shortest-path expert and PointNav episode metrics (mirrors ``sim.simulator.Simulator``).

An episode starts at a random free pose and a random reachable goal; it ends when the agent
calls stop (success when it is then within GOAL_RADIUS of the goal). SPL (success weighted by
path length, Anderson et al. 2018) compares the distance walked with the planner's shortest path
from the start; collisions and steps are counted.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sim.habitat.agent import AGENT_RADIUS, FORWARD, GOAL_RADIUS, NUM_ACTIONS, STOP, apply_action
from sim.habitat.expert import (
    PLAN_RADIUS,
    REPLAN_DISTANCE_M,
    SIGHT_MARGIN,
    PathFollower,
    plan_path,
    segment_clear,
    taut_length,
    turn_or_forward,
)  # fmt: skip
from sim.habitat.render import DEFAULT_FOV_DEG, DEFAULT_IMAGE_SIZE, Camera, Renderer
from sim.localmap import local_map_at
from sim.maps import OccupancyMap
from sim.simulator import SimError, _fields

__all__ = ["EpisodeMetrics", "HabitatSim", "SimError", "StepResult"]


@dataclass
class StepResult:
    pose: np.ndarray  # float64 [3] after the step
    collided: bool  # a forward step was blocked (the agent did not move)
    reached_goal: bool  # within GOAL_RADIUS of the goal after the step
    done: bool  # the agent called stop: the episode is over
    success: bool  # done and reached_goal
    distance_to_goal: float  # m, straight line


@dataclass
class EpisodeMetrics:
    success: bool
    spl: float
    steps: int
    collisions: int
    path_length: float  # m walked
    shortest_path_length: float  # m, the planner's path from the start
    distance_to_goal: float  # m, straight line, now

    def as_dict(self) -> dict:
        return dict(vars(self))


class HabitatSim:
    """One omnidirectional agent with an RGB camera on ``occ``; poses are (x, y, theta) in the map frame."""

    def __init__(
        self,
        occ: OccupancyMap,
        *,
        image_size: int | tuple[int, int] = DEFAULT_IMAGE_SIZE,
        fov_deg: float = DEFAULT_FOV_DEG,
        seed: int | Sequence[int] = 0,
    ):
        try:
            self.camera = Camera.of(image_size, fov_deg)
        except ValueError as e:
            raise SimError(str(e)) from None
        self.map = occ
        self.rng = np.random.default_rng(seed)
        self._fields = _fields(occ, PLAN_RADIUS)  # clearance, coarse clearance, spawn cells (cached per map)
        if len(self._fields.spawn_cells) == 0:
            raise SimError(f"map {occ.name!r} has no free space where the agent fits")
        self._origin = (occ.origin[0], occ.origin[1])
        self._renderer = Renderer(occ.blocked, self._origin, occ.resolution, self.camera)
        self.pose = np.zeros(3)
        self.goal = np.zeros(2)
        self._follower: PathFollower | None = None
        self._shortest = 0.0
        self._walked = 0.0
        self.steps = 0
        self.collisions = 0
        self.done = False

    # --- episode control --------------------------------------------------------------------
    def _random_point(self, cells: np.ndarray) -> np.ndarray:
        i, j = cells[self.rng.integers(len(cells))]
        return np.array(self.map.cell_centres(i, j))

    def reset(
        self, start=None, goal=None, *, min_distance: float = 3.0, max_distance: float = 10.0, max_tries: int = 50
    ) -> np.ndarray:
        """Start an episode and return the start pose. Random start (random heading) and goal are
        ``min_distance``..``max_distance`` m apart in a straight line and joined by a planned path;
        a given ``start`` is (x, y, theta), a given ``goal`` (x, y)."""
        if not 0 <= min_distance <= max_distance:
            raise SimError(f"need 0 <= min_distance <= max_distance, got {min_distance}, {max_distance}")
        cells = self._fields.spawn_cells
        centres = np.stack(self.map.cell_centres(cells[:, 0], cells[:, 1]), axis=1)
        for _ in range(max_tries):
            g = self._random_point(cells) if goal is None else np.asarray(goal, dtype=np.float64)[:2]
            if start is None:
                d = np.hypot(*(centres - g).T)
                near = cells[(d >= min_distance) & (d <= max_distance)]
                if not len(near):
                    if goal is not None:
                        break
                    continue
                s = np.array([*self._random_point(near), self.rng.uniform(-math.pi, math.pi)])
            else:
                s = np.asarray(start, dtype=np.float64)
                if s.shape != (3,) or not np.isfinite(s).all():
                    raise SimError(f"start must be (x, y, theta) numbers, got {start}")
                if not self._fits(s[0], s[1]):
                    raise SimError(f"start pose {tuple(np.round(s, 3))} collides with the map")
            path = plan_path(self._fields.coarse, self._origin, self.map.resolution, s[:2], g)
            if path is not None:
                break
            if start is not None and goal is not None:
                raise SimError(f"goal {tuple(np.round(g, 3))} is unreachable from start {tuple(np.round(s, 3))}")
        else:
            raise SimError(f"no reachable start/goal pair {min_distance}..{max_distance} m apart in {max_tries} tries")
        if path is None:
            raise SimError(f"no start {min_distance}..{max_distance} m from goal {tuple(np.round(g, 3))} reaches it")
        self.pose, self.goal = s.copy(), g.copy()
        self._follower = PathFollower(path)
        self._shortest = taut_length(path, self._clear)
        self._walked = 0.0
        self.steps = self.collisions = 0
        self.done = False
        return self.pose.copy()

    def _fits(self, x: float, y: float) -> bool:
        res, (ox, oy) = self.map.resolution, self._origin
        i, j = int(math.floor((y - oy) / res)), int(math.floor((x - ox) / res))
        h, w = self.map.shape
        return 0 <= i < h and 0 <= j < w and self._fields.clearance[i, j] >= AGENT_RADIUS

    def _act(self, action: int) -> tuple[np.ndarray, bool]:
        """(pose, collided) that ``action`` would give from the current pose."""
        return apply_action(self.pose, action, self._fields.clearance, self._origin, self.map.resolution)

    def _clear(self, p, q, margin: float = 0.0) -> bool:
        """Whether the agent's disc (plus ``margin``) can move straight from ``p`` to ``q``."""
        return segment_clear(self._fields.clearance, self._origin, self.map.resolution, p, q, AGENT_RADIUS + margin)

    @property
    def distance_to_goal(self) -> float:
        return math.hypot(self.goal[0] - self.pose[0], self.goal[1] - self.pose[1])

    # --- sensing and acting -----------------------------------------------------------------
    def image(self) -> np.ndarray:
        """uint8 [H, W, 3] RGB first-person view at the current pose (the goal pillar included)."""
        return self._renderer.render(self.pose, self.goal)

    def render_layers(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Image, per-pixel label (sim.habitat.render CEILING/FLOOR/WALL/BEACON) and column depths."""
        return self._renderer.render_layers(self.pose, self.goal)

    def local_map(self) -> np.ndarray:
        """uint8 [64, 64] ground-truth local occupancy at the current pose (see sim/localmap.py)."""
        return local_map_at(self.map, self.pose)

    def _check_running(self, what: str) -> None:
        if self._follower is None:
            raise SimError(f"call reset() before {what}")
        if self.done:
            raise SimError(f"the episode is over (the agent called stop); call reset() before {what}")

    def expert_action(self) -> int:
        """The shortest-path expert's action index (sim.habitat.agent.ACTIONS) for the current pose."""
        self._check_running("expert_action()")
        if self.distance_to_goal < GOAL_RADIUS:
            return STOP
        xy = self.pose[:2]
        if self._follower.off_path(xy) > REPLAN_DISTANCE_M:
            path = plan_path(self._fields.coarse, self._origin, self.map.resolution, xy, self.goal)
            if path is not None:
                self._follower = PathFollower(path)
        target = self._follower.target(xy, lambda p, q: self._clear(p, q, SIGHT_MARGIN))
        clearance, res, (x, y) = self._fields.clearance, self.map.resolution, xy
        return turn_or_forward(
            self.pose, target, lambda h: not apply_action((x, y, h), FORWARD, clearance, self._origin, res)[1]
        )

    def step(self, action: int) -> StepResult:
        """Apply one discrete action (index into ACTIONS)."""
        if isinstance(action, bool) or not isinstance(action, (int, np.integer)) or not 0 <= action < NUM_ACTIONS:
            raise SimError(f"action must be an integer index in [0, {NUM_ACTIONS}), got {action!r}")
        self._check_running("step()")
        before = self.pose
        self.pose, collided = self._act(int(action))
        self._walked += math.hypot(self.pose[0] - before[0], self.pose[1] - before[1])
        self.steps += 1
        self.collisions += collided
        self.done = int(action) == STOP
        dist = self.distance_to_goal
        reached = dist < GOAL_RADIUS
        return StepResult(self.pose.copy(), collided, reached, self.done, self.done and reached, dist)

    def metrics(self) -> EpisodeMetrics:
        """PointNav metrics of the episode so far (success needs the stop call)."""
        success = self.done and self.distance_to_goal < GOAL_RADIUS
        spl = self._shortest / max(self._walked, self._shortest) if success and self._shortest > 0 else float(success)
        return EpisodeMetrics(
            success, spl, self.steps, self.collisions, self._walked, self._shortest, self.distance_to_goal
        )  # fmt: skip
