"""The load: M simulated robots publishing real simulated scans (or camera frames) at a fixed
rate, and what came back.

Scans come from the simulator driven by its expert (``scan_pool``); for rgb models, frames come
from the Habitat-style simulator driven by its A* expert, each compressed once (``image_pool``).
Both are computed before the clock starts so the load generator spends its CPU on sending and
receiving, not on raycasting or encoding, and the server is what gets measured. Each robot
replays one pooled trajectory from its own offset, with the expert's action as the applied
action, so the backbone sees coherent windows.

Robots start at random phases within one period (real robots are not synchronised; ``aligned``
makes them publish together, the best case for batching), and each publishes on its own
schedule ``t0 + phase + n / rate`` without drifting.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from clients.client import PactClient, Reply
from server import protocol
from server.transport import ZenohOptions
from sim.sensor import BeamLayout


@dataclass
class ScanPool:
    """Pre-simulated trajectories: ranges [n, steps, beams] float32, actions [n, steps] float32,
    as a scanner of ``layout`` measures them (the robots publish that geometry)."""

    ranges: np.ndarray
    actions: np.ndarray
    layout: BeamLayout = field(default_factory=BeamLayout.default)

    @property
    def steps(self) -> int:
        return self.ranges.shape[1]

    def robot_stream(self, index: int, offset: int) -> tuple[np.ndarray, np.ndarray]:
        """One robot's trajectory, rotated to start at ``offset``."""
        t = index % self.ranges.shape[0]
        return np.roll(self.ranges[t], -offset, axis=0), np.roll(self.actions[t], -offset)

    def publish(self, client: PactClient, stream: tuple[np.ndarray, np.ndarray], seq: int) -> int:
        """Publish step ``seq`` of a robot's stream with a_{t-1}; returns sent_ns."""
        ranges, actions = stream
        k = seq % ranges.shape[0]
        applied = actions[k - 1] if seq > 0 else 0.0  # a_{t-1}: what the robot did after its last scan
        return client.publish_scan(seq, ranges[k], applied)


@dataclass
class ImagePool:
    """Pre-rendered, pre-compressed frames: ``frames[t][i]`` bytes of trajectory t, step i, and
    the expert's action index after each, ``actions`` int64 [n, steps]."""

    frames: list[list[bytes]]
    actions: np.ndarray
    encoding: str
    size: int

    @property
    def steps(self) -> int:
        return self.actions.shape[1]

    def robot_stream(self, index: int, offset: int) -> tuple[list[bytes], np.ndarray]:
        t = index % len(self.frames)
        return self.frames[t][offset:] + self.frames[t][:offset], np.roll(self.actions[t], -offset)

    def publish(self, client: PactClient, stream: tuple[list[bytes], np.ndarray], seq: int) -> int:
        frames, actions = stream
        k = seq % len(frames)
        applied = int(actions[k - 1]) if seq > 0 else None
        image = protocol.Image(seq, protocol.now_ns(), self.encoding, self.size, self.size, frames[k], applied)
        return client.publish_image(image)


def image_pool(
    trajectories: int = 4,
    steps: int = 400,
    seed: int = 0,
    size: int = 64,
    encoding: str = "png",
    map_name: str = "procedural",
) -> ImagePool:
    """Drive the Habitat-style expert for ``steps`` per trajectory (a new episode after each
    stop), rendering ``size`` x ``size`` frames, each compressed once as ``encoding``."""
    from sim.habitat.simulator import HabitatSim
    from sim.simulator import load_map

    occupancy = load_map(map_name, seed)
    frames, actions = [], np.empty((trajectories, steps), np.int64)
    for t in range(trajectories):
        sim = HabitatSim(occupancy, image_size=size, seed=seed + t)
        sim.reset()
        frames.append([])
        for i in range(steps):
            frames[t].append(protocol.compress_pixels(sim.image(), encoding))
            actions[t, i] = sim.expert_action()
            if sim.step(int(actions[t, i])).done:
                sim.reset()
    return ImagePool(frames, actions, encoding, size)


def scan_pool(
    trajectories: int = 4,
    steps: int = 400,
    seed: int = 0,
    map_name: str = "procedural",
    layout: BeamLayout | None = None,
) -> ScanPool:
    """Drive the simulator's expert for ``steps`` per trajectory, restarting after a goal or crash;
    with ``layout``, scans are those of that scanner at the car's pose (``Simulator.scan_of``)."""
    from sim.simulator import Simulator, load_map

    occupancy = load_map(map_name, seed)
    layout = layout or BeamLayout.default()
    ranges = []
    actions = []
    for t in range(trajectories):
        sim = Simulator(occupancy, seed=seed + t)
        sim.reset()
        r = np.empty((steps, layout.num_beams), dtype=np.float32)
        a = np.empty(steps, dtype=np.float32)
        for i in range(steps):
            r[i] = sim.scan() if layout == BeamLayout.default() else sim.scan_of(layout)
            a[i] = sim.expert_action()
            result = sim.step(a[i])
            if result.crashed or result.reached_goal:
                sim.reset()
        ranges.append(r)
        actions.append(a)
    return ScanPool(np.stack(ranges), np.stack(actions), layout)


