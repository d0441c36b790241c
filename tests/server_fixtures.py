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


def wait_listening(endpoint: str, timeout: float, what: str) -> None:
    """Until ``tcp/HOST:PORT`` (or ``tls/...``) accepts a connection."""
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)

    def accepts() -> bool:
        try:
            socket.create_connection((host, int(port)), timeout=1).close()
            return True
        except OSError:
            return False

    wait_until(accepts, timeout, what)


STRAY_WINDOW_S = 0.5


def watch_for_strays() -> None:
    """Give outputs still in flight (a doubled action, a late reply) ``STRAY_WINDOW_S`` to land
    before a test counts them: an output that must not come cannot be waited for."""
    time.sleep(STRAY_WINDOW_S)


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
        # The hub (the router, or else the first backbone) listens before anyone connects to it.
        hub, *rest = [n for n in ("router", *self.plan.backbone_names()) if n in self.plan.names()]
        self.start(hub)
        wait_listening(self.endpoint, 60, f"the {hub} to listen on {self.endpoint}")
        for name in rest:
            self.start(name)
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

    def fleet(self, robots: list[str] = (), kind: type[RobotFleet] | None = None) -> RobotFleet:
        """A test fleet (``kind``, default :class:`RobotFleet`) linked to every running server, so
        that its subscriptions reach them all."""
        fleet = (kind or RobotFleet)(self.endpoint, [])
        servers = 1 if "router" in self.procs else len(self.procs)
        wait_until(lambda: fleet.links() >= servers, 60, f"the fleet's links to {servers} servers")
        served = {k for name, kinds in self.plan.head_processes().items() if name in self.procs for k in kinds}
        if kind is None and served:  # (an image fleet's robots cannot send scans)
            fleet.handshake(tuple(p.HEAD_OUTPUT_TOPICS[k] for k in sorted(served)))
        for robot in robots:
            fleet.add(robot)
        return fleet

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

    input_key = staticmethod(p.scan_key)  # where a robot's sensor data goes

    def __init__(self, endpoint: str, robots: list[str]):
        import zenoh

        self.session = zenoh.open(zenoh_config("peer", listen=["tcp/127.0.0.1:0"], connect=[endpoint]))
        self.lock = threading.Lock()
        self.got: dict[tuple[str, str], list[bytes]] = defaultdict(list)
        self.subscribers = []
        self.publishers = {}
        for robot in robots:
            self.add(robot)

    def add(
        self, robot: str, topics: tuple[str, ...] = ("action", "pose", "map", "error", "embedding"), wait: bool = True
    ) -> None:
        """Publish ``robot``'s scans and record what it gets on ``topics``; ``wait``: until a
        backbone subscribes to them (the subscriptions, declared first, have reached the servers
        this session links to)."""
        for topic in topics:
            self.subscribers.append(
                self.session.declare_subscriber(f"pact/{robot}/{topic}", self._record(robot, topic))
            )
        publisher = self.publishers[robot] = self.session.declare_publisher(self.input_key(robot))
        if wait:
            wait_until(lambda: publisher.matching_status.matching, 60, f"a backbone subscribed to {publisher.key_expr}")

    def handshake(self, topics: tuple[str, ...] = ("action", "pose", "map"), timeout: float = 30) -> None:
        """Until a probe robot gets an output on each of ``topics``: the servers have this session's
        links on their side too (a link counted here is not yet one the heads route over, and a
        fresh session's first outputs were lost without this)."""
        robot, seq = f"probe-{self.session.info.zid()}"[:40], 0
        self.add(robot)
        rng = np.random.default_rng(0)

        def answered() -> bool:
            nonlocal seq
            self.put(robot, p.encode_scan(make_scan(seq, rng)))
            seq += 1
            return all(self.count(robot, t) for t in topics)

        wait_until(answered, timeout, f"a probe robot's first {'/'.join(topics)}", every=0.1)

    def links(self) -> int:
        """How many Zenoh sessions (peers and routers) this one has a link to."""
        info = self.session.info
        return len(list(info.peers_zid())) + len(list(info.routers_zid()))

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
        for robot in robots:
            if robot not in self.fleet.publishers:
                self.fleet.add(robot)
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

        try:
            wait_until(done, timeout, f"{topics} for every scan of {robots}")
        except AssertionError as e:
            missing = {
                (r, t): sorted(set(range(self.seq[r])) - {m.seq for m in self.fleet.outputs(r, t)})
                for r in robots
                for t in topics
            }
            raise AssertionError(f"{e}; missing seqs: { {k: v for k, v in missing.items() if v} }") from None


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
    carries REP 117 values exactly). A scan that sent no command (an empty action) is a null row."""
    actions = [s.action.tolist() if len(s.action) else None for s in window]
    body = {"ranges": [s.ranges.tolist() for s in window], "actions": actions}
    headers = {"content-type": "application/msgpack"}
    return httpx.post(f"{url}/predict", content=msgpack.packb(body), headers=headers, timeout=10)


def drive_stack(bundle_dir: Path, tmp: Path, robot: str, steps: int, topic: str, seed: int) -> tuple[list, dict]:
    """Start a whole stack of ``bundle_dir``, send one robot ``steps`` scans and stop it: the
    scans sent and what came back on ``topic`` by seq. Asserts every server stopped cleanly."""
    stack = Stack(bundle_dir, tmp)
    stack.start_all()
    fleet = stack.fleet([])
    try:
        driver = Driver(fleet, seed=seed)
        driver.scans([robot], steps)
        driver.wait_outputs([robot], topics=(topic,))
        served = {o.seq: o for o in fleet.outputs(robot, topic)}
    finally:
        fleet.close()
        codes = stack.stop_all()
    assert all(code == 0 for code in codes.values()), codes
    return driver.sent[robot], served
