"""When the base must stop: the bridge's fail-safe, as a small state machine with no ROS in it.

The robot is driving on served actions. It must stop when an action does not come within the
budget after its scan (the backbone died, the stack is restarting, the network dropped) and when
nothing comes at all for ``command_timeout_s`` (the LiDAR went quiet, so no scan asks for an
action). It drives again by itself as soon as an action arrives in time.
"""

from __future__ import annotations

import threading
from collections import deque


class FailSafe:
    """Feed it every scan sent and every action received; ask it whether to stop.

    Times are nanoseconds of one monotonic clock. Thread-safe: scans arrive on the ROS executor's
    thread, actions on Zenoh's.
    """

    def __init__(self, budget_s: float, command_timeout_s: float, start_ns: int):
        self.budget_ns = int(budget_s * 1e9)
        self.timeout_ns = int(command_timeout_s * 1e9)
        self._lock = threading.Lock()
        self._pending: deque[tuple[int, int]] = deque()  # (seq, sent) of scans not answered yet
        self._last_action_ns = start_ns  # a bridge that never gets an action stops the base too
        self._last_seq = -1
        self.stopped = False

    def scan_sent(self, seq: int, now_ns: int) -> None:
        with self._lock:
            self._pending.append((seq, now_ns))
            while len(self._pending) > 1000:  # a long outage: the oldest unanswered scan decides
                self._pending.popleft()

    def forget_pending(self) -> None:
        """Sequence numbers restart (a new trajectory): old scans will never be answered."""
        with self._lock:
            self._pending.clear()
            self._last_seq = -1

    def action(self, seq: int, now_ns: int) -> bool:
        """An action for scan ``seq`` arrived; True when it is the newest one and the robot may
        act on it (an older action arriving after a newer one is not a command any more)."""
        with self._lock:
            if seq <= self._last_seq:
                return False
            self._last_seq = seq
            self._last_action_ns = now_ns
            while self._pending and self._pending[0][0] <= seq:
                self._pending.popleft()
            return not self._overdue(now_ns)

    def next_deadline_ns(self) -> int:
        """When the robot must stop if no action comes first (it may be in the past)."""
        with self._lock:
            silent = self._last_action_ns + self.timeout_ns
            return min(silent, self._pending[0][1] + self.budget_ns) if self._pending else silent

    def must_stop(self, now_ns: int) -> bool:
        with self._lock:
            return self._overdue(now_ns)

    def _overdue(self, now_ns: int) -> bool:
        late_scan = bool(self._pending) and now_ns - self._pending[0][1] > self.budget_ns
        silent = now_ns - self._last_action_ns > self.timeout_ns
        return late_scan or silent