def traffic_pool(
    cfg, steps: int, seed: int, encoding: str = "png", layout: BeamLayout | None = None
) -> ScanPool | ImagePool:
    """Pre-simulated traffic the served model ``cfg`` takes (4 trajectories of ``steps``):
    LiDAR scans (of the scanner ``layout``, default the simulator's), or camera frames
    compressed as ``encoding``."""
    if cfg.observation == "rgb":
        print(f"rendering and compressing {4 * steps} {cfg.image_size}x{cfg.image_size} frames ...", flush=True)
        return image_pool(4, steps, seed, size=cfg.image_size, encoding=encoding)
    return scan_pool(trajectories=4, steps=steps, seed=seed, layout=layout)


@dataclass
class RobotLog:
    """What one robot sent and got: sent_ns per sequence number, replies by sequence number."""

    robot: str
    sent_ns: dict[int, int] = field(default_factory=dict)
    replies: dict[int, Reply] = field(default_factory=dict)


class Fleet:
    """M robots on one Zenoh session (or, with ``options_for``, each on its own: a robot with its
    own certificate), publishing at ``rate_hz`` and collecting their actions."""

    def __init__(
        self,
        session,
        robot_ids: list[str],
        pool: ScanPool | ImagePool,
        rate_hz: float,
        seed: int = 0,
        aligned: bool = False,
        options_for: Callable[[str], ZenohOptions] | None = None,
        outputs: tuple[str, ...] = ("action",),
    ):
        """``aligned``: every robot publishes at the same instant (a synchronised fleet, the best
        case for micro-batching) instead of at a random phase. ``outputs``: what each robot
        subscribes to (its actions are what the run measures)."""
        if "action" not in outputs:
            raise ValueError(f"the robots must take their actions; outputs {outputs} lack 'action'")
        self.rate_hz = rate_hz
        rng = np.random.default_rng(seed)
        steps = pool.steps
        self.pool = pool
        self.streams = [pool.robot_stream(i, int(rng.integers(steps))) for i in range(len(robot_ids))]
        phases = rng.uniform(0.0, 1.0 / rate_hz, len(robot_ids))
        self.phases = np.zeros_like(phases) if aligned else phases
        own = options_for or (lambda _: None)
        self.clients = [
            PactClient(
                r,
                own(r),
                session=None if options_for else session,
                outputs=outputs,
                keep=1 << 16,
                geometry=getattr(pool, "layout", None),
            )  # fmt: skip
            for r in robot_ids
        ]
        self.logs = [RobotLog(r) for r in robot_ids]

    def reset(self) -> None:
        """Start every robot's trajectory afresh on the server."""
        for client in self.clients:
            client.reset()

    def run(self, duration_s: float, stop: threading.Event | None = None, on_tick=None) -> float:
        """Publish for ``duration_s`` (or until ``stop`` is set); returns the start time (time_ns).

        ``on_tick(elapsed_s)`` is called about every 0.5 s, for progress bars.
        """
        period = 1.0 / self.rate_hz
        m = len(self.clients)
        seq = [0] * m
        t0 = time.perf_counter() + 0.05
        start_ns = protocol.now_ns() + 50_000_000
        next_due = [t0 + p for p in self.phases]
        end = t0 + duration_s
        last_tick = t0
        while not (stop is not None and stop.is_set()):
            i = int(np.argmin(next_due))
            due = next_due[i]
            if due >= end:
                break
            delay = due - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            n = seq[i]
            self.logs[i].sent_ns[n] = self.pool.publish(self.clients[i], self.streams[i], n)
            seq[i] = n + 1
            next_due[i] = due + period
            if on_tick is not None and due - last_tick > 0.5:
                on_tick(due - t0)
                last_tick = due
        return start_ns

    def collect(self, linger_s: float) -> list[RobotLog]:
        """Wait ``linger_s`` for answers still in flight, then file every reply by robot."""
        time.sleep(linger_s)
        for client, log in zip(self.clients, self.logs, strict=True):
            log.replies = {s: r for s, r in client.replies("action").items() if s in log.sent_ns}
        return self.logs

    def close(self) -> None:
        for client in self.clients:
            client.close()
