"""The MuSHR-style car: a kinematic bicycle at constant speed with a rectangular footprint.

The pose (x, y, theta) is the rear-axle centre, which is also the robot frame's origin (and the
LiDAR's mount point). The footprint rectangle sits ahead of it, centred wheelbase/2 forward;
collision covers it with three circles checked against a clearance (distance) field.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numba
import numpy as np


@dataclass(frozen=True)
class CarParams:
    """MuSHR-like geometry and the driving speed."""

    wheelbase: float = 0.33
    length: float = 0.5
    width: float = 0.3
    max_steer: float = math.radians(21.75)
    speed: float = 2.5  # m/s, constant; the paper's reference

    def __post_init__(self) -> None:
        for name in ("wheelbase", "length", "width", "max_steer", "speed"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"car {name} must be a positive number, got {getattr(self, name)}")

    @property
    def circle_offsets(self) -> np.ndarray:
        """Robot-frame x of the three footprint circles' centres."""
        centre = self.wheelbase / 2
        return np.array([centre - self.length / 3, centre, centre + self.length / 3])

    @property
    def circle_radius(self) -> float:
        """Radius so that three circles cover the length x width rectangle."""
        return math.hypot(self.length / 6, self.width / 2)

    @property
    def min_turn_radius(self) -> float:
        return self.wheelbase / math.tan(self.max_steer)

    def meta(self) -> dict:
        return {**asdict(self), "pose_reference": "rear axle centre = robot frame origin = LiDAR"}


@numba.njit(cache=True, nogil=True)
def bicycle_step(x, y, theta, steer, speed, wheelbase, dt):
    """Exact pose after driving ``dt`` at constant speed and steering (a circular arc)."""
    omega = speed * math.tan(steer) / wheelbase
    if abs(omega) < 1e-9:
        return x + speed * dt * math.cos(theta), y + speed * dt * math.sin(theta), theta
    th1 = theta + omega * dt
    r = speed / omega
    x1 = x + r * (math.sin(th1) - math.sin(theta))
    y1 = y + r * (math.cos(theta) - math.cos(th1))
    return x1, y1, math.atan2(math.sin(th1), math.cos(th1))


@numba.njit(cache=True, nogil=True)
def clearance_at(clearance, origin_x, origin_y, res, x, y):
    """Clearance (m) at a map-frame point, nearest cell; 0 outside the map."""
    j = int(math.floor((x - origin_x) / res))
    i = int(math.floor((y - origin_y) / res))
    if i < 0 or j < 0 or i >= clearance.shape[0] or j >= clearance.shape[1]:
        return 0.0
    return clearance[i, j]


@numba.njit(cache=True, nogil=True)
def footprint_clearance(clearance, origin_x, origin_y, res, x, y, theta, offsets, radius):
    """Smallest clearance of the footprint circles minus their radius (< 0 means a collision)."""
    c = math.cos(theta)
    s = math.sin(theta)
    best = math.inf
    for k in range(offsets.shape[0]):
        d = clearance_at(clearance, origin_x, origin_y, res, x + offsets[k] * c, y + offsets[k] * s) - radius
        if d < best:
            best = d
    return best
