"""Shared pieces of the server tests: a small exported bundle, free ports, real server
processes, and a test robot speaking the protocol over real Zenoh on loopback."""

from __future__ import annotations

import math
import socket
import subprocess
import threading
import time
from collections import defaultdict
from pathlib import Path

import httpx
import msgpack
import numpy as np
import pytest

from server import protocol as p
from server.launch import StackPlan
from server.supervisor import ServiceGroup
from server.transport import zenoh_config

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def small_bundle(tmp_path_factory) -> Path:
    """A random ``small`` model with one layer, exported with every head (verified by export)."""
    import torch

    from export.exporter import export_bundle
    from model.configuration_pact import preset
    from model.modeling_pact import PactModel

    torch.manual_seed(0)
    return export_bundle(PactModel(preset("small", n_layer=1)), tmp_path_factory.mktemp("bundle") / "small")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(condition, timeout: float, what: str, every: float = 0.05):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(every)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


class Stack:
    """Real `pact serve ...` processes around one backbone endpoint; restartable one by one.

    The command lines are `pact up`'s (:class:`server.launch.StackPlan`), with a short session
    expiry and monitor window so tests can watch them; the processes are started by the one
    supervisor (:class:`server.supervisor.ServiceGroup`), logs in ``tmp/<name>.log``.
    ``security``: a `pact security init` directory whose router listens on ``endpoint`` (the
    secure stack: a router first, every server its client over mTLS).
    """

    def __init__(
        self,
        bundle: Path,
        tmp: Path,
        batch_wait_ms: float = 2.0,
        backbone_args: tuple[str, ...] = (),
        security: Path | None = None,
        endpoint: str | None = None,
        backbones: int = 1,
    ):
        self.gateway_port = free_port()
        self.metrics_port = free_port()
        self.plan = StackPlan(
            bundle,
            endpoint or f"tcp/127.0.0.1:{free_port()}",
            metrics_port=self.metrics_port,
            gateway_port=self.gateway_port,
            backbone_args=(
                "--batch-wait-ms",
                str(batch_wait_ms),
                "--threads",
                "1",
                "--session-ttl-s",
                "3",
                *backbone_args,
            ),  # fmt: skip
            monitor_args=("--window-s", "5"),
            security=security,
            backbones=backbones,
        )
        self.endpoint = self.plan.endpoint
        self.tmp = tmp
        self.group = ServiceGroup(tmp)
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str) -> None:
        self.procs[name] = self.group.start(name, self.plan.command(name)).process

    def stop(self, name: str, sig: str = "term") -> int:
        proc = self.procs.pop(name)
        proc.terminate() if sig == "term" else proc.kill()
        try:
            return proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise AssertionError(f"{name} did not stop within 20 s of SIGTERM; log: {self.log(name)[-3000:]}") from None

    def start_all(self, heads: tuple[str, ...] = p.HEAD_KINDS) -> None:
        if "router" in self.plan.names():
            self.start("router")
            time.sleep(0.3)
        for name in self.plan.backbone_names():
            self.start(name)
            time.sleep(0.3)
        for name in (*heads, "monitor", "gateway"):
            self.start(name)
        wait_until(self.healthy, 60, "every server to be alive (see the logs in " + str(self.tmp) + ")", 0.3)

    def healthy(self) -> bool:
        dead = {n: c.returncode for n, c in self.procs.items() if c.poll() is not None}
        if dead:
            raise AssertionError(f"servers exited: {dead}; logs in {self.tmp}: {self.log(next(iter(dead)))[-2000:]}")
        try:
            return httpx.get(f"{self.url}/healthz", timeout=2).status_code == 200
        except httpx.HTTPError:
            return False

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.gateway_port}"

    def stop_all(self) -> dict[str, int]:
        codes = {name: self.stop(name) for name in list(self.procs)}
        self.group.stop_all()  # anything a test left behind
        return codes

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text(errors="replace")


def make_scan(seq: int, rng: np.random.Generator, beams: int = 720, action: float = 0.05) -> p.Scan:
    ranges = rng.uniform(0.5, 9.5, beams).astype(np.float32)
    ranges[rng.integers(0, beams, 8)] = np.inf  # REP 117 no-return beams are data
    return p.full_circle_scan(seq, ranges, [action])


