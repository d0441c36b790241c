"""Stage reports: every backbone and head process -> the monitor on ``pact/monitor/stages/<process>``.

Each serving process measures the stages it passes from the stamps its messages carry
(``server/stages.py``) and sends what it measured since its last report, a few times a second:
per robot, every stage's latencies in milliseconds and, from the backbone, when each robot-step
it served was published, the robot's drop total and its scan period (the monitor's budget).
Samples, not summaries, so the monitor's percentiles over its window are exact; one message per
process per report instead of one delivery per robot-step and stage.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from server.protocol.codec import MAX_PREDICT_BYTES, ProtocolError, get_field, pack, unpack
from server.protocol.keys import check_robot_id


@dataclass
class RobotStages:
    """One robot's measurements in one report."""

    stages: dict[str, np.ndarray] = field(default_factory=dict)  # stage -> float32 ms, as measured
    steps_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # backbone: each step served, when
    dropped: int | None = None  # backbone: this robot's scans dropped unserved since it started
    period_ms: float | None = None  # backbone: the robot's scan period, from its sensor stamps


@dataclass
class StageReport:
    role: str  # backbone, head
    process: str  # its liveliness instance id
    sent_ns: int
    robots: dict[str, RobotStages]
    # backbone: for each embedding it published, how many robots shared its trunk call
    batch_sizes: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))


def _array(raw: object, dtype: str, what: str) -> np.ndarray:
    size = np.dtype(dtype).itemsize
    if not isinstance(raw, bytes) or len(raw) % size:
        raise ProtocolError("bad_shape", f"{what} must be {dtype} bytes (a multiple of {size})")
    return np.frombuffer(raw, dtype=dtype)


def encode_stage_report(r: StageReport) -> bytes:
    robots = {}
    for robot, s in r.robots.items():
        entry: dict = {"stages": {k: np.asarray(v, "<f4").tobytes() for k, v in s.stages.items()}}
        if s.steps_ns.size:
            entry["steps_ns"] = np.asarray(s.steps_ns, "<i8").tobytes()
        if s.dropped is not None:
            entry["dropped"] = int(s.dropped)
        if s.period_ms is not None:
            entry["period_ms"] = float(s.period_ms)
        robots[robot] = entry
    return pack(
        {
            "role": r.role,
            "process": r.process,
            "sent_ns": int(r.sent_ns),
            "robots": robots,
            "batch_sizes": np.asarray(r.batch_sizes, "<i4").tobytes(),
        }
    )


def decode_stage_report(payload: bytes) -> StageReport:
    what = "stage report"
    m = unpack(payload, MAX_PREDICT_BYTES, what)
    robots = {}
    for robot, entry in get_field(m, "robots", dict, what).items():
        check_robot_id(robot)
        if not isinstance(entry, dict) or not isinstance(entry.get("stages", {}), dict):
            raise ProtocolError("bad_field", f"{what}: robot {robot!r} needs a map of stages")
        stages = {str(k): _array(v, "<f4", f"{what} stage {k!r}") for k, v in entry.get("stages", {}).items()}
        steps = _array(entry.get("steps_ns", b""), "<i8", f"{what} steps_ns")
        dropped = entry.get("dropped")
        if dropped is not None and not (isinstance(dropped, int) and dropped >= 0):
            raise ProtocolError("bad_field", f"{what}: 'dropped' must be an int >= 0, got {dropped!r}")
        period = entry.get("period_ms")
        if period is not None and not (isinstance(period, float | int) and 0 < period < 1e6):
            raise ProtocolError("bad_field", f"{what}: 'period_ms' must be a number of ms > 0, got {period!r}")
        robots[robot] = RobotStages(stages, steps, dropped, None if period is None else float(period))
    return StageReport(
        role=get_field(m, "role", str, what),
        process=get_field(m, "process", str, what),
        sent_ns=get_field(m, "sent_ns", int, what),
        robots=robots,
        batch_sizes=_array(m.get("batch_sizes", b""), "<i4", f"{what} batch_sizes"),
    )
