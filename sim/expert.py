"""The expert: MPC over a library of 27 steering candidates, replanned every step.

Candidate k steers ``steers[k]`` for a first segment (the action it would apply now), then
follows the best of a few constant-steering second segments (so it can see S-curves: swing
wide, then turn into a doorway). Each two-segment path is scored: a crash is ruled out (if
every path crashes, the latest crash wins), footprint clearance below ``safe_distance`` costs
quadratically, the path's end is scored by the objective, and steering effort and change cost
a little. The candidate's cost is that of its best continuation.

Two objectives score the path's end:
- ``goal``: the cost-to-go to a goal (the paper's random-goal expert).
- ``wander``: no goal; the free distance straight ahead of the end pose (capped), so the expert
  heads for open space: along corridors, out of dead ends. Every input to that choice is local
  geometry a scan shows, so a policy that never sees a goal can learn it (docs/sim.md).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numba
import numpy as np

from sim.car import CarParams, bicycle_step, clearance_at, footprint_clearance

OBJECTIVES = ("goal", "wander")


@dataclass(frozen=True)
class ExpertParams:
    num_candidates: int = 27  # the paper's library size (first-segment steering angles)
    first_s: float = 0.5  # first segment: the candidate's own steering
    first_points: int = 10
    num_followups: int = 7  # second-segment steering angles tried after each candidate
    second_s: float = 1.2
    second_points: int = 12
    safe_distance: float = 0.45  # m of footprint clearance below which a pose is penalised
    plan_margin: float = 0.02  # m; the plan treats clearance below this as a crash
    w_clearance: float = 4.0
    w_progress: float = 1.0
    w_steer: float = 0.2
    w_change: float = 0.5
    goal_tolerance: float = 0.5  # m; the episode ends when the rear axle is this close to the goal
    objective: str = "goal"  # "goal" (cost-to-go) or "wander" (free distance ahead, no goal)
    w_open: float = 1.0  # wander: cost per metre of free distance ahead of the path's end
    open_cap: float = 6.0  # m; wander: free distance beyond this earns nothing

    def __post_init__(self) -> None:
        if self.objective not in OBJECTIVES:
            raise ValueError(f"expert objective must be one of {', '.join(OBJECTIVES)}, got {self.objective!r}")
        if not (self.w_open >= 0 and self.open_cap > 0):
            raise ValueError(f"need w_open >= 0 and open_cap > 0, got {self.w_open}, {self.open_cap}")

    def weights(self) -> tuple[float, ...]:
        """The flat tuple ``choose_candidate`` takes (numba wants numbers, not a dataclass)."""
        return (
            self.safe_distance, self.plan_margin, self.w_clearance, self.w_progress, self.w_steer, self.w_change,
            self.goal_tolerance, float(self.objective == "wander"), self.w_open, self.open_cap,
        )  # fmt: skip

    def meta(self) -> dict:
        return asdict(self)


def _arcs(steers: np.ndarray, car: CarParams, duration: float, points: int) -> np.ndarray:
    """Robot-frame poses [len(steers), points, 3] along constant-steering arcs from the origin."""
    dt = duration / points
    poses = np.zeros((len(steers), points, 3))
    for k, steer in enumerate(steers):
        x = y = th = 0.0
        for n in range(points):
            x, y, th = bicycle_step(x, y, th, steer, car.speed, car.wheelbase, dt)
            poses[k, n] = (x, y, th)
    return poses


def trajectory_library(car: CarParams, p: ExpertParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Candidate steerings [K], their first segments [K, N1, 3], follow-up segments [M, N2, 3]."""
    steers = np.linspace(-car.max_steer, car.max_steer, p.num_candidates)
    followups = np.linspace(-car.max_steer, car.max_steer, p.num_followups)
    return steers, _arcs(steers, car, p.first_s, p.first_points), _arcs(followups, car, p.second_s, p.second_points)


