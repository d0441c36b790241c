"""Closed-loop simulator facade: one robot with a LiDAR on a map, plus its expert.

The robot is the MuSHR-style car here (one steering command); ``sim.diffdrive.DiffDriveSimulator``
is the same facade for a differential-drive robot ((v, ω) commands). Both take and give
commands as arrays through ``expert_command``, ``drive`` and ``applied_action``, which is all the
recorder uses; the car's ``expert_action`` and ``step`` take and give its steering as a number.

The LiDAR is a preset scanner (``sim/scanners.py``): the simulated MuSHR one by default, or a real
scanner, whose beams ``scan()`` raycasts and whose range errors it applies, so the expert and the
recorder drive and record any of them unchanged.

Used by the recorder, by model evaluation and by the simulated robot client. Per-map fields
(clearance, spawn cells) and per-goal cost-to-go are cached, so building many simulators on
one map, or resetting to a goal seen before, is cheap.
"""

from __future__ import annotations

import math
import os
import weakref
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage

from sim.car import CarParams, bicycle_step, footprint_clearance
from sim.expert import ExpertParams, choose_candidate, trajectory_library
from sim.fields import CTG_STRIDE, clearance_field, coarse_clearance, cost_to_go
from sim.lidar import add_noise, cast_scan
from sim.localmap import local_map_at
from sim.maps import OccupancyMap, load_map_yaml
from sim.scan_errors import apply_errors
from sim.scanners import SCANNERS, Scanner
from sim.sensor import SCAN_RATE_HZ, BeamLayout

SPAWN_CLEARANCE = 0.5  # m of clearance a random start or goal needs
HARD_MARGIN = 0.05  # m added to the footprint circle radius for cells the planner may cross
COLLISION_SUBSTEPS = 4  # footprint checks per step (every ~5 cm at 2.5 m/s, 13 Hz)
CTG_CACHE_SIZE = 8


class SimError(ValueError):
    """A simulator request that cannot be met (no free space, unreachable goal, bad pose)."""


@dataclass
class StepResult:
    pose: np.ndarray  # float64 [3] after the step
    crashed: bool
    reached_goal: bool


@dataclass
class _MapFields:
    clearance: np.ndarray
    coarse: np.ndarray  # clearance on the cost-to-go's coarser blocks
    spawn_cells: np.ndarray  # int64 [M, 2] (i, j): clearance >= SPAWN_CLEARANCE, in the largest drivable region
    ctg: OrderedDict = field(default_factory=OrderedDict)  # goal cell -> cost-to-go, LRU


# map -> {drivable clearance threshold (depends on the car) -> fields}
_FIELDS: weakref.WeakKeyDictionary[OccupancyMap, dict[float, _MapFields]] = weakref.WeakKeyDictionary()


def _fields(occ: OccupancyMap, hard: float) -> _MapFields:
    """Clearance and spawn cells of ``occ`` for a car needing ``hard`` m, computed once per map object."""
    per_car = _FIELDS.setdefault(occ, {})
    if hard not in per_car:
        clearance = clearance_field(occ.blocked, occ.resolution)
        coarse = coarse_clearance(clearance)
        # Random starts and goals come from the largest 8-connected drivable region of the
        # cost-to-go's grid, so every pair is connected (closed rooms and pockets are left out).
        labels, count = ndimage.label(coarse >= hard, structure=np.ones((3, 3)))
        spawn = np.zeros(clearance.shape, dtype=bool)
        if count:
            largest = 1 + int(np.argmax(np.bincount(labels.ravel())[1:]))
            region = np.repeat(np.repeat(labels == largest, CTG_STRIDE, 0), CTG_STRIDE, 1)
            spawn = region[: clearance.shape[0], : clearance.shape[1]] & (clearance >= SPAWN_CLEARANCE)
        per_car[hard] = _MapFields(clearance, coarse, np.argwhere(spawn))
    return per_car[hard]


def load_map(source: str | os.PathLike, seed: int = 0) -> OccupancyMap:
    """A map_server YAML path, or ``"procedural"`` for a generated office floor plan (seeded)."""
    if str(source) == "procedural":
        from sim.office import generate_office

        return generate_office(seed)
    return load_map_yaml(Path(source))


