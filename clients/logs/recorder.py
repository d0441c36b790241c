"""``pact data record`` and ``pact robot sim --record``: any served robot's traffic into MCAP.

Each message is stamped with the scan it belongs to (``stamp_ns``, the robot's clock), so a
scan, its action, pose and map line up in Foxglove; the per-stage latency of each action goes on
``/latency``. One robot's log has plain topics (``/scan``); a log of several has ``/<robot>/scan``.
"""

from __future__ import annotations

import threading
from pathlib import Path

from clients.logs.mcaplog import McapLog
from clients.logs.traffic import Follower, Message, stage_latency_ms
from server.transport import ZenohOptions
from sim.sensor import BeamLayout


class Recorder:
    """``with Recorder(out, ["robot1"], options): ...``: records until closed."""

    def __init__(self, out: str | Path, robots: list[str] | None, options: ZenohOptions):
        self.log = McapLog(out)
        self.single = robots is not None and len(robots) == 1
        self.lock = threading.Lock()
        self.follower = Follower(self._write, robots, options)

    def _write(self, m: Message) -> None:
        robot, v = ("" if self.single else m.robot), m.value
        with self.lock:
            if m.topic == "scan":
                layout = BeamLayout(v.num_beams, v.angle_min, v.angle_increment, v.range_min, v.range_max)
                self.log.scan(v.stamp_ns, v.ranges, layout, robot)
            elif m.topic == "action":
                self.log.action(v.stamp_ns, float(v.action[0]), robot=robot)
                self.log.latency(v.stamp_ns, stage_latency_ms(v.stamps), robot)
            elif m.topic == "pose":
                self.log.pose(v.stamp_ns, v.x, v.y, v.theta, robot=robot)
            else:
                self.log.local_map(v.stamp_ns, v.occupancy, v.extent_m, robot)

    @property
    def counts(self) -> dict[str, int]:
        return dict(self.log.counts)

    def close(self) -> Path:
        self.follower.close()
        with self.lock:
            return self.log.close()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, kind, exc, tb) -> None:
        if kind is None:
            self.close()
        else:
            self.follower.close()
            self.log.abort()
