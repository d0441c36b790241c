"""The expert: MPC over a library of constant-steering arcs, replanned every step.

Each step it rolls out 27 steering angles across [-max_steer, max_steer] for a short horizon
and picks the cheapest: a crash along the arc is ruled out (the later the crash the less bad,
if every arc crashes), walls closer than ``safe_distance`` cost quadratically, the arc's end
is scored by the cost-to-go to the goal, and steering effort and changes cost a little.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numba
import numpy as np

from sim.car import CarParams, bicycle_step, footprint_clearance


@dataclass(frozen=True)
class ExpertParams:
    num_candidates: int = 27  # the paper's library size
    horizon_s: float = 1.6
    horizon_points: int = 32
    safe_distance: float = 0.45  # m of footprint clearance below which a pose is penalised
    w_clearance: float = 4.0
    w_progress: float = 1.0
    w_steer: float = 0.2
    w_change: float = 0.5
    goal_tolerance: float = 0.5  # m; the episode ends when the rear axle is this close to the goal

    def meta(self) -> dict:
        return asdict(self)


def trajectory_library(car: CarParams, params: ExpertParams) -> tuple[np.ndarray, np.ndarray]:
    """Candidate steering angles [K] and their robot-frame poses [K, N, 3] at N times over the horizon."""
    steers = np.linspace(-car.max_steer, car.max_steer, params.num_candidates)
    dt = params.horizon_s / params.horizon_points
    poses = np.zeros((params.num_candidates, params.horizon_points, 3))
    for k, steer in enumerate(steers):
        x = y = th = 0.0
        for n in range(params.horizon_points):
            x, y, th = bicycle_step(x, y, th, steer, car.speed, car.wheelbase, dt)
            poses[k, n] = (x, y, th)
    return steers, poses


@numba.njit(cache=True, nogil=True)
def choose_candidate(
    x, y, theta, prev_steer, goal_x, goal_y, steers, poses, clearance, ctg, origin_x, origin_y, res,
    offsets, radius, weights,
):  # fmt: skip
    """Index of the cheapest candidate; ``weights`` = (safe, w_clear, w_progress, w_steer, w_change, goal_tol)."""
    safe, w_clear, w_prog, w_steer, w_change, goal_tol = weights
    c = math.cos(theta)
    s = math.sin(theta)
    h, w = ctg.shape
    n_pts = poses.shape[1]
    best = 0
    best_cost = math.inf
    for k in range(steers.shape[0]):
        cost = w_steer * steers[k] * steers[k] + w_change * (steers[k] - prev_steer) ** 2
        reached = -1
        last = n_pts - 1
        for n in range(n_pts):
            px = x + c * poses[k, n, 0] - s * poses[k, n, 1]
            py = y + s * poses[k, n, 0] + c * poses[k, n, 1]
            pth = theta + poses[k, n, 2]
            fc = footprint_clearance(clearance, origin_x, origin_y, res, px, py, pth, offsets, radius)
            if fc < 0.0:
                cost += 1e6 + 1e4 * (n_pts - n)
                last = n - 1
                break
            if fc < safe:
                cost += w_clear * (safe - fc) * (safe - fc)
            if (px - goal_x) ** 2 + (py - goal_y) ** 2 < goal_tol * goal_tol:
                reached = n
                break
        if reached >= 0:
            cost -= w_prog * (n_pts - reached)  # reaching the goal sooner is better
        elif last >= 0:
            px = x + c * poses[k, last, 0] - s * poses[k, last, 1]
            py = y + s * poses[k, last, 0] + c * poses[k, last, 1]
            j = int(math.floor((px - origin_x) / res))
            i = int(math.floor((py - origin_y) / res))
            togo = ctg[i, j] if 0 <= i < h and 0 <= j < w else math.inf
            cost += w_prog * togo if math.isfinite(togo) else 1e5
        else:
            cost += 1e5
        if cost < best_cost:
            best_cost = cost
            best = k
    return best
