"""Latency-budget monitor: follows each scan through the serving stages and checks the budget.

It subscribes to every robot's embeddings (input rate, backbone stages, batch sizes, drops),
head outputs (head stages, delivery) and errors, and computes per robot and per stage
p50/p95/p99 over a sliding window. Stages come from the ``stamps`` each message carries
(``server.protocol``): ``queue`` = bb_batch - bb_recv, ``tokenize``, ``wait_trunk`` (tokens
ready, trunk busy), ``trunk``, ``publish``,
``to_head`` = <head>_recv - bb_pub, ``<head>`` = its compute, ``deliver`` = arrival here -
<head>_pub, ``e2e_<head>`` = arrival here - scan_sent. Arrival at the monitor stands in for
arrival at the robot, exact when both are on one host; ``e2e`` also assumes the robot's clock
is this host's clock. A deadline miss is an ``e2e_policy`` over the budget (1/rate).

It does not subscribe to the robots' scans: the rate and counts of scans that reached the model
come with the embeddings, and a robot flooding or spraying garbage must cost the monitor no more
than it costs the backbone, which drops the excess before decoding (server/admission.py).

Every second it publishes ``pact/monitor/status``; when a robot's e2e p99 exceeds the budget
or its input rate falls below ``rate_alert_fraction`` of the nominal rate it logs a warning and
publishes an alert on ``pact/monitor/alert``. Prometheus metrics are served over HTTP
(:mod:`server.metrics`): stage latency histograms, per-robot counters, live roles, and the
totals the backbone and heads publish on ``pact/monitor/counters/<process>``.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from server import metrics as m
from server import protocol as p

log = logging.getLogger("pact.server.monitor")

DRAIN_EVERY_S = 0.05  # how often the monitor takes the messages queued since its last look

# (stage, stamp where it starts, stamp where it ends)
BACKBONE_STAGES = (
    ("transport_in", p.STAMP_SCAN_SENT, p.STAMP_BB_RECV),
    ("queue", p.STAMP_BB_RECV, p.STAMP_BB_BATCH),
    ("tokenize", p.STAMP_BB_BATCH, p.STAMP_BB_TOKENIZED),
    ("wait_trunk", p.STAMP_BB_TOKENIZED, p.STAMP_BB_TRUNK_START),
    ("trunk", p.STAMP_BB_TRUNK_START, p.STAMP_BB_TRUNK),
    ("publish", p.STAMP_BB_TRUNK, p.STAMP_BB_PUB),
)


def percentiles(values: np.ndarray, quantiles: tuple[float, ...] = (0.50, 0.95, 0.99)) -> list[float]:
    """``np.percentile``'s default (linear) percentiles of a 1-D array, from one sort.

    The status makes one call per robot and stage every second (450 at 25 robots); np.percentile
    spends ~0.2 ms a call on its own machinery here, which made the status 84 ms of a core.
    """
    a = np.sort(values)
    positions = np.asarray(quantiles) * (a.size - 1)
    below = np.floor(positions).astype(int)
    above = np.minimum(below + 1, a.size - 1)
    return (a[below] + (a[above] - a[below]) * (positions - below)).tolist()


@dataclass(frozen=True)
class MonitorConfig:
    rate_hz: float = 13.0
    window_s: float = 10.0
    rate_alert_fraction: float = 0.8
    publish_every_s: float = 1.0

    @property
    def budget_ms(self) -> float:
        return 1000.0 / self.rate_hz

    def __post_init__(self) -> None:
        if self.rate_hz <= 0 or self.window_s <= 0 or self.publish_every_s <= 0:
            raise ValueError("rate_hz, window_s and publish_every_s must be > 0")


@dataclass
class RobotStats:
    stages: dict[str, deque] = field(default_factory=dict)  # stage -> deque[(t_ns, ms)]
    scans: deque = field(default_factory=deque)  # arrival times of the scans that reached the model
    scan_total: int = 0
    steps: int = 0
    misses: int = 0
    errors: int = 0
    error_times: deque = field(default_factory=deque)  # arrival times of error replies in the window
    dropped: int = 0

    def add(self, stage: str, t_ns: int, ms: float) -> None:
        self.stages.setdefault(stage, deque()).append((t_ns, ms))


class MonitorCore:
    """The statistics, fed by decoded messages (no Zenoh, so it can be tested)."""

    def __init__(self, config: MonitorConfig = MonitorConfig(), observe: Callable[[str, float], None] | None = None):
        """``observe(stage, ms)``: told every latency as it is recorded (the Prometheus histograms)."""
        self.config = config
        self.observe = observe
        self.robots: dict[str, RobotStats] = {}
        self.processes: dict[str, tuple[int, p.ProcessCounters]] = {}  # process -> (arrival, its latest totals)
        self.batches: deque = deque()  # (t_ns, batch size) per embedding
        self.alerting: set[tuple[str, str]] = set()
        self.roles: dict[str, set[str]] = {}  # role -> its live instances (liveliness tokens)
        self.role_events: list[dict[str, Any]] = []  # alerts about roles, published with the next status

    def robot(self, robot: str) -> RobotStats:
        return self.robots.setdefault(robot, RobotStats())

    def _add(self, r: RobotStats, stage: str, now: int, ms: float) -> None:
        r.add(stage, now, ms)
        if self.observe is not None:
            self.observe(stage, ms)

    def on_counters(self, c: p.ProcessCounters, now: int) -> None:
        self.processes[c.process] = (now, c)

    def on_embedding(self, e: p.Embedding, now: int) -> None:
        """The steps it covers count as scans that reached the model now (its newest and the
        ``skipped`` ones before it), with those the backbone dropped unseen since the last one."""
        r = self.robot(e.robot)
        steps = 1 + e.skipped
        r.steps += steps
        r.scans.extend([now] * steps)
        r.scan_total += steps + max(0, e.dropped - r.dropped)  # a restarted backbone counts from 0
        r.dropped = e.dropped
        self.batches.append((now, e.batch_size))
        for stage, start, end in BACKBONE_STAGES:
            if start in e.stamps and end in e.stamps and e.stamps[start] > 0:
                self._add(r, stage, now, (e.stamps[end] - e.stamps[start]) / 1e6)

    def on_output(self, head: str, out: p.HeadOutput, now: int) -> None:
        r = self.robot(out.robot)
        s = out.stamps
        recv, done, pub = (p.head_stamp(head, event) for event in p.HEAD_STAMP_EVENTS)
        if p.STAMP_BB_PUB in s and recv in s:
            self._add(r, f"to_{head}", now, (s[recv] - s[p.STAMP_BB_PUB]) / 1e6)
            self._add(r, head, now, (s[done] - s[recv]) / 1e6)
        if pub in s:
            self._add(r, f"deliver_{head}", now, (now - s[pub]) / 1e6)
        if s.get(p.STAMP_SCAN_SENT, 0) > 0:
            e2e = (now - s[p.STAMP_SCAN_SENT]) / 1e6
            self._add(r, f"e2e_{head}", now, e2e)
            if head == "policy" and e2e > self.config.budget_ms:
                r.misses += 1

    def on_liveliness(self, role: str, instance: str, alive: bool, now: int) -> None:
        """A server's token appeared or went. The last instance of a role going is an alert (a
        crash, or a supervisor restarting it); a role coming back after that is one too."""
        live = self.roles.setdefault(role, set())
        if alive:
            if not live and (role, "role_down") in self.alerting:
                self.alerting.discard((role, "role_down"))
                self.role_events.append(self._role_alert(role, "role_up", f"{role} is back ({instance})", now))
            live.add(instance)
        else:
            live.discard(instance)
            self.processes.pop(instance, None)  # its totals leave the exposition with it
            if not live:
                self.alerting.add((role, "role_down"))
                self.role_events.append(self._role_alert(role, "role_down", f"no live {role} instance", now))

    @staticmethod
    def _role_alert(role: str, kind: str, message: str, now: int) -> dict[str, Any]:
        return {"role": role, "kind": kind, "sent_ns": now, "message": message}

    def on_error(self, robot: str, now: int) -> None:
        r = self.robot(robot)
        r.errors += 1
        r.error_times.append(now)

    def _trim(self, now: int) -> None:
        horizon = now - int(self.config.window_s * 1e9)
        for r in self.robots.values():
            for d in (*r.stages.values(),):
                while d and d[0][0] < horizon:
                    d.popleft()
            for times in (r.scans, r.error_times):
                while times and times[0] < horizon:
                    times.popleft()
        while self.batches and self.batches[0][0] < horizon:
            self.batches.popleft()
        for process in [k for k, (t, _) in self.processes.items() if t < horizon]:  # silent ones
            del self.processes[process]
        # Forget robots with nothing left in the window (ids come and go; the dict must not grow).
        quiet = [n for n, r in self.robots.items() if not (r.scans or r.error_times or any(r.stages.values()))]
        for name in quiet:
            del self.robots[name]
            self.alerting -= {(name, "p99_over_budget"), (name, "rate_low")}

    def status(self, now: int) -> tuple[dict[str, Any], list[dict[str, Any]]]:
        """The status map and the alerts that are new since the last call."""
        self._trim(now)
        cfg = self.config
        robots, alerts = {}, []
        for name, r in self.robots.items():
            stages = {}
            for stage, d in r.stages.items():
                if d:
                    p50, p95, p99 = percentiles(np.fromiter((ms for _, ms in d), float, len(d)))
                    stages[stage] = {"p50": p50, "p95": p95, "p99": p99, "n": len(d)}
            # Scans per second over the window; a robot silent for a second reads 0.
            recent = len(r.scans) > 1 and now - r.scans[-1] < 1e9
            rate = (len(r.scans) - 1) / ((r.scans[-1] - r.scans[0]) / 1e9) if recent else 0.0
            robots[name] = {
                "rate_hz": rate,
                "scans": r.scan_total,
                "steps": r.steps,
                "drops": r.dropped,
                "misses": r.misses,
                "errors": r.errors,
                "stages": stages,
            }
            p99 = stages.get("e2e_policy", {}).get("p99")
            checks = [
                ("p99_over_budget", p99 is not None and p99 > cfg.budget_ms, p99, cfg.budget_ms),
                # Any robot heard from within the window, including one that went silent.
                (
                    "rate_low",
                    len(r.scans) >= 3 and rate < cfg.rate_alert_fraction * cfg.rate_hz,
                    rate,
                    cfg.rate_alert_fraction * cfg.rate_hz,
                ),
            ]
            for kind, bad, value, limit in checks:
                if bad and (name, kind) not in self.alerting:
                    self.alerting.add((name, kind))
                    alerts.append(
                        {
                            "robot": name,
                            "kind": kind,
                            "value": value,
                            "limit": limit,
                            "sent_ns": now,
                            "message": f"robot {name}: {kind.replace('_', ' ')} ({value:.1f} vs {limit:.1f})",
                        }
                    )
                elif not bad:
                    self.alerting.discard((name, kind))
        alerts += self.role_events
        self.role_events = []
        sizes = [b for _, b in self.batches]
        status = {
            "sent_ns": now,
            "budget_ms": cfg.budget_ms,
            "window_s": cfg.window_s,
            "robots": robots,
            "batch": {"mean": float(np.mean(sizes)) if sizes else 0.0, "max": max(sizes, default=0), "n": len(sizes)},
            "alerts": sorted(f"{r}:{k}" for r, k in self.alerting),
            "roles": {role: len(live) for role, live in sorted(self.roles.items())},
        }
        return status, alerts


class PrometheusExporter:
    """The monitor's /metrics (:mod:`server.metrics`): stage latency histograms observed as
    messages arrive, per-robot counters and live roles from the latest status, and the
    backbone's and heads' latest totals; on its own registry."""

    def __init__(self, config: MonitorConfig = MonitorConfig()) -> None:
        from prometheus_client import CollectorRegistry, Histogram

        self.registry = CollectorRegistry()
        self.latency = Histogram(
            m.STAGE_LATENCY,
            "per-stage latency of every robot-step (docs/server.md, Monitor)",
            ["stage"],
            buckets=m.latency_buckets(config.budget_ms / 1000),
            registry=self.registry,
        )
        self.stages: dict[str, Any] = {}  # stage -> its histogram child (labels() costs a lookup per call)
        self.status: dict[str, Any] = {}
        self.processes: list[p.ProcessCounters] = []
        self.registry.register(m.Collected(self.families))

    def observe(self, stage: str, ms: float) -> None:
        child = self.stages.get(stage)
        if child is None:
            child = self.stages[stage] = self.latency.labels(stage)
        child.observe(ms / 1000)

    def update(self, status: dict[str, Any], processes: list[p.ProcessCounters]) -> None:
        """Take the latest status and process totals (swapped whole: scrapes run on another thread)."""
        self.status, self.processes = status, processes

    def families(self) -> list[Any]:
        status, processes = self.status, self.processes
        info = [(c.role, c.process, c.version, c.bundle) for c in processes]
        return [*m.robot_families(status), *m.process_families(processes), m.build_info(info)]


def run_monitor(
    zenoh_options: Any, config: MonitorConfig, http_host: str, http_port: int, stop: threading.Event
) -> None:
    """Watch every stage until ``stop`` is set; serve Prometheus metrics on http_host:http_port."""
    from prometheus_client import start_http_server

    from server.process import enqueue_samples, instance_id
    from server.transport import close_and_exit, open_session

    exporter = PrometheusExporter(config)
    core = MonitorCore(config, observe=exporter.observe)
    me = instance_id("monitor")
    server, thread = start_http_server(http_port, addr=http_host, registry=exporter.registry)
    q: queue.Queue = queue.Queue(maxsize=65536)
    session = open_session(zenoh_options)
    try:
        session.declare_subscriber(p.EMBEDDING_SUBSCRIPTION, enqueue_samples(q, "embedding"))
        session.declare_subscriber(p.ERROR_SUBSCRIPTION, enqueue_samples(q, "error"))
        session.declare_subscriber(p.COUNTERS_SUBSCRIPTION, enqueue_samples(q, "counters"))
        for head in p.HEAD_KINDS:
            session.declare_subscriber(p.output_subscription(head), enqueue_samples(q, head))
        session.liveliness().declare_subscriber(f"{p.LIVELINESS_PREFIX}/**", enqueue_liveliness(q), history=True)
        token = session.liveliness().declare_token(p.liveliness_key("monitor", me))
        status_pub = session.declare_publisher(p.MONITOR_STATUS_KEY)
        alert_pub = session.declare_publisher(p.MONITOR_ALERT_KEY)
        log.info("monitor: budget %.1f ms, metrics on http://%s:%d/metrics", config.budget_ms, http_host, http_port)
        next_status = p.now_ns() + int(config.publish_every_s * 1e9)
        # Every message carries its arrival time from the callback, so the monitor can take them
        # in ticks instead of waking for each one (10-25% less CPU per message here).
        while not stop.wait(DRAIN_EVERY_S):
            while True:
                try:
                    feed(core, *q.get_nowait())
                except queue.Empty:
                    break
            if p.now_ns() >= next_status:
                next_status += int(config.publish_every_s * 1e9)
                status, alerts = core.status(p.now_ns())
                dropped = {m.DROPPED: {"queue_full": getattr(q, "dropped", 0)}}
                own = p.ProcessCounters("monitor", me, m.VERSION, "", dropped)
                exporter.update(status, [c for _, c in core.processes.values()] + [own])
                status_pub.put(p.encode_status(status))
                for alert in alerts:
                    log.warning("ALERT %s", alert["message"])
                    alert_pub.put(p.encode_status(alert))
        token.undeclare()
    finally:
        server.shutdown()
        close_and_exit(session)


def enqueue_liveliness(q: queue.Queue):
    """Liveliness samples into the monitor's queue as ("alive", key, b"1" or b"", now)."""
    import zenoh

    def callback(sample) -> None:
        alive = b"1" if sample.kind == zenoh.SampleKind.PUT else b""
        try:
            q.put_nowait(("alive", str(sample.key_expr), alive, p.now_ns()))
        except queue.Full:
            pass

    return callback


def feed(core: MonitorCore, kind: str, key: str, payload: bytes, now: int) -> None:
    if kind == "alive":
        core.on_liveliness(p.role_from_liveliness_key(key), p.instance_from_liveliness_key(key), bool(payload), now)
        return
    try:
        if kind == "counters":
            core.on_counters(p.decode_counters(payload), now)
            return
        robot = p.robot_from_key(key)
        if kind == "error":
            core.on_error(robot, now)
        elif kind == "embedding":
            core.on_embedding(p.decode_embedding(payload), now)
        else:
            core.on_output(kind, p.DECODERS[kind](payload), now)
    except p.ProtocolError as err:
        log.debug("monitor ignores a message on %s: %s", key, err)  # the backbone reports bad input
