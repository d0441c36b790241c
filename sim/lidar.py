"""The 2D LiDAR: its geometry (the one owner of these facts) and a compiled raycaster.

Beam i points at ``angle_min + i * angle_increment`` in the robot frame, counter-clockwise,
0 = +x forward (ROS LaserScan). Ranges follow REP 117: ``+inf`` means no return within
``range_max``. The sensor sits at the robot-frame origin (the rear axle, see ``sim/car.py``).
"""

from __future__ import annotations

import math

import numba
import numpy as np

NUM_BEAMS = 720
ANGLE_MIN = -math.pi
ANGLE_INCREMENT = 2 * math.pi / NUM_BEAMS
RANGE_MIN = 0.0
RANGE_MAX = 10.0
SCAN_RATE_HZ = 13.0


def sensor_config() -> dict:
    """The LaserScan geometry as a plain dict; datasets store a copy and the model reads it."""
    return {
        "num_beams": NUM_BEAMS,
        "angle_min": ANGLE_MIN,
        "angle_increment": ANGLE_INCREMENT,
        "range_min": RANGE_MIN,
        "range_max": RANGE_MAX,
    }


def beam_angles(sensor: dict | None = None) -> np.ndarray:
    """Robot-frame angle of every beam (float64[num_beams])."""
    s = sensor or sensor_config()
    return s["angle_min"] + s["angle_increment"] * np.arange(s["num_beams"], dtype=np.float64)


@numba.njit(cache=True, nogil=True)
def cast_scan(blocked, origin_x, origin_y, res, x, y, theta, angles, range_max, out):
    """Exact grid raycast (Amanatides-Woo DDA) of every beam from (x, y) at heading theta.

    ``blocked[i, j]`` is the cell whose lower-left corner is (origin_x + j*res, origin_y + i*res);
    everything outside the grid counts as blocked (unknown). A beam starting inside a blocked
    cell reads 0.0; one that meets nothing within ``range_max`` reads +inf.
    """
    h, w = blocked.shape
    gx = (x - origin_x) / res
    gy = (y - origin_y) / res
    j0 = int(math.floor(gx))
    i0 = int(math.floor(gy))
    inside0 = 0 <= i0 < h and 0 <= j0 < w
    for k in range(angles.shape[0]):
        if not inside0 or blocked[i0, j0]:
            out[k] = 0.0
            continue
        a = theta + angles[k]
        dx = math.cos(a)
        dy = math.sin(a)
        i = i0
        j = j0
        if dx > 0.0:
            step_j = 1
            t_max_x = ((j + 1) - gx) * res / dx
            t_dx = res / dx
        elif dx < 0.0:
            step_j = -1
            t_max_x = (j - gx) * res / dx
            t_dx = -res / dx
        else:
            step_j = 0
            t_max_x = math.inf
            t_dx = math.inf
        if dy > 0.0:
            step_i = 1
            t_max_y = ((i + 1) - gy) * res / dy
            t_dy = res / dy
        elif dy < 0.0:
            step_i = -1
            t_max_y = (i - gy) * res / dy
            t_dy = -res / dy
        else:
            step_i = 0
            t_max_y = math.inf
            t_dy = math.inf
        r = math.inf
        while True:
            if t_max_x < t_max_y:
                t = t_max_x
                j += step_j
                t_max_x += t_dx
            else:
                t = t_max_y
                i += step_i
                t_max_y += t_dy
            if t > range_max:
                break
            if i < 0 or i >= h or j < 0 or j >= w or blocked[i, j]:
                r = t
                break
        out[k] = r


def add_noise(ranges: np.ndarray, rng: np.random.Generator, noise_std: float, dropout: float) -> np.ndarray:
    """Gaussian range noise on returns (clipped to [range_min, range_max]) and random dropout.

    A dropped beam reads +inf, as a real LiDAR that gets no echo does (REP 117 "no return").
    """
    out = ranges.copy()
    hit = np.isfinite(out)
    if noise_std > 0:
        out[hit] = np.clip(out[hit] + rng.normal(0.0, noise_std, int(hit.sum())), RANGE_MIN, RANGE_MAX)
    if dropout > 0:
        out[rng.random(out.shape[0]) < dropout] = np.inf
    return out.astype(np.float32, copy=False)
