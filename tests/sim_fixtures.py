"""Small maps for the sim tests (imported explicitly by tests/test_sim_*.py)."""

from __future__ import annotations

import numpy as np

from sim.maps import FREE, OCCUPIED, UNKNOWN, OccupancyMap


def box_room(width_m: float = 10.0, height_m: float = 6.0, res: float = 0.05, origin=(0.0, 0.0, 0.0)) -> OccupancyMap:
    """A free rectangle with a one-cell occupied wall all around."""
    h, w = round(height_m / res), round(width_m / res)
    grid = np.full((h, w), FREE, dtype=np.int8)
    grid[0, :] = grid[-1, :] = grid[:, 0] = grid[:, -1] = OCCUPIED
    return OccupancyMap(grid, res, origin, name="box")


def random_grid(seed: int, shape=(80, 90), p_blocked: float = 0.04, res: float = 0.05) -> OccupancyMap:
    """Random obstacles and unknown cells plus a few open rectangles (so the raycaster leaps)."""
    rng = np.random.default_rng(seed)
    grid = np.where(rng.random(shape) < p_blocked, OCCUPIED, FREE).astype(np.int8)
    grid[rng.random(shape) < p_blocked / 4] = UNKNOWN
    for _ in range(3):
        i, j = rng.integers(0, shape[0] - 20), rng.integers(0, shape[1] - 20)
        grid[i : i + 20, j : j + 20] = FREE
    return OccupancyMap(grid, res, (-1.3, 0.7, 0.0), name=f"random{seed}")
