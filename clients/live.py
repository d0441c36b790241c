"""A live status line for a driving robot: its own latencies and the monitor's budget verdict."""

from __future__ import annotations

import math
from collections import deque

from rich.console import Console
from rich.live import Live
from rich.text import Text

from clients.client import PactClient
from clients.stats import summarize_ms


class LiveLine:
    """``with LiveLine(client, rate) as live: robot.drive(..., on_step=live.step)``."""

    def __init__(self, client: PactClient, rate_hz: float, console: Console | None = None):
        self.client = client
        self.budget_ms = 1000.0 / rate_hz
        self.recent: deque[float] = deque(maxlen=200)
        self.steps = self.late = 0
        self.live = Live(Text("waiting for the first scan ..."), console=console, refresh_per_second=4, transient=False)
        client.follow_status()

    def __enter__(self) -> LiveLine:
        self.live.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.live.update(self.render())
        self.live.__exit__(*exc)
        if not self.live.console.is_terminal:
            self.live.console.line()  # the final line is printed without a newline off a terminal

    def step(self, seq: int, e2e_ms: float, late: bool) -> None:
        self.steps += 1
        self.late += late
        if not math.isnan(e2e_ms):
            self.recent.append(e2e_ms)
        if seq % 3 == 0:
            self.live.update(self.render())

    def render(self) -> Text:
        s = summarize_ms(self.recent)
        ok = s["p99"] is not None and s["p99"] <= self.budget_ms
        line = Text()
        line.append(f"step {self.steps:5d}  ")
        line.append(f"e2e p50 {s['p50'] or 0:6.2f} ms  p99 {s['p99'] or 0:6.2f} ms  ")
        line.append(f"late {self.late}  ", style="red" if self.late else "")
        line.append("WITHIN BUDGET" if ok else "OVER BUDGET", style="bold green" if ok else "bold red")
        line.append(f" ({self.budget_ms:.1f} ms)")
        mine = self.client.robot_status()
        if mine is not None:
            p99 = (mine.get("stages") or {}).get("e2e_policy", {}).get("p99")
            line.append(f"  | monitor: rate {float(mine.get('rate_hz', 0)):.1f} Hz, misses {mine.get('misses')}")
            if p99 is not None:
                line.append(f", p99 {float(p99):.1f} ms")
        # Active alerts are "robot:kind" strings (server/monitor.py).
        mine_alerts = [
            a for a in (self.client.status or {}).get("alerts") or [] if str(a).startswith(f"{self.client.robot_id}:")
        ]
        if mine_alerts:
            line.append(f"  ALERT {', '.join(str(a).split(':', 1)[1] for a in mine_alerts)}", style="bold yellow")
        return line