class RobotFleet:
    """One Zenoh session publishing scans for some robots and recording every output they get."""

    def __init__(self, endpoint: str, robots: list[str]):
        import zenoh

        self.session = zenoh.open(zenoh_config("peer", listen=["tcp/127.0.0.1:0"], connect=[endpoint]))
        self.lock = threading.Lock()
        self.got: dict[tuple[str, str], list[bytes]] = defaultdict(list)
        self.subscribers = []
        self.publishers = {}
        for robot in robots:
            self.add(robot)

    def add(self, robot: str, topics: tuple[str, ...] = ("action", "pose", "map", "error", "embedding")) -> None:
        """Publish ``robot``'s scans and record what it gets on ``topics``."""
        for topic in topics:
            self.subscribers.append(
                self.session.declare_subscriber(f"pact/{robot}/{topic}", self._record(robot, topic))
            )
        self.publishers[robot] = self.session.declare_publisher(f"pact/{robot}/scan")

    def _record(self, robot: str, topic: str):
        def callback(sample) -> None:
            with self.lock:
                self.got[(robot, topic)].append(sample.payload.to_bytes())

        return callback

    def put(self, robot: str, payload: bytes) -> None:
        self.publishers[robot].put(payload)

    def outputs(self, robot: str, topic: str) -> list:
        decode = {
            "action": p.decode_action,
            "pose": p.decode_pose,
            "map": p.decode_map,
            "error": p.decode_error,
            "embedding": p.decode_embedding,
        }[topic]
        with self.lock:
            return [decode(b) for b in self.got[(robot, topic)]]

    def count(self, robot: str, topic: str) -> int:
        with self.lock:
            return len(self.got[(robot, topic)])

    def close(self) -> None:
        self.session.close()


class Driver:
    """Publishes numbered scans per robot, like a LiDAR at ``rate_hz``."""

    def __init__(self, fleet: RobotFleet, seed: int = 0):
        self.fleet, self.rng, self.seq, self.sent = fleet, np.random.default_rng(seed), {}, {}

    def scans(self, robots: list[str], rounds: int, rate_hz: float = 13.0) -> None:
        new = [r for r in robots if r not in self.fleet.publishers]
        for robot in new:
            self.fleet.add(robot)
        if new:
            time.sleep(0.3)  # let the new subscriptions reach the servers
        for _ in range(rounds):
            for robot in robots:
                seq = self.seq.get(robot, 0)
                scan = make_scan(seq, self.rng, action=0.02 * math.sin(seq))
                self.sent.setdefault(robot, []).append(scan)
                self.fleet.put(robot, p.encode_scan(scan))
                self.seq[robot] = seq + 1
            time.sleep(1 / rate_hz)

    def wait_outputs(self, robots: list[str], topics=("action", "pose", "map"), timeout: float = 10) -> None:
        def done():
            return all(self.fleet.count(r, t) >= self.seq[r] for r in robots for t in topics)

        wait_until(done, timeout, f"{topics} for every scan of {robots}")


def parse_metrics(text: str) -> dict[tuple[str, frozenset], float]:
    """A Prometheus exposition's samples: (sample name, frozenset of label items) -> value."""
    from prometheus_client.parser import text_string_to_metric_families

    families = text_string_to_metric_families(text)
    return {(s.name, frozenset(s.labels.items())): s.value for family in families for s in family.samples}


def scrape(url: str) -> dict[tuple[str, frozenset], float]:
    """The samples of ``url``/metrics."""
    return parse_metrics(httpx.get(f"{url}/metrics", timeout=5).text)


def post_predict(url: str, window: list[p.Scan]) -> httpx.Response:
    """POST a window of scans to the gateway's /predict as msgpack (JSON cannot hold inf; msgpack
    carries REP 117 values exactly)."""
    body = {"ranges": [s.ranges.tolist() for s in window], "actions": [s.action.tolist() for s in window]}
    headers = {"content-type": "application/msgpack"}
    return httpx.post(f"{url}/predict", content=msgpack.packb(body), headers=headers, timeout=10)
