"""The local map's label values, and scoring over the known cells (numpy only: a robot's client
scores served maps with it). ``sim.localmap`` says what the labels mean and draws them."""

from __future__ import annotations

import math

import numpy as np

LABEL_FREE, LABEL_OCCUPIED, LABEL_UNKNOWN = 0, 1, 255
# The local map's grid: 64 x 64 cells over 15 x 15 m around the robot (sim.localmap's convention).
LOCAL_MAP_SIZE = 64
LOCAL_MAP_EXTENT_M = 15.0


def known(local_map: np.ndarray) -> np.ndarray:
    """bool mask of the cells a label says something about (free or occupied)."""
    return np.asarray(local_map) != LABEL_UNKNOWN


def known_mse(probs: np.ndarray, labels: np.ndarray) -> float:
    """Mean squared error of occupancy probabilities ``probs`` against ``labels`` (occupied 1,
    free 0) over the known cells; NaN when no cell is known."""
    seen = known(labels)
    if not seen.any():
        return math.nan
    return float(np.mean((np.asarray(probs, np.float64)[seen] - (np.asarray(labels)[seen] == LABEL_OCCUPIED)) ** 2))


def shown(local_map: np.ndarray) -> np.ndarray:
    """float32 labels for a figure: free 0, occupied 1, unknown 0.5 (grey)."""
    labels = np.asarray(local_map)
    return np.where(known(labels), labels == LABEL_OCCUPIED, 0.5).astype(np.float32)


def occupancy_grid_values(local_map: np.ndarray) -> np.ndarray:
    """int16 labels as a ``nav_msgs/OccupancyGrid``'s values: 0 free, 100 occupied, -1 unknown."""
    labels = np.asarray(local_map)
    return np.where(known(labels), labels.astype(np.int16) * 100, -1).astype(np.int16)
