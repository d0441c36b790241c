"""Fields computed once per map or per goal: clearance (a distance field) and cost-to-go.

The clearance field says how far each cell centre is from the nearest obstacle or unknown
cell (the map border counts as an obstacle). The cost-to-go is a Dijkstra shortest path to the
goal over cells where the car fits, with extra cost near walls so paths keep to the middle of
corridors and doorways. The expert scores candidate trajectories with both.
"""

from __future__ import annotations

import heapq
import math

import numba
import numpy as np
from scipy import ndimage


def clearance_field(blocked: np.ndarray, res: float) -> np.ndarray:
    """float32 [H, W]: metres from each cell centre to the nearest blocked cell's edge (0 inside one)."""
    padded = np.pad(blocked.astype(bool), 1, constant_values=True)
    dist = ndimage.distance_transform_edt(~padded)[1:-1, 1:-1] * res
    return np.maximum(dist - 0.5 * res, 0.0).astype(np.float32)


@numba.njit(cache=True, nogil=True)
def _dijkstra(clearance, goal_i, goal_j, res, hard, soft, soft_weight):
    h, w = clearance.shape
    cost = np.full((h, w), np.inf, dtype=np.float32)
    done = np.zeros((h, w), dtype=np.uint8)
    di = (-1, -1, -1, 0, 0, 1, 1, 1)
    dj = (-1, 0, 1, -1, 1, -1, 0, 1)
    dl = (math.sqrt(2.0), 1.0, math.sqrt(2.0), 1.0, 1.0, math.sqrt(2.0), 1.0, math.sqrt(2.0))
    cost[goal_i, goal_j] = 0.0
    heap = [(0.0, goal_i * w + goal_j)]
    while len(heap) > 0:
        d, idx = heapq.heappop(heap)
        i = idx // w
        j = idx - i * w
        if done[i, j]:
            continue
        done[i, j] = 1
        for k in range(8):
            ni = i + di[k]
            nj = j + dj[k]
            if ni < 0 or nj < 0 or ni >= h or nj >= w or done[ni, nj]:
                continue
            c = clearance[ni, nj]
            if c < hard:
                continue
            penalty = 1.0 + soft_weight * max(0.0, soft - c) / soft
            nd = d + dl[k] * res * penalty
            if nd < cost[ni, nj]:
                cost[ni, nj] = nd
                heapq.heappush(heap, (nd, ni * w + nj))
    return cost


def cost_to_go(
    clearance: np.ndarray,
    goal_cell: tuple[int, int],
    res: float,
    *,
    hard: float,
    soft: float = 1.0,
    soft_weight: float = 3.0,
) -> np.ndarray:
    """float32 [H, W]: weighted path length (m) to ``goal_cell``; +inf where the car cannot get.

    Cells with clearance below ``hard`` are impassable; below ``soft`` a step costs up to
    ``1 + soft_weight`` times its length, so the shortest path stays clear of walls.
    """
    i, j = goal_cell
    return _dijkstra(clearance, int(i), int(j), float(res), float(hard), float(soft), float(soft_weight))
