"""What every robot sent and every head published, and which published outputs were wrong.

The chaos test (loadtests/chaos.py) files each scan a robot sends (robot, the life of the robot
it belongs to, seq, stamp, sent time) and every action, pose and map any head publishes, as it
arrives, from a subscriber on every robot's outputs. An output is **wrong** when it:

- ``foreign``: carries another robot's id than the key it came on, or answers a robot that is
  not in the fleet (a garbage sender must get no output);
- ``unknown``: answers a (seq, stamp) pair that robot never sent: an invented or mixed-up scan;
- ``stale``: answers a scan from the robot's previous life and arrives after it restarted
  (its sequence numbers start over, so a consumer would take it for an answer to a new scan);
- ``doubled``: is the second output of its kind for the same scan (two replicas both serving).

Late outputs are not wrong, they are deadline misses, counted per robot from the actions.
"""

from __future__ import annotations

import threading
from collections import Counter
from dataclasses import dataclass, field

WRONG_KINDS = ("foreign", "unknown", "stale", "doubled")


@dataclass(frozen=True)
class Sent:
    robot: str
    life: int
    seq: int
    stamp_ns: int
    sent_ns: int


@dataclass(frozen=True)
class Output:
    topic: str  # action | pose | map
    key_robot: str  # the robot chunk of the key it came on
    robot: str  # the robot id inside the message
    seq: int
    stamp_ns: int
    replica: str
    received_ns: int
    pose: tuple[float, float, float] | None = None
    action: tuple[float, ...] | None = None


@dataclass
class Ledger:
    """Filled from the fleet's thread (sent) and Zenoh's threads (outputs); read after a phase."""

    robots: set[str]
    lock: threading.Lock = field(default_factory=threading.Lock)
    sent: dict[tuple[str, int], Sent] = field(default_factory=dict)  # (robot, stamp_ns) -> scan
    outputs: list[Output] = field(default_factory=list)
    restarts: dict[str, list[tuple[int, int]]] = field(default_factory=dict)  # robot -> [(time_ns, new life)]

    def file_sent(self, scan: Sent) -> None:
        with self.lock:
            self.sent[scan.robot, scan.stamp_ns] = scan

    def file_output(self, out: Output) -> None:
        with self.lock:
            self.outputs.append(out)

    def file_restart(self, robot: str, time_ns: int, life: int) -> None:
        with self.lock:
            self.restarts.setdefault(robot, []).append((time_ns, life))

    def life_at(self, robot: str, time_ns: int) -> int:
        """The robot's life at ``time_ns`` (0 before its first restart)."""
        life = 0
        for when, new_life in self.restarts.get(robot, []):
            if when <= time_ns:
                life = new_life
        return life

    def wrong(self, since_ns: int = 0, until_ns: int | None = None) -> Counter:
        """Wrong outputs received in [since_ns, until_ns), by kind (every kind present, maybe 0)."""
        with self.lock:
            outputs = [
                o for o in self.outputs if o.received_ns >= since_ns and (until_ns is None or o.received_ns < until_ns)
            ]
            sent = dict(self.sent)
            seen_before = {(o.topic, o.key_robot, o.stamp_ns) for o in self.outputs if o.received_ns < since_ns}
        counts: Counter = Counter(dict.fromkeys(WRONG_KINDS, 0))
        seen: set[tuple[str, str, int]] = set(seen_before)
        for o in outputs:
            scan = sent.get((o.key_robot, o.stamp_ns))
            if o.robot != o.key_robot or o.key_robot not in self.robots:
                counts["foreign"] += 1
            elif scan is None or scan.seq != o.seq:
                counts["unknown"] += 1
            elif scan.life < self.life_at(o.key_robot, o.received_ns):
                counts["stale"] += 1
            elif (o.topic, o.key_robot, o.stamp_ns) in seen:
                counts["doubled"] += 1
            seen.add((o.topic, o.key_robot, o.stamp_ns))
        return counts

    def answers(self, topic: str) -> dict[tuple[str, int], int]:
        """(robot, stamp_ns) -> when the first ``topic`` output for that scan arrived."""
        first: dict[tuple[str, int], int] = {}
        with self.lock:
            for o in self.outputs:
                if o.topic == topic:
                    key = (o.key_robot, o.stamp_ns)
                    first[key] = min(first.get(key, o.received_ns), o.received_ns)
        return first

    def scans(self, robot: str, since_ns: int, until_ns: int) -> list[Sent]:
        """The robot's scans sent in [since_ns, until_ns), in order."""
        with self.lock:
            mine = [s for s in self.sent.values() if s.robot == robot and since_ns <= s.sent_ns < until_ns]
        return sorted(mine, key=lambda s: s.sent_ns)

    def of(self, topic: str, robot: str, since_ns: int, until_ns: int) -> list[Output]:
        """The robot's ``topic`` outputs received in [since_ns, until_ns), in arrival order."""
        with self.lock:
            mine = [
                o
                for o in self.outputs
                if o.topic == topic and o.key_robot == robot and since_ns <= o.received_ns < until_ns
            ]
        return sorted(mine, key=lambda o: o.received_ns)
