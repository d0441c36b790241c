"""Steering angle <-> yaw rate for a kinematic bicycle (the ROS bridge and the bag importer share
it): omega = v * tan(delta) / wheelbase, so delta = atan(wheelbase * omega / v). Needs no numpy."""

from __future__ import annotations

import math


def yaw_rate(steering: float, speed: float, wheelbase: float) -> float:
    """rad/s of a car at ``speed`` (m/s) with its front wheels at ``steering`` (rad, + = left)."""
    return speed * math.tan(steering) / wheelbase


def steering_angle(yaw_rate: float, speed: float, wheelbase: float) -> float:
    """The steering (rad) that turns at ``yaw_rate`` at ``speed``; 0 when the car stands still
    (a standing car's command says nothing about its steering)."""
    if speed == 0:
        return 0.0
    return math.atan(wheelbase * yaw_rate / speed)
