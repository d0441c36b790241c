"""Per-robot rate accounting: what keeps one robot's flood or garbage from costing the others.

Every robot's messages pass its own token bucket before any decoding: a robot may publish at up
to ``rate_hz`` on average with bursts of ``burst``; beyond that its messages are rejected
(``rate_limited``) for the price of a dictionary lookup, so a robot sending at ten times its
rate, or garbage at 1 kHz, gets only its fair share of the tokenizer and the trunk. Error
replies are limited the same way (a robot within its rate gets a reason for every bad message, a
robot sending garbage at 1 kHz gets as many reasons a second as the rate, not one Zenoh put per
message), while every rejection is still counted.

Buckets of robots not heard from for ``idle_s`` are dropped, so senders inventing new ids do not
grow the table without bound.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class TokenBucket:
    """``rate`` tokens per second up to ``burst``; :meth:`take` spends one if there is one."""

    rate: float
    burst: float
    tokens: float = field(init=False)
    last_ns: int = 0

    def __post_init__(self) -> None:
        self.tokens = self.burst

    def take(self, now_ns: int) -> bool:
        if self.last_ns:
            self.tokens = min(self.burst, self.tokens + (now_ns - self.last_ns) * 1e-9 * self.rate)
        self.last_ns = now_ns
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


class Admission:
    """One bucket per robot id (``rate_hz`` 0: admit everything)."""

    def __init__(self, rate_hz: float, burst: float, idle_s: float = 10.0):
        self.rate_hz, self.burst, self.idle_ns = rate_hz, burst, int(idle_s * 1e9)
        self.buckets: dict[str, TokenBucket] = {}

    def admit(self, robot: str, now_ns: int) -> bool:
        if self.rate_hz <= 0:
            return True
        bucket = self.buckets.get(robot)
        if bucket is None:
            bucket = self.buckets[robot] = TokenBucket(self.rate_hz, self.burst)
        return bucket.take(now_ns)

    def forget_idle(self, now_ns: int) -> None:
        for robot in [r for r, b in self.buckets.items() if now_ns - b.last_ns > self.idle_ns]:
            del self.buckets[robot]
