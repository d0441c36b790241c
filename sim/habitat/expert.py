"""The shortest-path expert: A* on the occupancy grid inflated by the agent's radius, followed
with a lookahead, turning before moving.

The plan is an 8-connected A* (octile heuristic, exact, no corner cutting) over the clearance
field's 0.1 m blocks (``sim.fields.coarse_clearance``) where the agent's disc plus PLAN_MARGIN
fits. The follower tracks its progress along the path and aims at the farthest path point up to
LOOKAHEAD_M further on that it can drive straight to (as Habitat's follower aims at the next
navmesh corner), turns in 10 deg steps until that point lies within TURN_TOLERANCE_DEG of its
heading (blocked, to the nearest free heading), then steps forward; within GOAL_RADIUS of the
goal it stops (``HabitatSim.expert_action``). It replans from where it stands when it drifts
more than REPLAN_DISTANCE_M off the path.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable

import numba
import numpy as np

from sim.fields import CTG_STRIDE
from sim.habitat.agent import AGENT_RADIUS, FORWARD, LEFT, RIGHT, TURN_STEP_DEG

PLAN_MARGIN = 0.07  # m added to the agent radius for cells the plan may cross
LOOKAHEAD_M = 1.0
SIGHT_MARGIN = 0.03  # m beyond the agent radius a straight run to the target must keep
TURN_TOLERANCE_DEG = TURN_STEP_DEG / 2  # the nearest heading on the 10 deg grid is this close
REPLAN_DISTANCE_M = 0.4
PLAN_RADIUS = AGENT_RADIUS + PLAN_MARGIN


@numba.njit(cache=True, nogil=True)
def _astar(free, si, sj, gi, gj):
    """Cells (int64 [N, 2], start to goal) of a shortest 8-connected path on ``free``; empty if none."""
    h, w = free.shape
    cost = np.full((h, w), np.inf)
    parent = np.full((h, w), -1, dtype=np.int64)
    done = np.zeros((h, w), dtype=np.uint8)
    di = (-1, -1, -1, 0, 0, 1, 1, 1)
    dj = (-1, 0, 1, -1, 1, -1, 0, 1)
    r2 = math.sqrt(2.0)
    dl = (r2, 1.0, r2, 1.0, 1.0, r2, 1.0, r2)
    cost[si, sj] = 0.0
    heap = [(0.0, si * w + sj)]
    found = False
    while len(heap) > 0:
        _, idx = heapq.heappop(heap)
        i = idx // w
        j = idx - i * w
        if done[i, j]:
            continue
        done[i, j] = 1
        if i == gi and j == gj:
            found = True
            break
        for k in range(8):
            ni, nj = i + di[k], j + dj[k]
            if ni < 0 or nj < 0 or ni >= h or nj >= w or done[ni, nj] or not free[ni, nj]:
                continue
            if di[k] != 0 and dj[k] != 0 and not (free[i, nj] and free[ni, j]):
                continue  # no corner cutting
            nd = cost[i, j] + dl[k]
            if nd < cost[ni, nj]:
                cost[ni, nj] = nd
                parent[ni, nj] = idx
                ai, aj = abs(ni - gi), abs(nj - gj)
                heur = (r2 - 1.0) * min(ai, aj) + max(ai, aj)
                heapq.heappush(heap, (nd + heur, ni * w + nj))
    if not found:
        return np.empty((0, 2), dtype=np.int64)
    n = 1
    idx = gi * w + gj
    while parent[idx // w, idx % w] >= 0:
        idx = parent[idx // w, idx % w]
        n += 1
    path = np.empty((n, 2), dtype=np.int64)
    idx = gi * w + gj
    for k in range(n - 1, -1, -1):
        path[k, 0], path[k, 1] = idx // w, idx % w
        idx = parent[idx // w, idx % w]
    return path


def plan_path(coarse: np.ndarray, origin: tuple[float, float], res: float, start, goal) -> np.ndarray | None:
    """float64 [N, 2] map-frame waypoints from ``start`` to ``goal`` (x, y), ending exactly at the
    goal, or None when no path exists. ``coarse`` is the map's coarse clearance (CTG_STRIDE blocks)."""
    block = res * CTG_STRIDE
    free = coarse >= PLAN_RADIUS

    def cell(p) -> tuple[int, int]:
        return int(math.floor((p[1] - origin[1]) / block)), int(math.floor((p[0] - origin[0]) / block))

    (si, sj), (gi, gj) = cell(start), cell(goal)
    h, w = free.shape
    if not (0 <= si < h and 0 <= sj < w and 0 <= gi < h and 0 <= gj < w and free[gi, gj]):
        return None
    was = free[si, sj]
    free[si, sj] = True  # the agent may start nearer a wall than the plan margin
    cells = _astar(free, si, sj, gi, gj)
    free[si, sj] = was
    if len(cells) == 0:
        return None
    pts = np.stack([origin[0] + (cells[:, 1] + 0.5) * block, origin[1] + (cells[:, 0] + 0.5) * block], axis=1)
    pts[0], pts[-1] = np.asarray(start, float)[:2], np.asarray(goal, float)[:2]
    return pts