class Simulator:
    """The car, its LiDAR and the expert on one map; poses are (x, y, theta) in the map frame.

    ``action_dim`` and ``action_meta()`` say what a command is (the car: its steering, rad).

    ``car`` (CarParams, its own speed) replaces the default MuSHR car driving at ``speed``;
    ``scanner`` (a preset, ``sim.scanners.SCANNERS``) replaces the simulated MuSHR LiDAR. ``dt``
    is the caller's: one step per scan is ``1 / scanner.rate_hz`` (the recorder's choice).
    """

    def __init__(
        self,
        occupancy_map: OccupancyMap,
        *,
        speed: float = 2.5,
        dt: float = 1 / SCAN_RATE_HZ,
        range_noise_std: float = 0.0,
        dropout: float = 0.0,
        seed: int | Sequence[int] = 0,
        car: CarParams | None = None,
        expert: ExpertParams | None = None,
        scanner: Scanner | None = None,
    ):
        if not (dt > 0 and math.isfinite(dt)):
            raise SimError(f"dt must be a positive number of seconds, got {dt}")
        if range_noise_std < 0 or not 0 <= dropout <= 1:
            raise SimError(f"need range_noise_std >= 0 and 0 <= dropout <= 1, got {range_noise_std}, {dropout}")
        self.map = occupancy_map
        self.car = CarParams(speed=speed) if car is None else car
        self.expert_params = expert or ExpertParams()
        self.dt = dt
        self.range_noise_std = range_noise_std
        self.dropout = dropout
        self.rng = np.random.default_rng(seed)
        self.scanner = SCANNERS["sim"] if scanner is None else scanner
        self.layout = self.scanner.layout()
        self._hard = self.car.circle_radius + HARD_MARGIN
        self._fields = _fields(occupancy_map, self._hard)
        if len(self._fields.spawn_cells) == 0:
            raise SimError(
                f"map {occupancy_map.name!r} has no free space where the car fits "
                f"(no cell with {SPAWN_CLEARANCE} m clearance from obstacles and unknown space)"
            )
        self._cos_a, self._sin_a = np.cos(self.layout.angles()), np.sin(self.layout.angles())
        self._offsets = self.car.circle_offsets
        self._radius = self.car.circle_radius
        self._steers, self._first, self._second = self._library()
        self._weights = self.expert_params.weights()
        self._ranges = np.empty(self.layout.num_beams, dtype=np.float32)
        self.pose = np.zeros(3)
        self.goal = np.zeros(2)
        self.steering = 0.0  # the steering applied by the last step
        self._ctg: np.ndarray | None = None

    action_dim = 1

    def _library(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The expert's candidates: what each commands (for its effort cost), and its segments."""
        return trajectory_library(self.car, self.expert_params)

    def action_meta(self) -> dict:
        """meta.json's ``action``: the command's names, units and limits."""
        return {"names": ["steering"], "units": "rad", "positive": "left", "limit": self.car.max_steer}

    @property
    def applied_action(self) -> np.ndarray:
        """The command the last step drove with (clamped to the robot's limits), [action_dim]."""
        return np.array([self.steering])

    def expert_command(self) -> np.ndarray:
        """The expert's command for the current pose, [action_dim]."""
        return np.array([self.expert_action()])

    def drive(self, command: np.ndarray, switch_after: float = 0.0) -> StepResult:
        """One step with ``command`` [action_dim] (:meth:`step` with the car's steering)."""
        return self.step(float(np.asarray(command).reshape(-1)[0]), switch_after)

    def straight_command(self) -> np.ndarray:
        """Driving straight on (the closed loop's baseline): the car's steering 0."""
        return np.zeros(1)

    def motion(self) -> object:
        """What the robot carries from one step to the next besides its pose (the car: its
        steering), for :meth:`resume` after a reset that must not stop it (a new goal on the way)."""
        return self.steering

    def resume(self, motion: object) -> None:
        self.steering = motion

    # --- geometry helpers -------------------------------------------------------------------
    def _cell(self, x: float, y: float) -> tuple[int, int]:
        ox, oy, _ = self.map.origin
        return int(math.floor((y - oy) / self.map.resolution)), int(math.floor((x - ox) / self.map.resolution))

    def _inside(self, cell: tuple[int, int]) -> bool:
        h, w = self.map.shape
        return 0 <= cell[0] < h and 0 <= cell[1] < w

    def footprint_clearance(self, pose) -> float:
        """Smallest distance (m) between the footprint circles and an obstacle; < 0 is a collision."""
        ox, oy, _ = self.map.origin
        return footprint_clearance(
            self._fields.clearance, ox, oy, self.map.resolution, float(pose[0]), float(pose[1]), float(pose[2]),
            self._offsets, self._radius,
        )  # fmt: skip

    def cost_to_go(self, goal) -> np.ndarray:
        """Cost-to-go field (float32, map cells) for ``goal`` (x, y), cached per goal cell."""
        cell = self._cell(float(goal[0]), float(goal[1]))
        if not self._inside(cell) or self._fields.coarse[cell[0] // CTG_STRIDE, cell[1] // CTG_STRIDE] < self._hard:
            raise SimError(f"goal {tuple(np.round(goal, 3))} is not in free space where the car fits")
        cache = self._fields.ctg
        if cell in cache:
            cache.move_to_end(cell)
        else:
            cache[cell] = cost_to_go(self._fields.coarse, cell, self.map.resolution, self.map.shape, hard=self._hard)
            if len(cache) > CTG_CACHE_SIZE:
                cache.popitem(last=False)
        return cache[cell]

    def _random_cell_centre(self, cells: np.ndarray | None = None) -> np.ndarray:
        cells = self._fields.spawn_cells if cells is None else cells
        i, j = cells[self.rng.integers(len(cells))]
        return np.array(self.map.cell_centres(i, j))

    def _random_start_goal(self, min_distance: float, max_tries: int) -> tuple[np.ndarray, np.ndarray]:
        """A goal and a start >= ``min_distance`` m from it, both from the spawn cells."""
        cells = self._fields.spawn_cells
        centres = np.stack(self.map.cell_centres(cells[:, 0], cells[:, 1]), axis=1)
        for _ in range(max_tries):
            goal = self._random_cell_centre()
            far = cells[np.hypot(*(centres - goal).T) >= min_distance]
            if len(far):
                return self._random_cell_centre(far), goal
        raise SimError(f"no start >= {min_distance} m from a random goal in {max_tries} tries: the map is too small")

    # --- episode control --------------------------------------------------------------------
    def reset(self, start=None, goal=None, *, min_distance: float = 5.0, max_tries: int = 20) -> np.ndarray:
        """Start an episode; random start/goal (>= ``min_distance`` m apart, goal reachable) when None.

        A given ``start`` is (x, y, theta); a given ``goal`` is (x, y). Raises SimError when the
        start collides or the goal is unreachable from it.
        """
        if start is None and goal is None:
            xy, goal = self._random_start_goal(min_distance, max_tries)
        elif start is None:
            goal = np.asarray(goal, dtype=np.float64)[:2]
            ctg = self.cost_to_go(goal)
            cells = self._fields.spawn_cells
            centres = np.stack(self.map.cell_centres(cells[:, 0], cells[:, 1]), axis=1)
            ok = np.isfinite(ctg[cells[:, 0], cells[:, 1]]) & (np.hypot(*(centres - goal).T) >= min_distance)
            if not ok.any():
                raise SimError(f"no start >= {min_distance} m from goal {tuple(np.round(goal, 3))} can reach it")
            xy = self._random_cell_centre(cells[ok])
        else:
            xy = np.asarray(start, dtype=np.float64)[:2]
            goal = self._random_cell_centre() if goal is None else np.asarray(goal, dtype=np.float64)[:2]
        ctg = self.cost_to_go(goal)
        if start is None:
            start = (*xy, self._downhill_heading(xy, ctg) + self.rng.uniform(-math.pi / 4, math.pi / 4))
        start = np.asarray(start, dtype=np.float64)
        if start.shape != (3,) or not np.isfinite(start).all():
            raise SimError(f"start must be (x, y, theta) numbers, got {start}")
        if self.footprint_clearance(start) < 0:
            raise SimError(f"start pose {tuple(np.round(start, 3))} collides with the map")
        cell = self._cell(start[0], start[1])
        if not self._inside(cell) or not np.isfinite(ctg[cell]):
            raise SimError(f"goal {tuple(np.round(goal, 3))} is unreachable from start {tuple(np.round(start, 3))}")
        self.pose = start.copy()
        self.goal = goal.copy()
        self.steering = 0.0
        self._ctg = ctg
        return self.pose.copy()

    def _downhill_heading(self, xy: np.ndarray, ctg: np.ndarray) -> float:
        """Heading from ``xy`` towards the lowest cost-to-go half a metre away."""
        headings = np.linspace(-math.pi, math.pi, 16, endpoint=False)
        best, best_cost = 0.0, math.inf
        for h in headings:
            cell = self._cell(xy[0] + 0.5 * math.cos(h), xy[1] + 0.5 * math.sin(h))
            if self._inside(cell) and ctg[cell] < best_cost:
                best, best_cost = float(h), float(ctg[cell])
        return best

    # --- sensing and acting -----------------------------------------------------------------
    def scan(self) -> np.ndarray:
        """float32 [num_beams] ranges of the scanner at the current pose: its own range errors, then
        the extra noise and dropout as configured (the simulated MuSHR LiDAR has none of its own)."""
        ox, oy, _ = self.map.origin
        x, y, th = self.pose
        cast_scan(
            self.map.blocked, self._fields.clearance, ox, oy, self.map.resolution, x, y, th, self._cos_a, self._sin_a,
            self.layout.range_max, self._ranges,
        )  # fmt: skip
        ranges = apply_errors(self._ranges, self.scanner.errors, self.layout, self.rng)
        if self.range_noise_std > 0 or self.dropout > 0:
            return add_noise(
                ranges, self.rng, self.range_noise_std, self.dropout, self.layout.range_min, self.layout.range_max
            )
        return ranges

    def scan_of(self, layout: BeamLayout) -> np.ndarray:
        """float32 ranges of another LiDAR at the current pose, noise-free (a robot whose sensor is
        not the model's, such as a 270-degree one: see the ROS bridge's resampling)."""
        ox, oy, _ = self.map.origin
        x, y, th = self.pose
        angles = layout.angles()
        out = np.empty(layout.num_beams, dtype=np.float32)
        cast_scan(
            self.map.blocked, self._fields.clearance, ox, oy, self.map.resolution, x, y, th, np.cos(angles),
            np.sin(angles), layout.range_max, out,
        )  # fmt: skip
        return out

    def local_map(self) -> np.ndarray:
        """uint8 [64, 64] ground-truth local occupancy at the current pose (see sim/localmap.py)."""
        return local_map_at(self.map, self.pose)

    def expert_action(self) -> float:
        """The expert's steering (rad, + = left) for the current pose (and goal, unless it wanders)."""
        if self._ctg is None:
            raise SimError("call reset() before expert_action()")
        ox, oy, _ = self.map.origin
        k = choose_candidate(
            self.pose[0], self.pose[1], self.pose[2], self.steering, self.goal[0], self.goal[1], self._steers,
            self._first, self._second, self._fields.clearance, self._ctg, ox, oy, self.map.resolution, self._offsets,
            self._radius, self._weights,
        )  # fmt: skip
        return float(self._steers[k])

    def step(self, steering: float, switch_after: float = 0.0) -> StepResult:
        """Drive ``dt`` with ``steering`` (clamped to the car's limit); checks the footprint on the way.

        ``switch_after`` (s, < dt): the car keeps its previous steering that long first and takes
        the new one only then, as when a command computed from this step's scan arrives late
        within the step (an inference delay applied inside the dynamics, not rounded to scans)."""
        steering = float(np.clip(steering, -self.car.max_steer, self.car.max_steer))
        if not math.isfinite(steering):
            raise SimError(f"steering must be a finite number, got {steering}")
        if not 0 <= switch_after < self.dt:
            raise SimError(f"switch_after must be in [0, dt = {self.dt:.4f}) s, got {switch_after}")
        x, y, th = self.pose
        crashed = False
        segments = [(self.steering, switch_after), (steering, self.dt - switch_after)]
        for steer, duration in segments:
            substeps = math.ceil(COLLISION_SUBSTEPS * duration / self.dt - 1e-9)
            for _ in range(substeps):
                x, y, th = bicycle_step(x, y, th, steer, self.car.speed, self.car.wheelbase, duration / substeps)
                if self.footprint_clearance((x, y, th)) < 0:
                    crashed = True
                    break
            if crashed:
                break
        self.steering = steering
        return self._arrive(x, y, th, crashed)

    def _arrive(self, x: float, y: float, th: float, crashed: bool) -> StepResult:
        """End a step at pose (x, y, th): whether it crashed on the way or reached the goal."""
        self.pose = np.array([x, y, th])
        near = math.hypot(x - self.goal[0], y - self.goal[1]) < self.expert_params.goal_tolerance
        reached = not crashed and near and self.expert_params.objective == "goal"  # a wandering expert has no goal
        return StepResult(pose=self.pose.copy(), crashed=crashed, reached_goal=reached)
