"""Replay a recorded dataset to the server at its native rate, as the robot that recorded it.

Each episode starts with a session reset (odometry at the recorded start pose), then its scans
go out on the recorded clock (``time``), each carrying the action recorded after the previous
scan. The answers are compared with the recording: action MAE against the expert's steering,
odometry ATE against the recorded poses, local-map MSE against the recorded ground truth, and
the end-to-end latency of each action.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from clients.client import PactClient
from clients.robot import Episode, map_mse, mean_map_mse, odometry_ate, zero_motion_ate
from clients.stats import summarize_ms
from server.transport import ZenohOptions

MODEL_QUERY_S = 2.0  # a backbone that is up answers at once; without an answer the log goes out as recorded


@dataclass
class ReplayReport:
    episodes: int
    scans: int
    answered: int
    e2e_ms: dict
    action_mae: float | None
    ate_m: float | None
    ate_zero_motion_m: float | None
    map_mse: float | None
    map_mse_mean_map: float | None

    def metrics(self) -> dict:
        r = lambda v, n: None if v is None else round(v, n)  # noqa: E731
        return {
            "episodes": self.episodes,
            "scans": self.scans,
            "answered": self.answered,
            "e2e_ms": self.e2e_ms,
            "action_mae_rad": r(self.action_mae, 5),
            "odometry_ate_m": r(self.ate_m, 4),
            "odometry_ate_zero_motion_m": r(self.ate_zero_motion_m, 4),
            "map_mse": r(self.map_mse, 5),
            "map_mse_mean_map": r(self.map_mse_mean_map, 5),
        }


def replay(
    dataset_path: str,
    *,
    robot_id: str = "replay",
    options: ZenohOptions | None = None,
    split: str | None = "test",
    max_episodes: int | None = None,
    speed: float = 1.0,
    on_scan: Callable[[int], None] | None = None,
) -> ReplayReport:
    """Publish the episodes of ``split`` (all when None) at ``speed`` x their recorded rate, as
    the recording's scanner (its own beam layout: the backbone resamples it onto the model's)."""
    from sim.dataset import foreign_commands, open_dataset, records_actions
    from sim.sensor import BeamLayout

    dataset = open_dataset(dataset_path)
    names = dataset.episode_names(split)[:max_episodes]
    if not names:
        raise ValueError(f"{dataset_path} has no episodes in split {split or 'all'!r}")
    latencies: list[float] = []
    action_errors: list[float] = []
    episodes: list[Episode] = []
    seq = 0
    geometry = BeamLayout.from_config(dataset.sensor)
    with_actions = records_actions(dataset.meta)
    with PactClient(robot_id, options, keep=1 << 17, geometry=geometry) as client:
        # A log commanded otherwise than the served model acts (a diff-drive robot's (v, omega) to a
        # steering model) or with none recorded goes out as none sent: it is served odometry and map.
        served = client.served_config(MODEL_QUERY_S)
        if served is not None:
            with_actions = foreign_commands(dataset.meta, int(served.get("action_dim", 1))) is None
        for name in names:
            recorded = dataset.load(name)
            episode = Episode(start_seq=seq)
            episodes.append(episode)
            client.reset(tuple(float(p) for p in recorded.pose[0]), forget=False)
            sent_ns: dict[int, int] = {}
            t0 = time.perf_counter()
            for t in range(len(recorded)):
                pause = t0 + float(recorded.time[t] - recorded.time[0]) / speed - time.perf_counter()
                if pause > 0:
                    time.sleep(pause)
                applied = (
                    None if not with_actions else recorded.action[t - 1] if t > 0 else np.zeros_like(recorded.action[0])
                )
                sent_ns[seq] = client.publish_scan(seq, recorded.ranges[t], applied)
                episode.truth[seq] = np.asarray(recorded.pose[t], dtype=np.float64)
                if recorded.local_map is not None:  # an imported log may have no map labels
                    episode.maps[seq] = np.asarray(recorded.local_map[t])
                if on_scan is not None:
                    on_scan(seq)
                seq += 1
            time.sleep(0.3)  # answers to the last scans
            actions, poses, maps = (client.replies(topic) for topic in ("action", "pose", "map"))
            for s, sent in sent_ns.items():
                if s in actions:
                    latencies.append((actions[s].received_ns - sent) / 1e6)
                    if with_actions:  # else there is nothing to score the policy against
                        expert = float(recorded.action[s - episode.start_seq][0])
                        action_errors.append(abs(float(actions[s].message.action[0]) - expert))
                if s in poses:
                    p = poses[s].message
                    episode.odometry[s] = (p.x, p.y, p.theta)
                if s in maps and s in episode.maps:
                    episode.predicted_maps[s] = np.asarray(maps[s].message.occupancy)
            episode.end = recorded.status
    return ReplayReport(
        episodes=len(names),
        scans=seq,
        answered=len(latencies),
        e2e_ms=summarize_ms(latencies),
        action_mae=float(np.mean(action_errors)) if action_errors else None,
        ate_m=odometry_ate(episodes),
        ate_zero_motion_m=zero_motion_ate(episodes),
        map_mse=map_mse(episodes),
        map_mse_mean_map=mean_map_mse(episodes),
    )
