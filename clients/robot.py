"""A closed-loop simulated MuSHR robot driven only by actions it receives over Zenoh.

Every tick (13 Hz by default) the robot takes a LiDAR scan in the simulator, publishes it with
the steering it applied after the previous scan, and waits for that scan's action until the
tick's deadline. It then steps the simulator with that action, or, when the action is late,
with the last action it has (and counts the late one). The simulator's step is the car's
motion over one scan period, so the server's latency matters only once it passes the budget,
which is exactly when a real car would act on stale steering.

An episode ends at a crash or at the goal; the robot then starts a new one (new start and goal)
and resets its server session, with odometry restarted at the true start pose so integrated
odometry and ground truth share the map frame. Reported: metres driven, crashes, goals, late
actions, end-to-end latencies, odometry ATE (RMSE of position against ground truth, no
alignment fitted) and local-map MSE (predicted occupancy probability vs the 0/1 ground truth),
beside the MSE of the drive's own mean map (each cell's mean over the answered scans' ground
truths, the baseline `pact eval` reports): a drive along an outer wall has a different map MSE
than the held-out episodes, and the mean map says how hard its maps were.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from clients.client import PactClient
from clients.stats import summarize_ms
from server.transport import ZenohOptions
from sim.labels import LABEL_OCCUPIED, known, known_mse

# Time the robot keeps for itself each tick (stepping the simulator, publishing).
STEP_MARGIN_S = 0.004


@dataclass
class Episode:
    """One start-to-end drive: ground truth and what the server said about it, by sequence number."""

    start_seq: int
    truth: dict[int, np.ndarray] = field(default_factory=dict)  # seq -> (x, y, theta) at the scan
    maps: dict[int, np.ndarray] = field(default_factory=dict)  # seq -> uint8 [64, 64] ground truth
    odometry: dict[int, tuple[float, float, float]] = field(default_factory=dict)
    predicted_maps: dict[int, np.ndarray] = field(default_factory=dict)
    end: str = "running"  # crashed | goal | running (time ran out)
    goal: tuple[float, float] = (0.0, 0.0)


@dataclass
class DriveReport:
    steps: int
    seconds: float
    metres: float
    crashes: int
    goals: int
    late_actions: int
    e2e_ms: dict
    ate_m: float | None
    map_mse: float | None
    map_mse_mean_map: float | None
    episodes: list[Episode]

    def metrics(self) -> dict:
        """The JSON-ready numbers (no trajectories)."""
        return {
            "steps": self.steps,
            "seconds": round(self.seconds, 2),
            "metres_driven": round(self.metres, 2),
            "crashes": self.crashes,
            "goals_reached": self.goals,
            "late_actions": self.late_actions,
            "late_fraction": round(self.late_actions / max(self.steps, 1), 4),
            "e2e_ms": self.e2e_ms,
            "odometry_ate_m": None if self.ate_m is None else round(self.ate_m, 4),
            "map_mse": None if self.map_mse is None else round(self.map_mse, 5),
            "map_mse_mean_map": None if self.map_mse_mean_map is None else round(self.map_mse_mean_map, 5),
            "episodes": len(self.episodes),
        }


class SimRobot:
    """The simulator plus a PactClient; :meth:`drive` runs the closed loop in real time."""

    def __init__(
        self,
        map_source: str = "procedural",
        *,
        robot_id: str = "sim-robot",
        options: ZenohOptions | None = None,
        rate_hz: float = 13.0,
        seed: int = 0,
        speed: float = 2.5,
        keep_maps_every: int = 1,
    ):
        from sim.simulator import Simulator, load_map

        self.rate_hz = rate_hz
        self.sim = Simulator(load_map(map_source, seed), speed=speed, dt=1.0 / rate_hz, seed=seed)
        self.client = PactClient(robot_id, options, keep=1 << 16)
        self.keep_maps_every = keep_maps_every

    def close(self) -> None:
        self.client.close()

    def __enter__(self) -> SimRobot:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _new_episode(self, seq: int) -> Episode:
        pose = self.sim.reset()
        self.client.reset(tuple(float(p) for p in pose), forget=False)  # carried by the next scan
        return Episode(start_seq=seq, goal=(float(self.sim.goal[0]), float(self.sim.goal[1])))

    def drive(self, duration_s: float, on_step: Callable[[int, float, bool], None] | None = None) -> DriveReport:
        """Drive for ``duration_s`` of wall time; ``on_step(seq, e2e_ms_or_nan, late)`` per tick."""
        period = 1.0 / self.rate_hz
        episodes = [self._new_episode(0)]
        applied = 0.0
        latencies: list[float] = []
        metres = 0.0
        crashes = goals = late = seq = 0
        t_start = time.perf_counter()
        next_tick = t_start
        while next_tick - t_start < duration_s:
            episode = episodes[-1]
            ranges = self.sim.scan()
            episode.truth[seq] = self.sim.pose.copy()
            if seq % self.keep_maps_every == 0:
                episode.maps[seq] = self.sim.local_map()
            sent = self.client.publish_scan(seq, ranges, applied)
            deadline = next_tick + period - STEP_MARGIN_S
            reply = self.client.wait("action", seq, max(0.0, deadline - time.perf_counter()))
            if reply is not None:
                steering = float(reply.message.action[0])
                latencies.append((reply.received_ns - sent) / 1e6)
            else:
                late += 1
                newest = self.client.latest("action")
                steering = float(newest.message.action[0]) if newest is not None else applied
            before = self.sim.pose[:2].copy()
            result = self.sim.step(steering)
            metres += float(np.hypot(*(result.pose[:2] - before)))
            applied = self.sim.steering  # what the car really did (after the steering clamp)
            if on_step is not None:
                on_step(seq, latencies[-1] if reply is not None else math.nan, reply is None)
            seq += 1
            if result.crashed or result.reached_goal:
                episode.end = "crashed" if result.crashed else "goal"
                crashes += result.crashed
                goals += result.reached_goal
                episodes.append(self._new_episode(seq))
                applied = 0.0
            next_tick += period
            pause = next_tick - time.perf_counter()
            if pause > 0:
                time.sleep(pause)
            else:  # fell behind (a slow step): do not try to catch up with a burst of scans
                next_tick = time.perf_counter()
        seconds = time.perf_counter() - t_start
        time.sleep(0.2)  # the last pose and map replies are still in flight
        attach_replies(self.client, episodes)
        return DriveReport(
            steps=seq,
            seconds=seconds,
            metres=metres,
            crashes=crashes,
            goals=goals,
            late_actions=late,
            e2e_ms=summarize_ms(latencies),
            ate_m=odometry_ate(episodes),
            map_mse=map_mse(episodes),
            map_mse_mean_map=mean_map_mse(episodes),
            episodes=episodes,
        )


def attach_replies(client: PactClient, episodes: list[Episode]) -> None:
    """File the pose and map replies the client kept into each episode, by sequence number."""
    poses = client.replies("pose")
    maps = client.replies("map")
    for e in episodes:
        for s in e.truth:
            if s in poses:
                p = poses[s].message
                e.odometry[s] = (p.x, p.y, p.theta)
            if s in maps and s in e.maps:
                e.predicted_maps[s] = np.asarray(maps[s].message.occupancy)


def odometry_ate(episodes: list[Episode]) -> float | None:
    """RMSE (m) of integrated odometry position against ground truth, over every answered scan."""
    errors = [
        np.hypot(e.odometry[s][0] - e.truth[s][0], e.odometry[s][1] - e.truth[s][1])
        for e in episodes
        for s in e.odometry
    ]
    return float(np.sqrt(np.mean(np.square(errors)))) if errors else None


def zero_motion_ate(episodes: list[Episode]) -> float | None:
    """The baseline for :func:`odometry_ate`: integrating zero motion (every answered scan's
    estimate is its episode's first pose)."""
    errors = [
        np.hypot(e.truth[s][0] - e.truth[e.start_seq][0], e.truth[s][1] - e.truth[e.start_seq][1])
        for e in episodes
        for s in e.odometry
    ]
    return float(np.sqrt(np.mean(np.square(errors)))) if errors else None


def map_mse(episodes: list[Episode]) -> float | None:
    """Mean squared error of predicted occupancy probability (percent / 100) vs the truth, over
    the known cells of each answered scan's labels (``sim.localmap``)."""
    errors = [known_mse(e.predicted_maps[s] / 100.0, e.maps[s]) for e in episodes for s in e.predicted_maps]
    errors = [v for v in errors if not math.isnan(v)]
    return float(np.mean(errors)) if errors else None


def mean_map_mse(episodes: list[Episode]) -> float | None:
    """The trivial baseline for :func:`map_mse`: the MSE of predicting every answered scan's map as
    the per-cell mean of all their known labels."""
    truth = [e.maps[s] for e in episodes for s in e.predicted_maps]
    if not truth:
        return None
    labels = np.stack(truth)
    seen, occupied = known(labels), labels == LABEL_OCCUPIED
    mean_map = (occupied & seen).sum(axis=0) / np.maximum(seen.sum(axis=0), 1)
    errors = [known_mse(mean_map, label) for label in labels]
    errors = [v for v in errors if not math.isnan(v)]
    return float(np.mean(errors)) if errors else None
