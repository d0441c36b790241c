"""The serving stages, measured by the process that finishes them and reported to the monitor.

Every robot-step's messages carry stage stamps (``server.protocol``). The backbone measures its
stages when it publishes an embedding; a head measures the embedding's trip to it, its own
compute and the end-to-end time (the robot's ``scan_sent`` to the output leaving the head) when
it publishes an output. A ``StageRecorder`` collects them and hands out one
``StageReport`` every ``REPORT_EVERY_S`` for ``pact/monitor/stages/<process>``: the monitor
then costs one delivery per process per report, not one per robot-step and stage.

The last hop, head to robot, is not in these numbers: only the robot sees it (the load test
and ``pact robot`` measure it from their own receive times, docs/server.md).
"""

from __future__ import annotations

from collections import defaultdict, deque
from typing import Any

import numpy as np

from server import protocol as p

REPORT_EVERY_S = 0.25  # how often each process sends what it measured
PERIOD_STEPS = 16  # a robot's scan period is the median over this many of its newest steps
PERIOD_FORGET_NS = 60_000_000_000  # a robot silent this long is a new sensor when it returns

# (stage, stamp where it starts, stamp where it ends): the backbone's stages
BACKBONE_STAGES = (
    ("transport_in", p.STAMP_SCAN_SENT, p.STAMP_BB_RECV),
    ("queue", p.STAMP_BB_RECV, p.STAMP_BB_BATCH),
    ("tokenize", p.STAMP_BB_BATCH, p.STAMP_BB_TOKENIZED),
    ("wait_trunk", p.STAMP_BB_TOKENIZED, p.STAMP_BB_TRUNK_START),
    ("trunk", p.STAMP_BB_TRUNK_START, p.STAMP_BB_TRUNK),
    ("publish", p.STAMP_BB_TRUNK, p.STAMP_BB_PUB),
)


def backbone_stages(stamps: dict[str, int]) -> list[tuple[str, float]]:
    """The backbone's stages (ms) of one embedding; a stage whose start the sender did not stamp
    (0 or missing: a robot that sends no ``sent_ns``) is left out."""
    return [
        (stage, (stamps[end] - stamps[start]) / 1e6)
        for stage, start, end in BACKBONE_STAGES
        if stamps.get(start, 0) > 0 and end in stamps
    ]


def head_stages(head: str, stamps: dict[str, int]) -> list[tuple[str, float]]:
    """``to_<head>`` (backbone publish -> head receive), ``<head>`` (its compute) and
    ``e2e_<head>`` (scan sent -> output published), in ms, of one output."""
    recv, done, pub = (p.head_stamp(head, event) for event in p.HEAD_STAMP_EVENTS)
    out = []
    if p.STAMP_BB_PUB in stamps and recv in stamps and done in stamps:
        out += [
            (f"to_{head}", (stamps[recv] - stamps[p.STAMP_BB_PUB]) / 1e6),
            (head, (stamps[done] - stamps[recv]) / 1e6),
        ]
    if stamps.get(p.STAMP_SCAN_SENT, 0) > 0 and pub in stamps:
        out.append((f"e2e_{head}", (stamps[pub] - stamps[p.STAMP_SCAN_SENT]) / 1e6))
    return out


class ScanPeriod:
    """A robot's scan period from its sensor stamps: the median over its last ``PERIOD_STEPS``
    steps of (stamp difference / seq difference), so the scans the backbone skipped or dropped
    do not stretch it and the network's jitter does not enter it (sensor time, not arrival)."""

    def __init__(self) -> None:
        self.last: tuple[int, int] | None = None  # (seq, stamp_ns) of the newest step seen
        self.intervals: deque[float] = deque(maxlen=PERIOD_STEPS)  # ms per step
        self.seen_ns = 0  # when the newest step was added (this host's clock)

    def add(self, seq: int, stamp_ns: int) -> None:
        self.seen_ns = p.now_ns()
        if self.last is not None and seq > self.last[0] and stamp_ns > self.last[1]:
            self.intervals.append((stamp_ns - self.last[1]) / 1e6 / (seq - self.last[0]))
        elif self.last is not None and seq <= self.last[0]:  # restarted: a new sensor, perhaps
            self.intervals.clear()
        self.last = (seq, stamp_ns)

    @property
    def ms(self) -> float | None:
        return float(np.median(self.intervals)) if self.intervals else None


class StageRecorder:
    """What one process measured since its last report (one thread records and reports)."""

    def __init__(self, role: str, process: str, every_s: float = REPORT_EVERY_S):
        self.role, self.process = role, process
        self.every_ns = int(every_s * 1e9)
        self.next_ns = p.now_ns() + self.every_ns
        self.periods: dict[str, ScanPeriod] = {}  # backbone: each robot's, kept across reports
        self._clear()

    def _clear(self) -> None:
        self.samples: defaultdict[str, defaultdict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
        self.steps: defaultdict[str, list[int]] = defaultdict(list)
        self.dropped: dict[str, int] = {}
        self.batch_sizes: list[int] = []

    def embedding(self, e: p.Embedding) -> None:
        """A published embedding: its backbone stages, the steps it served (its newest and the
        ones it caught up on) and the robot's drop total."""
        stages = self.samples[e.robot]
        for stage, ms in backbone_stages(e.stamps):
            stages[stage].append(ms)
        self.steps[e.robot] += [e.stamps[p.STAMP_BB_PUB]] * (1 + e.skipped)
        self.dropped[e.robot] = e.dropped
        self.batch_sizes.append(e.batch_size)
        self.periods.setdefault(e.robot, ScanPeriod()).add(e.seq, e.stamp_ns)

    def output(self, head: str, out: p.HeadOutput) -> None:
        """A published head output: its head stages."""
        stages = self.samples[out.robot]
        for stage, ms in head_stages(head, out.stamps):
            stages[stage].append(ms)

    def report(self, now_ns: int) -> p.StageReport | None:
        """:meth:`take` once ``REPORT_EVERY_S`` has passed since the last report, else None."""
        if now_ns < self.next_ns:
            return None
        self.next_ns = now_ns + self.every_ns
        return self.take(now_ns)

    def take(self, now_ns: int) -> p.StageReport | None:
        """Everything measured since the last report (None when nothing was), and start afresh."""
        robots = {
            robot: p.RobotStages(
                stages={k: np.asarray(v, np.float32) for k, v in self.samples.get(robot, {}).items()},
                steps_ns=np.asarray(self.steps.get(robot, []), np.int64),
                dropped=self.dropped.get(robot),
                period_ms=self.periods[robot].ms if robot in self.periods else None,
            )
            for robot in {*self.samples, *self.steps}
        }
        sizes = np.asarray(self.batch_sizes, np.int32)
        self._clear()
        for robot in [r for r, period in self.periods.items() if now_ns - period.seen_ns > PERIOD_FORGET_NS]:
            del self.periods[robot]  # robot ids come and go: the dict must not grow
        if not robots:
            return None
        return p.StageReport(self.role, self.process, now_ns, robots, sizes)


def publish_stages(session: Any, recorder: StageRecorder, now_ns: int) -> None:
    """Put the recorder's report, if one is due, where the monitor hears it (a plain put)."""
    report = recorder.report(now_ns)
    if report is not None:
        session.put(p.stages_key(recorder.process), p.encode_stage_report(report))
