"""The omnidirectional Habitat-style agent: its discrete actions (the one owner of their names
and order) and what one action does to a pose.

Habitat PointNav's action space, in Habitat's order: 0 = stop, 1 = move forward 0.25 m,
2 = turn left 10 deg, 3 = turn right 10 deg. The agent is a disc of radius AGENT_RADIUS that can
turn on the spot. A forward step that would bring the disc into an obstacle does not move the
agent at all and reports a collision (Habitat slides along the wall instead; a plain stop keeps
the step exact and makes collisions visible in the data).
"""

from __future__ import annotations

import math

import numpy as np

ACTIONS = ("stop", "forward", "left", "right")
STOP, FORWARD, LEFT, RIGHT = range(4)
NUM_ACTIONS = len(ACTIONS)
FORWARD_STEP_M = 0.25
TURN_STEP_DEG = 10.0
AGENT_RADIUS = 0.18  # m, Habitat's LoCoBot-sized PointNav agent
GOAL_RADIUS = 0.5  # m: within this of the goal an episode can end in success
COLLISION_CHECKS = 5  # disc checks along a forward step (every 5 cm)


def agent_config() -> dict:
    """The action space and body as a plain dict; datasets and bundles store a copy."""
    return {
        "actions": list(ACTIONS),
        "forward_step_m": FORWARD_STEP_M,
        "turn_step_deg": TURN_STEP_DEG,
        "radius_m": AGENT_RADIUS,
        "goal_radius_m": GOAL_RADIUS,
        "collision": "a forward step into an obstacle does not move the agent (collided=True)",
    }


def disc_fits(clearance: np.ndarray, origin: tuple[float, float], res: float, x: float, y: float) -> bool:
    """Whether the agent's disc at (x, y) is clear of obstacles (clearance of the cell under it)."""
    i = int(math.floor((y - origin[1]) / res))
    j = int(math.floor((x - origin[0]) / res))
    h, w = clearance.shape
    return 0 <= i < h and 0 <= j < w and clearance[i, j] >= AGENT_RADIUS


def apply_action(
    pose: np.ndarray, action: int, clearance: np.ndarray, origin: tuple[float, float], res: float
) -> tuple[np.ndarray, bool]:
    """(new pose, collided) after ``action`` from ``pose`` (x, y, theta); stop leaves it in place."""
    x, y, th = (float(v) for v in pose)
    if action == LEFT:
        th = math.remainder(th + math.radians(TURN_STEP_DEG), 2 * math.pi)
    elif action == RIGHT:
        th = math.remainder(th - math.radians(TURN_STEP_DEG), 2 * math.pi)
    elif action == FORWARD:
        for k in range(1, COLLISION_CHECKS + 1):
            d = FORWARD_STEP_M * k / COLLISION_CHECKS
            if not disc_fits(clearance, origin, res, x + d * math.cos(th), y + d * math.sin(th)):
                return np.array([x, y, th]), True
        x, y = x + FORWARD_STEP_M * math.cos(th), y + FORWARD_STEP_M * math.sin(th)
    return np.array([x, y, th]), False