class PathFollower:
    """Turns a planned path into discrete actions for an agent at a given pose."""

    def __init__(self, path: np.ndarray):
        self.path = path
        self.arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
        self.progress = 0  # index of the nearest path point reached so far

    def off_path(self, xy: np.ndarray) -> float:
        """Distance (m) from ``xy`` to the nearest path point in the 2 m after the progress index; advances it."""
        end = int(np.searchsorted(self.arc, self.arc[self.progress] + 2.0)) + 1
        d = np.hypot(*(self.path[self.progress : end] - xy).T)
        k = int(np.argmin(d))
        self.progress += k
        return float(d[k])

    def target(self, xy: np.ndarray, clear) -> np.ndarray:
        """The farthest path point at most LOOKAHEAD_M along the path that ``clear(xy, point)``
        says the agent can drive straight to; the next path point if none is."""
        last = len(self.path) - 1
        end = min(int(np.searchsorted(self.arc, self.arc[self.progress] + LOOKAHEAD_M, side="right")) - 1, last)
        for k in range(end, self.progress, -1):
            if clear(xy, self.path[k]):
                return self.path[k]
        return self.path[min(self.progress + 1, last)]


def segment_clear(clearance: np.ndarray, origin: tuple[float, float], res: float, p, q, radius: float) -> bool:
    """Whether a disc of ``radius`` moved straight from ``p`` to ``q`` (x, y) stays clear of obstacles."""
    n = max(2, int(math.hypot(q[0] - p[0], q[1] - p[1]) / res) + 2)
    s = np.linspace(0.0, 1.0, n)
    j = np.floor((p[0] + s * (q[0] - p[0]) - origin[0]) / res).astype(np.int64)
    i = np.floor((p[1] + s * (q[1] - p[1]) - origin[1]) / res).astype(np.int64)
    h, w = clearance.shape
    if (i < 0).any() or (j < 0).any() or (i >= h).any() or (j >= w).any():
        return False
    return bool((clearance[i, j] >= radius).all())


def turn_or_forward(pose: np.ndarray, target: np.ndarray, fits: Callable[[float], bool]) -> int:
    """Turn (10 deg steps) towards ``target``, forward once it is within TURN_TOLERANCE_DEG.

    The agent heads for the heading it can turn to (its own plus multiples of 10 deg) nearest
    the target's bearing -- within 5 deg of it -- among those along which ``fits(heading)`` says
    a forward step is free. The choice depends on the position only (turning keeps the heading
    grid), so a blocked agent turns steadily towards a free heading instead of dithering."""
    bearing = math.atan2(target[1] - pose[1], target[0] - pose[0])
    step, half = math.radians(TURN_STEP_DEG), round(180 / TURN_STEP_DEG)
    turns = sorted(
        range(-half + 1, half + 1), key=lambda k: abs(math.remainder(pose[2] + k * step - bearing, 2 * math.pi))
    )
    for k in turns:
        if fits(pose[2] + k * step):
            return FORWARD if k == 0 else LEFT if k > 0 else RIGHT
    return LEFT  # boxed in: nowhere to go, keep turning


def taut_length(points: np.ndarray, clear) -> float:
    """Length (m) of ``points`` pulled taut: greedy shortcuts wherever ``clear(p, q)`` allows a
    straight run. The 8-connected grid path is up to 8% longer than the true shortest path; SPL
    compares against this tighter estimate."""
    total, i, n = 0.0, 0, len(points)
    while i < n - 1:
        j = i + 1
        while j + 1 < n and clear(points[i], points[j + 1]):
            j += 1
        total += math.hypot(*(points[j] - points[i]))
        i = j
    return total
