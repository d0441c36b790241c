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

CTG_STRIDE = 2  # the cost-to-go is searched on cells this many map cells wide (0.1 m at 0.05 m/cell)


def coarse_clearance(clearance: np.ndarray, stride: int = CTG_STRIDE) -> np.ndarray:
    """Minimum clearance over each ``stride`` x ``stride`` block (the edge is padded with zeros)."""
    h, w = clearance.shape
    hp, wp = -(-h // stride) * stride, -(-w // stride) * stride
    padded = np.zeros((hp, wp), dtype=clearance.dtype)
    padded[:h, :w] = clearance
    return padded.reshape(hp // stride, stride, wp // stride, stride).min(axis=(1, 3))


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
    coarse: np.ndarray,
    goal_cell: tuple[int, int],
    res: float,
    shape: tuple[int, int],
    *,
    hard: float,
    soft: float = 1.0,
    soft_weight: float = 3.0,
) -> np.ndarray:
    """float32 ``shape``: weighted path length (m) from each map cell to ``goal_cell``; +inf where
    the car cannot get. The search runs on ``coarse`` (``coarse_clearance``: blocks of CTG_STRIDE
    cells, 4x fewer nodes, so a new goal costs tens of milliseconds) and each block's value is
    copied to its cells. ``res`` and the cells are the map's.

    Blocks with clearance below ``hard`` are impassable; below ``soft`` a step costs up to
    ``1 + soft_weight`` times its length, so the shortest path stays clear of walls. The whole
    reachable map is searched, so the expert can guide a car (say, a policy under test) from
    anywhere, not only from near the shortest path.
    """
    s = CTG_STRIDE
    i, j = goal_cell[0] // s, goal_cell[1] // s
    field = _dijkstra(coarse, int(i), int(j), float(res * s), float(hard), float(soft), float(soft_weight))
    return np.repeat(np.repeat(field, s, axis=0), s, axis=1)[: shape[0], : shape[1]]