@numba.njit(cache=True, nogil=True)
def _score_segment(x, y, th, seg, clearance, origin_x, origin_y, res, offsets, radius, safe, margin, w_clear, goal):
    """Walk one segment from pose (x, y, th): (clearance cost, crash index or -1, goal index or -1, end pose)."""
    c = math.cos(th)
    s = math.sin(th)
    cost = 0.0
    ex, ey, eth = x, y, th
    for n in range(seg.shape[0]):
        px = x + c * seg[n, 0] - s * seg[n, 1]
        py = y + s * seg[n, 0] + c * seg[n, 1]
        pth = th + seg[n, 2]
        fc = footprint_clearance(clearance, origin_x, origin_y, res, px, py, pth, offsets, radius)
        if fc < margin:
            return cost, n, -1, ex, ey, eth
        if fc < safe:
            cost += w_clear * (safe - fc) * (safe - fc)
        ex, ey, eth = px, py, pth
        if (px - goal[0]) ** 2 + (py - goal[1]) ** 2 < goal[2] * goal[2]:
            return cost, -1, n, ex, ey, eth
    return cost, -1, -1, ex, ey, eth


@numba.njit(cache=True, nogil=True)
def free_distance(clearance, origin_x, origin_y, res, x, y, th, radius, cap):
    """Metres a circle of ``radius`` can move from (x, y) along heading ``th`` before it touches an
    obstacle, up to ``cap``. Sphere tracing: each step is the clearance where the circle stands."""
    c = math.cos(th)
    s = math.sin(th)
    d = 0.0
    while d < cap:
        room = clearance_at(clearance, origin_x, origin_y, res, x + d * c, y + d * s) - radius
        if room <= 0.0:
            return d
        d += max(room, res)
    return cap


@numba.njit(cache=True, nogil=True)
def _ctg_at(ctg, origin_x, origin_y, res, x, y):
    j = int(math.floor((x - origin_x) / res))
    i = int(math.floor((y - origin_y) / res))
    if 0 <= i < ctg.shape[0] and 0 <= j < ctg.shape[1] and math.isfinite(ctg[i, j]):
        return ctg[i, j]
    return 1e5


@numba.njit(cache=True, nogil=True)
def choose_candidate(
    x, y, theta, prev_steer, goal_x, goal_y, steers, first, second, clearance, ctg, origin_x, origin_y, res,
    offsets, radius, weights,
):  # fmt: skip
    """Index of the cheapest candidate; ``weights`` is ``ExpertParams.weights()``."""
    safe, margin, w_clear, w_prog, w_steer, w_change, goal_tol, wander, w_open, open_cap = weights
    goal = (goal_x, goal_y, 0.0 if wander else goal_tol)  # a wandering expert never arrives
    n1 = first.shape[1]
    n_total = n1 + second.shape[1]
    best = 0
    best_cost = math.inf
    for k in range(steers.shape[0]):
        base = w_steer * steers[k] * steers[k] + w_change * (steers[k] - prev_steer) ** 2
        c1, crash1, goal1, ex, ey, eth = _score_segment(
            x, y, theta, first[k], clearance, origin_x, origin_y, res, offsets, radius, safe, margin, w_clear, goal
        )
        if crash1 >= 0:
            cost = base + 1e6 + 1e4 * (n_total - crash1)
        elif goal1 >= 0:
            cost = base + c1 - w_prog * (n_total - goal1)
        else:
            cost = math.inf
            for m in range(second.shape[0]):
                c2, crash2, goal2, fx, fy, fth = _score_segment(
                    ex, ey, eth, second[m], clearance, origin_x, origin_y, res, offsets, radius, safe, margin,
                    w_clear, goal,
                )  # fmt: skip
                if crash2 >= 0:
                    total = 1e6 + 1e4 * (n_total - n1 - crash2)
                elif goal2 >= 0:
                    total = c2 - w_prog * (n_total - n1 - goal2)
                elif wander:
                    ahead = free_distance(clearance, origin_x, origin_y, res, fx, fy, fth, radius, open_cap)
                    total = c2 - w_open * ahead
                else:
                    total = c2 + w_prog * _ctg_at(ctg, origin_x, origin_y, res, fx, fy)
                if total < cost:
                    cost = total
            cost += base + c1
        if cost < best_cost:
            best_cost = cost
            best = k
    return best
