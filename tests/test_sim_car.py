"""Car: bicycle dynamics against the analytic circle, footprint collision, steering limits."""

import math

import numpy as np
import pytest
from sim_fixtures import box_room

from sim.car import CarParams, bicycle_step
from sim.simulator import Simulator


@pytest.mark.parametrize("steer", [0.1, -0.25, math.radians(21.75)])
def test_constant_steering_traces_the_analytic_circle(steer):
    car = CarParams()
    radius = car.wheelbase / math.tan(steer)  # signed: + = centre on the left
    x, y, th = 1.0, 2.0, 0.3
    centre = (x - radius * math.sin(th), y + radius * math.cos(th))
    dt, n = 1 / 13, 40
    for k in range(1, n + 1):
        x, y, th = bicycle_step(x, y, th, steer, car.speed, car.wheelbase, dt)
        assert math.hypot(x - centre[0], y - centre[1]) == pytest.approx(abs(radius), rel=1e-9)
        # Heading turns at v / R per second; arc length is v * t.
        expected = 0.3 + car.speed * k * dt / radius
        assert math.remainder(th - expected, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


def test_straight_line_and_speed():
    x, y, th = bicycle_step(0.0, 0.0, math.pi / 2, 0.0, 2.5, 0.33, 0.4)
    assert (x, y, th) == pytest.approx((0.0, 1.0, math.pi / 2), abs=1e-12)


def test_simulator_step_matches_the_arc_and_clamps_steering():
    sim = Simulator(box_room(12.0, 12.0), seed=0)
    sim.reset(start=(6.0, 6.0, 0.0), goal=(2.0, 2.0))
    result = sim.step(1.0)  # beyond the 21.75 deg limit
    assert sim.steering == pytest.approx(math.radians(21.75))
    expected = bicycle_step(6.0, 6.0, 0.0, math.radians(21.75), 2.5, 0.33, 1 / 13)
    assert result.pose == pytest.approx(np.array(expected), abs=1e-9)
    assert not result.crashed and not result.reached_goal


def test_footprint_circles_cover_the_rectangle_and_collide_near_walls():
    car = CarParams()
    sim = Simulator(box_room(6.0, 6.0), seed=0)
    # Every point of the footprint rectangle lies in one of the three circles.
    xs, ys = np.meshgrid(np.linspace(-0.085, 0.415, 41), np.linspace(-0.15, 0.15, 21))
    d = np.min([np.hypot(xs - o, ys) for o in car.circle_offsets], axis=0)
    assert d.max() <= car.circle_radius + 1e-9
    # Nose 0.1 m short of the east wall's face (x = 5.95): free; nose 0.02 m into it: a collision.
    nose = car.wheelbase / 2 + car.length / 2
    assert sim.footprint_clearance((5.95 - 0.1 - nose - 0.05, 3.0, 0.0)) > 0
    assert sim.footprint_clearance((5.95 + 0.02 - nose, 3.0, 0.0)) < 0
    # Side 0.15 m from the north wall (y = 5.95): free; overlapping it by 2 cm: a collision.
    assert sim.footprint_clearance((3.0, 5.95 - 0.15 - 0.15 - 0.05, 0.0)) > 0
    assert sim.footprint_clearance((3.0, 5.95 - 0.15 + 0.02, 0.0)) < 0


def test_driving_into_a_wall_crashes():
    sim = Simulator(box_room(6.0, 6.0), seed=0)
    sim.reset(start=(3.0, 3.0, 0.0), goal=(1.0, 1.0))
    for _ in range(30):
        result = sim.step(0.0)
        if result.crashed:
            break
    assert result.crashed
    assert sim.pose[0] < 5.95  # stopped at the wall, not through it
