"""What the router itself cuts before anything reaches a server: its Zenoh ``low_pass_filter``
(message size) and ``downsampling`` (message rate) sections, derived from the protocol.

A robot's input keys pass only messages no larger than the protocol's largest legal one of
that kind (a scan, an image, a control): always, as nothing legal is lost. A per-robot rate at
the router is opt-in (`pact security init --router-rate-limit HZ`): Zenoh's downsampling is by
interval (a message closer than 1/freq to the last one passed on its key is dropped), not a
token bucket, so scans that arrive bunched (a Wi-Fi stall, then the backlog in one read) lose
all but the first, the oldest, and a robot that sends each scan on the last one's answer loses
one whenever the round trip is shorter than the interval. Without it the backbone's per-robot
limit (server/admission.py, a token bucket that allows bursts) cuts a flood, after the router.
The router drops silently: an honest robot's client refuses an oversize message itself, and a
robot over its rate hears ``rate_limited`` from the backbone.
"""

from __future__ import annotations

from typing import Any

from server import protocol as p
from sim.scanners import SERVED

SUGGESTED_RATE_HZ = 4 * SERVED.max_rate_hz  # for --router-rate-limit: 4 times the fastest served scanner
CONTROL_RATE_HZ = 10.0  # resets and other controls: a person's or a planner's pace, not a sensor's
# The most one message may be on any router link, reassembled: above every legal message (a
# /predict window is the largest), so a robot cannot make the router buffer Zenoh's default 1 GiB.
MAX_MESSAGE_BYTES = 4 * p.MAX_PREDICT_BYTES


def input_size_limits() -> list[dict[str, Any]]:
    """``low_pass_filter``: each robot input key at most its largest legal message."""
    sizes = {
        "scans": (p.SCAN_SUBSCRIPTION, p.MAX_SCAN_BYTES),
        "images": (p.IMAGE_SUBSCRIPTION, p.MAX_IMAGE_BYTES),
        "controls": (p.CONTROL_SUBSCRIPTION, p.MAX_CONTROL_BYTES),
    }
    return [
        {"id": f"robot-{name}-size", "flows": ["ingress"], "messages": ["put"], "key_exprs": [key], "size_limit": size}
        for name, (key, size) in sizes.items()
    ]


def input_rate_limits(robots: list[str], rate_hz: float) -> list[dict[str, Any]]:
    """``downsampling`` at ``rate_hz`` per robot (one rule per key, so one robot's flood never
    thins another's); none for 0."""
    if rate_hz <= 0:
        return []
    rules = []
    for robot in robots:
        rules += [
            {"key_expr": p.scan_key(robot), "freq": rate_hz},
            {"key_expr": p.image_key(robot), "freq": rate_hz},
            {"key_expr": p.control_key(robot), "freq": CONTROL_RATE_HZ},
        ]
    return [{"id": "robot-inputs-rate", "flows": ["ingress"], "messages": ["put"], "rules": rules}] if rules else []


def router_limits(robots: list[str], rate_hz: float = 0.0) -> dict[str, Any]:
    """The router config's ``low_pass_filter`` and ``downsampling`` sections for ``robots``."""
    return {"low_pass_filter": input_size_limits(), "downsampling": input_rate_limits(robots, rate_hz)}


def router_link_rx() -> dict[str, Any]:
    """The router's ``transport/link/rx`` section."""
    return {"max_message_size": MAX_MESSAGE_BYTES}
