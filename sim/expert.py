"""The expert: MPC over a library of 27 steering candidates, replanned every step.

Candidate k steers ``steers[k]`` for a first segment (the action it would apply now), then
follows the best of a few constant-steering second segments (so it can see S-curves: swing
wide, then turn into a doorway). Each two-segment path is scored: a crash is ruled out (if
every path crashes, the latest crash wins), footprint clearance below ``safe_distance`` costs
quadratically, the path's end is scored by the cost-to-go to the goal, and steering effort and
change cost a little. The candidate's cost is that of its best continuation.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numba
import numpy as np

from sim.car import CarParams, bicycle_step, footprint_clearance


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
    """Index of the cheapest candidate.

    ``weights`` = (safe, margin, w_clear, w_progress, w_steer, w_change, goal_tol).
    """
    safe, margin, w_clear, w_prog, w_steer, w_change, goal_tol = weights
    goal = (goal_x, goal_y, goal_tol)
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
                c2, crash2, goal2, fx, fy, _ = _score_segment(
                    ex, ey, eth, second[m], clearance, origin_x, origin_y, res, offsets, radius, safe, margin,
                    w_clear, goal,
                )  # fmt: skip
                if crash2 >= 0:
                    total = 1e6 + 1e4 * (n_total - n1 - crash2)
                elif goal2 >= 0:
                    total = c2 - w_prog * (n_total - n1 - goal2)
                else:
                    total = c2 + w_prog * _ctg_at(ctg, origin_x, origin_y, res, fx, fy)
                if total < cost:
                    cost = total
            cost += base + c1
        if cost < best_cost:
            best_cost = cost
            best = k
    return best
