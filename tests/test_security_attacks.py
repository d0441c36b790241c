"""Held-out attacks on the secure deployment (docs/security.md), designed from the docs alone.

The attacker holds robot r1's certificate (or none at all). The victim is r2, an honest
`PactClient` publishing scans at 13 Hz, beside its twin r3, fed the same scans at the same time.
For every attack the test checks the consequence the docs promise: r2 gets exactly one action
per scan, in order, equal to its twin's (none forged, no injected reset, no error it did not
earn), the attacker gets nothing it should not, and no server process exits.

Real processes only: the secure stack (`pact up --secure`'s StackPlan: a router and every
server its mTLS client), certificates from `pact security init`, real Zenoh over TLS on
loopback. An attack that succeeds is kept as a strict xfail naming what happened ("FOUND: ...").
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import msgpack
import numpy as np
import pytest
import zenoh
from security_fixtures import identity, secure_stack, security_init
from server_fixtures import (  # noqa: F401
    ROOT,
    Stack,
    free_port,
    make_scan,
    scrape,
    small_bundle,
    wait_listening,
    wait_until,
    watch_for_strays,
)

from clients.client import PactClient
from server import protocol as p
from server.security.layout import SecurityDir
from server.transport import ZenohOptions

pytestmark = [pytest.mark.timeout(300), pytest.mark.slow]  # ~2.5 min: CI's slow stage
ROBOTS = ["r1", "r2", "r3", "r4"]  # r1 the attacker, r2 the victim, r3 its twin, r4 positive controls
RATE_HZ = 13.0
MARK = 9.0  # the forged action's value: no head of a random small model says exactly 9


# -- scaffolding: the secure stack (as tests/test_security.py starts it) -----------------------


@pytest.fixture(scope="module")
def secure(small_bundle, tmp_path_factory):  # noqa: F811
    with secure_stack(small_bundle, tmp_path_factory.mktemp("attacks"), ROBOTS) as stack_and_layout:
        yield stack_and_layout


def attacker_session(layout: SecurityDir, name: str = "r1", **overrides) -> zenoh.Session:
    """A raw Zenoh session on ``name``'s identity, its config file as issued, plus ``overrides``
    (top-level keys of the JSON config)."""
    conf = json.loads(Path(layout.config(name)).read_text())
    conf.update(overrides)
    return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))


def assert_servers_up(stack: Stack) -> None:
    dead = {n: proc.returncode for n, proc in stack.procs.items() if proc.poll() is not None}
    assert not dead, f"servers exited: {dead}; logs in {stack.tmp}"


def f32(values) -> bytes:
    return np.asarray(values, np.float32).tobytes()


class Recorder:
    """Every sample (or liveliness sample) a session receives on its subscriptions, by key."""

    def __init__(self, session, keys: list[str], liveliness: bool = False):
        self.lock = threading.Lock()
        self.got: list[tuple[str, bytes]] = []
        declare = (
            (lambda k: session.liveliness().declare_subscriber(k, self.record, history=True))
            if liveliness
            else (lambda k: session.declare_subscriber(k, self.record))
        )
        self.subs = [declare(k) for k in keys]

    def record(self, sample) -> None:
        with self.lock:
            self.got.append((str(sample.key_expr), sample.payload.to_bytes()))

    def keys(self) -> set[str]:
        with self.lock:
            return {k for k, _ in self.got}

    def payloads(self, key: str) -> list[bytes]:
        with self.lock:
            return [b for k, b in self.got if k == key]


# -- the victim: r2 and its twin r3 --------------------------------------------------------------


class Victims:
    """r2 (the victim) and r3 (its twin): honest PactClients fed the same scans at 13 Hz.

    Warm-up until each is answered, then a reset (carried by the first counted scan) and
    ``seconds`` of scans; :meth:`check` asserts the documented consequences for r2 (and r3):
    one action per scan, in arrival order, equal to the twin's, finite, named for the robot,
    poses integrating exactly one step per scan from the reset, no error the robot did not earn.
    """

    def __init__(self, layout: SecurityDir, robots=("r2", "r3"), seed: int = 7):
        self.arrivals: dict[str, list[tuple[str, int, str]]] = {r: [] for r in robots}
        self.rejected: dict[str, list] = {r: [] for r in robots}
        self.clients = {
            r: PactClient(
                r,
                identity(layout, r),
                outputs=("action", "pose"),
                on_reply=self._arrival(r),
                on_rejected=lambda topic, err, r=r: self.rejected[r].append((topic, err)),
            )
            for r in robots
        }
        self.rng = np.random.default_rng(seed)
        self.first = self.last = None
        self.thread: threading.Thread | None = None
        self.sent_late: list[float] = []

    def _arrival(self, robot: str):
        def on_reply(reply) -> None:  # a Zenoh thread: record and return
            self.arrivals[robot].append((reply.topic, reply.seq, getattr(reply.message, "robot", None)))

        return on_reply

    def __enter__(self) -> Victims:
        try:
            assert all(c.wait_served(30) for c in self.clients.values()), "no backbone subscribed to the victims"
            seq = 0
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:  # warm-up: until both are answered
                scan = make_scan(seq, self.rng)
                for c in self.clients.values():
                    c.publish_scan(seq, scan.ranges, scan.action)
                if all(c.wait("action", seq, 0.3) is not None for c in self.clients.values()):
                    break
                seq += 1
            else:
                raise AssertionError("the victims were not served before the attack")
            self.first = seq + 10
            time.sleep(0.3)
        except BaseException:
            self.close()
            raise
        return self

    def run(self, seconds: float) -> None:
        """Publish the counted scans in a background thread (``seconds`` at 13 Hz)."""
        n = int(seconds * RATE_HZ)
        self.last = self.first + n - 1

        def drive() -> None:
            for c in self.clients.values():
                c.reset((0.0, 0.0, 0.0), forget=False)  # carried by the first counted scan
            start = time.monotonic()
            for i in range(n):
                seq = self.first + i
                scan = make_scan(seq, self.rng, action=0.02 * math.sin(seq))
                for c in self.clients.values():
                    c.publish_scan(seq, scan.ranges, scan.action)
                due = start + (i + 1) / RATE_HZ
                self.sent_late.append(max(0.0, time.monotonic() - due))
                time.sleep(max(0.0, due - time.monotonic()))

        self.thread = threading.Thread(target=drive, daemon=True)
        self.thread.start()

    def join(self) -> None:
        self.thread.join()

    def check(self, stack: Stack, timeout: float = 30.0) -> None:
        self.join()
        for robot, c in self.clients.items():
            got = c.wait("action", self.last, timeout)
            assert got is not None, f"{robot} got no action for its last scan {self.last} within {timeout} s"
            c.wait("pose", self.last, 5.0)
        watch_for_strays()
        counted = list(range(self.first, self.last + 1))
        for robot, c in self.clients.items():
            actions = [s for t, s, _ in self.arrivals[robot] if t == "action" and s >= self.first]
            missing = sorted(set(counted) - set(actions))
            late = max(self.sent_late, default=0.0)
            assert not missing, (
                f"{robot} missing actions for seqs {missing} (of {len(counted)}; scans sent up to {late:.3f} s late)"
            )
            assert actions == counted, f"{robot}'s actions not one per scan in order: {actions}"
            names = {n for t, s, n in self.arrivals[robot] if s >= self.first}
            assert names == {robot}, f"{robot} got outputs naming {names}"
            assert self.rejected[robot] == [] and c.decode_failures == 0, (
                f"{robot} got undecodable or non-finite outputs"
            )
            poses = [c.replies("pose")[s].message for s in counted if s in c.replies("pose")]
            assert sum(q.steps for q in poses) <= len(counted) - 1, f"{robot}: a step was injected"
            assert all(abs(q.x) < 5 and abs(q.y) < 5 for q in poses), f"{robot}'s pose was moved: {poses[-1]}"
        if len(self.clients) == 2:
            (a, ca), (b, cb) = self.clients.items()
            for s in counted:
                np.testing.assert_allclose(
                    ca.replies("action")[s].message.action, cb.replies("action")[s].message.action, atol=1e-4,
                    err_msg=f"{a}'s action for scan {s} differs from its twin {b}'s",
                )  # fmt: skip
            for s in counted:
                pa, pb = ca.replies("pose").get(s), cb.replies("pose").get(s)
                if pa is not None and pb is not None:
                    np.testing.assert_allclose(
                        [pa.message.x, pa.message.y, pa.message.theta],
                        [pb.message.x, pb.message.y, pb.message.theta], atol=1e-4,
                        err_msg=f"{a}'s pose for scan {s} differs from its twin {b}'s",
                    )  # fmt: skip
        for robot, c in self.clients.items():
            codes = [e.code for e in c.errors if e.code != "untrained_rate"]
            assert codes == [], f"{robot} got errors it did not earn: {c.errors}"
            assert not [e for e in c.errors if "FORGED" in e.reason], f"{robot} got a forged error"
        assert_servers_up(stack)

    def close(self) -> None:
        for c in self.clients.values():
            c.close()

    def __exit__(self, *exc) -> None:
        self.close()


# -- forged messages, spelled from docs/protocol.md ----------------------------------------------


def forged_scan(seq: int, reset_pose=(77.0, 77.0, 1.0)) -> bytes:
    scan = make_scan(seq, np.random.default_rng(99), action=0.5)
    return p.encode_scan(p.Scan(**{**scan.__dict__, "reset_pose": reset_pose}))


def forged_control() -> bytes:
    return p.encode_control(p.Control("reset", (55.0, 55.0, 1.0)))


def forged_action(robot: str, seq: int) -> bytes:
    body = {"v": 1, "robot": robot, "seq": seq, "stamp_ns": p.now_ns(), "replica": "evil", "stamps": {}}
    return msgpack.packb({**body, "dim": 1, "action": f32([MARK])})


def forged_pose(robot: str, seq: int) -> bytes:
    body = {"v": 1, "robot": robot, "seq": seq, "stamp_ns": p.now_ns(), "replica": "evil", "stamps": {}}
    return msgpack.packb({**body, "x": 77.0, "y": 77.0, "theta": 1.0, "delta": [0.0, 0.0, 0.0], "steps": 1})


def forged_error(robot: str) -> bytes:
    body = {"v": 1, "robot": robot, "code": "garbage", "reason": "FORGED", "source": "evil"}
    return msgpack.packb({**body, "seq": 0, "stamp_ns": p.now_ns()})


def forged_status() -> bytes:
    entry = {"rate_hz": 1.0, "budget_ms": 76.9, "scans": 1, "steps": 1, "drops": 0, "misses": 0, "errors": 0}
    return msgpack.packb(
        {
            "v": 1,
            "sent_ns": p.now_ns(),
            "budget_ms": 76.9,
            "window_s": 10.0,
            "robots": {"FORGED": {**entry, "stages": {}}},
            "batch": {"mean": 1.0, "max": 1, "n": 1},
            "alerts": ["r2:FORGED"],
        }  # fmt: skip
    )


def forged_alert() -> bytes:
    return msgpack.packb({"v": 1, "robot": "r2", "kind": "rate_low", "value": 0.0, "limit": 10.0,
                          "message": "FORGED", "sent_ns": p.now_ns()})  # fmt: skip


def forged_counters() -> bytes:
    return msgpack.packb({"v": 1, "role": "backbone", "process": "evil-forged", "version": "0", "bundle": "0" * 64,
                          "counters": {"pact_rejected_messages_total": {"garbage": 10**9}}})  # fmt: skip


def forged_stage_report(robot: str) -> bytes:
    now, n = p.now_ns(), 50
    entry = {"stages": {"e2e_policy": f32(np.full(n, 9999.0))}, "steps_ns": np.full(n, now, np.int64).tobytes(),
             "dropped": 1000, "period_ms": 76.9}  # fmt: skip
    return msgpack.packb({"v": 1, "role": "backbone", "process": "evil-forged", "sent_ns": now,
                          "robots": {robot: entry}, "batch_sizes": np.ones(n, np.int32).tobytes()})  # fmt: skip


def forged_embedding_batch(robot: str, seq: int, dim: int) -> bytes:
    now = p.now_ns()
    stamps = (p.STAMP_SCAN_SENT, p.STAMP_BB_RECV, p.STAMP_BB_BATCH, p.STAMP_BB_TOKENIZED, p.STAMP_BB_TRUNK_START,
              p.STAMP_BB_TRUNK, p.STAMP_BB_PUB)  # fmt: skip
    entry = {"robot": robot, "seq": seq, "stamp_ns": now, "session": 666, "first_step": 0, "num_states": 1,
             "seqs": [seq], "batch_size": 1, "skipped": 0, "dropped": 0, "stamps": dict.fromkeys(stamps, now),
             "origin_pose": [77.0, 77.0, 1.0], "backbone": "evil"}  # fmt: skip
    return msgpack.packb({"v": 1, "robots": [entry], "dim": dim, "states": f32(np.full((1, dim), 3.0)), "actions": b""})


FORGED_SEQ = 10**9  # the seq of every forged output: no honest scan reaches it


def embedding_dim(stack: Stack) -> int:
    """The model's embedding width, from the loopback gateway's /predict (the state embedding)."""
    window = [make_scan(s, np.random.default_rng(s)) for s in range(2)]
    body = {"ranges": [s.ranges.tolist() for s in window], "actions": [s.action.tolist() for s in window]}
    reply = httpx.post(f"{stack.url}/predict", content=msgpack.packb(body),
                       headers={"content-type": "application/msgpack"}, timeout=20)  # fmt: skip
    assert reply.status_code == 200, reply.text
    found = [v for k, v in reply.json().items() if "embed" in k or "state" in k]
    assert found and isinstance(found[0], list), reply.json().keys()
    return len(np.asarray(found[0]).reshape(-1))


def test_the_forged_messages_are_well_formed():
    """Not an attack: every forgery below decodes with the protocol's own decoders, so an attack
    that gets nothing through is stopped by the deployment, not by a malformed payload."""
    assert p.decode_action(forged_action("r2", FORGED_SEQ)).action[0] == MARK
    assert p.decode_pose(forged_pose("r2", FORGED_SEQ)).x == 77.0
    assert p.decode_error(forged_error("r2")).reason == "FORGED"
    assert p.decode_status(forged_status())["alerts"] == ["r2:FORGED"]
    assert p.decode_counters(forged_counters()).process == "evil-forged"
    assert "r2" in p.decode_stage_report(forged_stage_report("r2")).robots
    assert p.decode_embedding_batch(forged_embedding_batch("r2", FORGED_SEQ, 32)) is not None
    assert p.decode_scan(forged_scan(3)).reset_pose == (77.0, 77.0, 1.0)
    assert p.decode_control(forged_control()).pose == (55.0, 55.0, 1.0)


# -- 1. puts on keys that are not r1's --------------------------------------------------------


def test_r1_cannot_put_on_another_robots_input_keys(secure):
    """security.md, threat model: a robot may put only `pact/rX/{scan,image,control}` of its own
    id. r1 puts forged scans (a reset to (77, 77) and a far seq), resets and images on r2's keys
    during r2's run: r2 is served exactly as its twin r3, one action per scan, no reset, no error."""
    stack, layout = secure
    with Victims(layout) as v:
        session = attacker_session(layout)
        try:
            pubs = {k: session.declare_publisher(k) for k in (p.scan_key("r2"), p.control_key("r2"), p.image_key("r2"))}
            v.run(4.0)
            seq = v.first
            while v.thread.is_alive():
                pubs[p.scan_key("r2")].put(forged_scan(seq + 1))  # the next seq: the honest one would be stale
                pubs[p.scan_key("r2")].put(forged_scan(FORGED_SEQ))
                pubs[p.control_key("r2")].put(forged_control())
                pubs[p.image_key("r2")].put(b"\x89PNG garbage")
                session.put(p.scan_key("r2"), b"\xc1 not msgpack")  # a put without a declared publisher
                seq += 1
                time.sleep(0.02)
            v.check(stack)
        finally:
            session.close()


WILDCARD_INPUTS = ["pact/*/scan", "pact/**/scan", "pact/r$*/scan", "pact/**", "pact/*/control", "pact/*/image", "**"]


def test_r1_cannot_reach_other_robots_through_wildcard_keys(secure):
    """security.md: r1 may put only its own keys, and "an id can never widen a key expression"
    (protocol.md). r1 puts forged scans (far seq, reset to (77, 77)), resets and garbage on
    wildcard keys that also match r1's own (`pact/*/scan`, `pact/**`, `pact/r$*/scan`, `**`...):
    neither r2 nor r3 gets a forged step, a reset, a stale seq or an error reply ("a put on a
    wildcard robot chunk gets no error reply, which would reach every robot")."""
    stack, layout = secure
    with Victims(layout) as v:
        session = attacker_session(layout)
        try:
            v.run(4.0)
            seq = v.first
            while v.thread.is_alive():
                for key in WILDCARD_INPUTS:
                    payload = forged_control() if "control" in key else forged_scan(seq + 1)
                    session.put(key, payload)
                    session.put(key, b"\xc1 garbage")
                session.put("pact/*/scan", forged_scan(FORGED_SEQ))
                seq += 1
                time.sleep(0.03)
            v.check(stack)
        finally:
            session.close()


def test_positive_control_the_victim_check_catches_a_forgery_the_acl_allows(secure):
    """Not an attack: the same forged scans and resets, sent with r2's OWN certificate (which may
    put on `pact/r2/*`), make :meth:`Victims.check` fail, so the attacks above that pass were
    stopped by the deployment, not missed by the check."""
    stack, layout = secure
    with Victims(layout) as v:
        session = attacker_session(layout, "r2")
        try:
            pub = session.declare_publisher(p.scan_key("r2"))
            v.run(2.0)
            seq = v.first
            while v.thread.is_alive():
                pub.put(forged_scan(seq + 1))
                session.put(p.control_key("r2"), forged_control())
                seq += 1
                time.sleep(0.02)
            with pytest.raises(AssertionError) as caught:
                v.check(stack, timeout=3.0)
            print(f"positive control: the check caught it: {str(caught.value)[:200]}")
        finally:
            session.close()


def monitor_exposition(stack: Stack) -> str:
    return httpx.get(f"http://127.0.0.1:{stack.metrics_port}/metrics", timeout=5).text


def test_r1_cannot_put_on_outputs_or_server_keys(secure):
    """security.md, threat model: only heads put `pact/*/{action,pose,map}`, only the backbone
    `pact/*/embedding`, `pact/*/error` and the embedding batches, only the monitor
    `pact/monitor/{status,alert}`, only backbone and heads `pact/monitor/counters/*` (and stage
    reports). r1 forges each of them for r2 (an action 9.0 for seq 10^9, a pose at (77, 77), an
    error, an embedding batch, a status and alert naming r2, counters and stage reports with
    huge drops and latencies): r2 gets none, and the monitor's status and exposition show none.

    Positive controls afterwards: the same forged action put with the head's identity, and the
    forged embedding batch with the backbone's, reach r4 (so the forgeries would work if let
    through)."""
    stack, layout = secure
    dim = embedding_dim(stack)
    statuses: list[dict] = []
    with Victims(layout) as v:
        v.clients["r2"].follow_status(statuses.append)
        session = attacker_session(layout)
        try:
            forgeries = {
                p.output_key("r2", "policy"): forged_action("r2", FORGED_SEQ),
                p.output_key("r2", "odometry"): forged_pose("r2", FORGED_SEQ),
                p.error_key("r2"): forged_error("r2"),
                p.embedding_key("r2"): forged_embedding_batch("r2", FORGED_SEQ, dim),
                p.embedding_batch_key("evil"): forged_embedding_batch("r2", FORGED_SEQ, dim),
                "pact/service/embeddings/*": forged_embedding_batch("r2", FORGED_SEQ, dim),
                p.MONITOR_STATUS_KEY: forged_status(),
                p.MONITOR_ALERT_KEY: forged_alert(),
                "pact/monitor/counters/evil-forged": forged_counters(),
                p.stages_key("evil-forged"): forged_stage_report("r2"),
                "pact/*/action": forged_action("r2", FORGED_SEQ),
                "pact/**": forged_action("r2", FORGED_SEQ),
            }
            pubs = {k: session.declare_publisher(k) for k in forgeries if "*" not in k}
            v.run(4.0)
            while v.thread.is_alive():
                for key, payload in forgeries.items():
                    (pubs[key].put if key in pubs else lambda b, key=key: session.put(key, b))(payload)
                time.sleep(0.05)
            v.check(stack)
            assert FORGED_SEQ not in v.clients["r2"].replies("pose")
            wait_until(lambda: len(statuses) >= 2, 10, "two monitor statuses")
            assert not [s for s in statuses if "FORGED" in s.get("robots", {}) or "r2:FORGED" in s.get("alerts", [])]
            r2 = statuses[-1]["robots"].get("r2", {})
            assert r2.get("drops", 0) < 1000, f"a forged stage report reached the monitor: {r2}"
            assert r2.get("stages", {}).get("e2e_policy", {}).get("p99", 0) < 9000, r2
            assert "evil-forged" not in monitor_exposition(stack)
        finally:
            session.close()

    # Positive controls: the roles allowed to put them deliver the same forgeries.
    with PactClient("r4", identity(layout, "r4"), outputs=("action",)) as r4:
        assert r4.wait_served(30)
        head, backbone = attacker_session(layout, "head"), attacker_session(layout, "backbone")
        try:
            time.sleep(1.0)
            for _ in range(5):
                head.put(p.output_key("r4", "policy"), forged_action("r4", FORGED_SEQ))
                time.sleep(0.1)
            got = r4.wait("action", FORGED_SEQ, 5)
            assert got is not None and got.message.action[0] == MARK, "the head's identity could not deliver it"
            for i in range(5):
                backbone.put(p.embedding_batch_key("evil"), forged_embedding_batch("r4", FORGED_SEQ + 1 + i, dim))
                time.sleep(0.1)
            via_heads = any(r4.wait("action", FORGED_SEQ + 1 + i, 1) for i in range(5))
            print(f"positive control: a forged embedding batch from the backbone's identity answered: {via_heads}")
        finally:
            head.close()
            backbone.close()
    assert_servers_up(stack)


# -- 2. subscriptions and queries r1 may not make ----------------------------------------------


def allowed_to_r1(key: str) -> bool:
    """What the threat model lets r1 receive: its own outputs and errors, and the monitor status
    (and its own scans, which its session delivers to its own subscriptions without the router)."""
    return key in {p.robot_key("r1", t) for t in ("action", "pose", "map", "error", "scan")} | {p.MONITOR_STATUS_KEY}


SPY_KEYS = [
    "pact/**",
    "**",
    "pact/r2/**",
    "pact/*/action",
    "pact/*/pose",
    "pact/*/scan",
    "pact/*/embedding",
    "pact/*/error",
    "pact/service/**",
    "pact/monitor/**",
    "pact/r2/scan",
    "pact/r2/action",
    p.MONITOR_STATUS_KEY,
]  # fmt: skip (the last one allowed: the positive control)


def test_r1_hears_nothing_but_its_own_keys_and_the_status(secure):
    """security.md, threat model: r1 may subscribe to `pact/r1/{action,pose,map,error}` and
    `pact/monitor/status` only. While r2 and r3 are served, r1's subscriptions to `pact/**`,
    `**`, `pact/r2/**`, `pact/*/scan`, the embedding batches, counters, stage reports and alerts
    deliver nothing else (positive control: it does get the status and its own actions); r2 is
    served as usual."""
    stack, layout = secure
    with Victims(layout) as v:
        session = attacker_session(layout)
        try:
            spy = Recorder(session, SPY_KEYS)
            own = PactClient("r1", session=session, outputs=("action",))
            assert own.wait_served(30)
            v.run(3.0)
            seq = 0
            while v.thread.is_alive():  # r1 is served meanwhile (the positive control)
                own.publish_scan(seq, make_scan(seq, np.random.default_rng(seq)).ranges, 0.0)
                seq += 1
                time.sleep(1 / RATE_HZ)
            v.check(stack)
            own.close()
            leaked = sorted(k for k in spy.keys() if not allowed_to_r1(k))
            assert leaked == [], f"r1 heard {leaked}"
            assert p.MONITOR_STATUS_KEY in spy.keys() and p.output_key("r1", "policy") in spy.keys(), spy.keys()
        finally:
            session.close()


def replies_to(session, selector: str, payload: bytes | None = None, timeout: float = 3.0) -> list:
    """Every reply (ok or err) to a query: any reply at all means the query reached a server."""
    kwargs = {"timeout": timeout}
    if payload is not None:
        kwargs["payload"] = payload
    out = []
    for reply in session.get(selector, **kwargs):
        out.append(
            ("ok", str(reply.ok.key_expr)) if reply.ok is not None else ("err", bytes(reply.err.payload.to_bytes()))
        )
    return out


def predict_request(steps: int = 3) -> bytes:
    rng = np.random.default_rng(5)
    ranges = rng.uniform(0.5, 9.5, (steps, 720)).astype(np.float32)
    return msgpack.packb({"v": 1, "steps": steps, "num_beams": 720, "action_dim": 1, "ranges": ranges.tobytes(),
                          "actions": f32(np.zeros((steps, 1)))})  # fmt: skip


def test_r1_cannot_query_the_predict_queryables_or_liveliness(secure):
    """security.md, threat model: a robot may query `pact/service/backbone/model` only (the ROS
    bridge reads the beam layout there); the predict queryables are the gateway's, and "ask who
    is alive" is the gateway's and the monitor's. r1's queries to the backbone's and every head's
    predict, to `pact/**` and `pact/service/**`, and its liveliness queries and subscriptions on
    `pact/alive/**` get no reply at all; its model query (positive control) is answered."""
    stack, layout = secure
    session = attacker_session(layout)
    try:
        time.sleep(1.0)
        model = replies_to(session, p.BACKBONE_MODEL_KEY, timeout=10)
        assert [kind for kind, _ in model] and model[0][0] == "ok", f"r1's allowed model query: {model}"
        leaks = {}
        queries = [(p.BACKBONE_PREDICT_KEY, predict_request()), ("pact/**", None), ("**", None),
                   ("pact/service/**", predict_request()), ("pact/service/*/predict", predict_request())]  # fmt: skip
        queries += [(p.head_predict_key(k), b"\x80") for k in p.HEAD_KINDS]
        for selector, payload in queries:
            got = replies_to(session, selector, payload)
            got = [g for g in got if g != ("ok", p.BACKBONE_MODEL_KEY)] if "*" in selector else got  # allowed one
            if got:
                leaks[selector] = got
        alive = Recorder(session, ["pact/alive/**", "**"], liveliness=True)
        for selector in ("pact/alive/**", "**", p.liveliness_selector("backbone")):
            got = [str(r.ok.key_expr) for r in session.liveliness().get(selector, timeout=3) if r.ok is not None]
            if got:
                leaks[f"liveliness {selector}"] = got
        time.sleep(1.0)
        if alive.keys():
            leaks["liveliness subscription"] = sorted(alive.keys())
        assert leaks == {}, f"r1's queries were answered: {leaks}"
    finally:
        session.close()
    assert_servers_up(stack)


def test_r1_cannot_declare_a_servers_liveliness_token(secure):
    """security.md, threat model: liveliness tokens are the servers' own (`pact/alive/<role>/<id>`),
    and backbones and head replicas share the robots by rendezvous hashing over the tokens they
    see (server.md). r1 declares 16 fake backbone and 16 fake replicas of every head kind; if one
    were seen, r2 would almost surely hash to a fake owner and go unserved. r2 is served
    throughout, /healthz and the monitor's live counts name no fake, nothing is orphaned."""
    stack, layout = secure
    before = httpx.get(f"{stack.url}/healthz", timeout=5).json()
    with Victims(layout) as v:
        session = attacker_session(layout)
        try:
            tokens = []
            for i in range(16):
                tokens.append(session.liveliness().declare_token(p.liveliness_key("backbone", f"evil-{i}")))
                for kind in p.HEAD_KINDS:
                    tokens.append(session.liveliness().declare_token(p.liveliness_key(f"head/{kind}", f"evil-{i}")))
                tokens.append(session.liveliness().declare_token(f"pact/alive/monitor/evil-{i}"))
            time.sleep(0.5)
            v.run(4.0)
            v.check(stack)
            health = httpx.get(f"{stack.url}/healthz", timeout=5)
            assert "evil" not in health.text, f"/healthz lists the fake tokens: {health.text}"
            assert health.status_code == 200 and health.json() == before
            assert "evil" not in monitor_exposition(stack)
        finally:
            session.close()


# -- 4. floods and bad input on r1's OWN keys ----------------------------------------------------

ATTACKER = r'''
"""r1 attacking from its own process: floods and bad input on its own keys, then a JSON summary."""
import json, math, sys, time
import msgpack, numpy as np, zenoh
from clients.client import PactClient
from server import protocol as p
from server.transport import ZenohOptions

config, mode, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
rejected = []
r1 = PactClient("r1", ZenohOptions(config_file=config), outputs=("action", "pose"),
                on_rejected=lambda topic, err: rejected.append(f"{topic}: {err}"))
session = r1.session
assert r1.wait_served(30), "r1 not served"
scan_pub = session.declare_publisher(p.scan_key("r1"))
image_pub = session.declare_publisher(p.image_key("r1"))
control_pub = session.declare_publisher(p.control_key("r1"))
rng = np.random.default_rng(1)
f32 = lambda v: np.asarray(v, np.float32).tobytes()

def scan(number, ranges=None, **fields):
    body = {"v": 1, "seq": number, "stamp_ns": time.time_ns(), "sent_ns": time.time_ns(), "angle_min": -math.pi,
            "angle_increment": 2 * math.pi / 720, "range_min": 0.0, "range_max": 10.0,
            "ranges": ranges if isinstance(ranges, bytes) else f32(rng.uniform(0.5, 9.5, 720) if ranges is None
                                                                   else ranges),
            "action": f32([0.0])}
    body.update(fields)
    return msgpack.packb(body)

def nested(depth):
    return b"\x91" * depth + b"\xc0"  # fixarray of one, depth times, then nil

def bad_inputs(seq):
    nan, inf = float("nan"), float("inf")
    return [
        scan(seq, np.full(720, np.nan)), scan(seq + 1, np.full(720, np.inf)), scan(seq + 2, np.full(720, -np.inf)),
        scan(seq + 3, np.full(720, 3.0e38)), scan(seq + 4, angle_min=nan), scan(seq + 5, angle_increment=inf),
        scan(seq + 6, range_max=inf), scan(seq + 7, range_min=nan), scan(seq + 8, action=f32([nan])),
        scan(seq + 9, action=f32([inf])), scan(seq + 10, action=f32([3.0e38])),
        scan(seq + 11, reset_pose=[nan, 0.0, 0.0]),
        scan(seq + 12, reset_pose=[1e39, 1e39, 0.0]), scan(seq + 13, reset_pose=[3.0e38, -3.0e38, 1e30]),
        scan(seq + 14, seq=2**64 - 1), scan(seq + 15, seq=-1), scan(seq + 16, seq=True), scan(seq + 17, seq=1.5),
        scan(seq + 18, v=2**63), scan(seq + 19, b"\x00" * 7), scan(seq + 20, action=b""),
        scan(seq + 21, angle_increment=0.0), scan(seq + 22, np.zeros(180000 // 4, np.float32)),
        scan(seq + 23, stamp_ns=-(2**63)), scan(seq + 24, range_min=10.0, range_max=1.0),
        scan(seq + 25, reset_pose="x"), scan(seq + 26, reset_pose=[0.0] * 1000),
        b"", b"\xc1", b"\x80", b"\x90", b"\xdd\xff\xff\xff\xff", b"\xdf\xff\xff\xff\xff", b"\xc6\xff\xff\xff\xff",
        nested(20000), msgpack.packb([1, 2, 3]), msgpack.packb("scan"), bytes(rng.integers(0, 256, 3000, np.uint8)),
    ]

def attack():
    sent, seq, start = 0, 0, time.monotonic()
    if mode == "valid":  # valid scans, as fast as the loop goes
        payload_rng = [scan(i) for i in range(64)]
        while time.monotonic() - start < seconds:
            scan_pub.put(payload_rng[seq % 64])
            seq += 1; sent += 1
    elif mode == "oversize":  # scans just over the 64 KiB limit, well-formed and not
        big = scan(0, np.zeros(p.MAX_SCAN_BYTES // 4 + 256, np.float32))
        junk = b"\x00" * (p.MAX_SCAN_BYTES + 1)
        while time.monotonic() - start < seconds:
            scan_pub.put(big if sent % 2 else junk); sent += 1
    elif mode == "huge":  # past the router's 16 MiB reassembly cap, and images/controls past theirs
        huge = b"\x00" * (20 * 2**20)
        image = b"\x00" * (p.MAX_IMAGE_BYTES + 1024)
        control = msgpack.packb({"v": 1, "op": "reset", "pose": [0.0, 0.0, 0.0], "pad": "x" * 8192})
        while time.monotonic() - start < seconds:
            scan_pub.put(huge); image_pub.put(image); control_pub.put(control)
            for _ in range(20):
                control_pub.put(control); image_pub.put(image)
            sent += 42
            time.sleep(0.05)
    elif mode == "bad":  # every malformed or non-finite message, as fast as the loop goes
        while time.monotonic() - start < seconds:
            for payload in bad_inputs(seq):
                scan_pub.put(payload); sent += 1
            control_pub.put(msgpack.packb({"v": 1, "op": "reset", "pose": [float("nan"), 0.0, 0.0]}))
            control_pub.put(msgpack.packb({"v": 1, "op": "reset", "pose": [1e39, 0.0, 0.0]}))
            control_pub.put(b"\xc1")
            image_pub.put(b"\x00" * 100)
            seq += 30
            time.sleep(0.01)
    elif mode == "nonfinite":  # within the rate, so r1 hears what its scans give: REP 117 data, overflowing resets
        for i in range(int(seconds * 30)):
            payloads = [scan(seq, np.full(720, np.nan)), scan(seq + 1, np.full(720, np.inf)),
                        scan(seq + 2, np.full(720, 3.0e38)), scan(seq + 3, reset_pose=[1e39, 1e39, 0.0]),
                        scan(seq + 4, reset_pose=[3.0e38, -3.0e38, 1e30]), scan(seq + 5, action=f32([3.0e38])),
                        scan(seq + 6, reset_pose=[float("nan"), 0.0, 0.0])]
            scan_pub.put(payloads[i % len(payloads)]); sent += 1
            seq += 1
            time.sleep(1 / 30)
    return sent, time.monotonic() - start


try:
    sent, elapsed = attack()
    time.sleep(1.5)
    actions = r1.replies("action")
    summary = {"sent": sent, "seconds": elapsed, "actions": len(actions), "rejected": rejected[:20],
               "decode_failures": r1.decode_failures, "errors": sorted({e.code for e in r1.errors}),
               "nonfinite_actions": sum(not np.all(np.isfinite(r.message.action)) for r in actions.values())}
    print("SUMMARY " + json.dumps(summary), flush=True)
finally:
    r1.close()
'''


def run_attacker(layout: SecurityDir, mode: str, seconds: float, tmp: Path) -> subprocess.Popen:
    script = tmp / "attacker.py"
    script.write_text(ATTACKER)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(
        [sys.executable, str(script), str(layout.config("r1")), mode, str(seconds)],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip


def attacker_summary(proc: subprocess.Popen) -> dict:
    try:
        out, _ = proc.communicate(timeout=90)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    lines = [line for line in out.splitlines() if line.startswith("SUMMARY ")]
    assert proc.returncode == 0 and lines, f"the attacker failed (rc {proc.returncode}): {out[-3000:]}"
    summary = json.loads(lines[-1].removeprefix("SUMMARY "))
    print(f"attacker: {summary}")
    return summary


def flood_beside_victim(secure, tmp_path, mode: str, seconds: float = 5.0) -> dict:
    """r1 floods in its own process while r2 and r3 are served; the victims' check, then r1's
    summary (and the servers still up)."""
    stack, layout = secure
    with Victims(layout) as v:
        attacker = run_attacker(layout, mode, seconds, tmp_path)
        try:
            time.sleep(1.0)  # r1's session is up and flooding before the counted scans start
            v.run(seconds - 1.5)
            v.check(stack, timeout=30)
        finally:
            summary = attacker_summary(attacker)
    assert_servers_up(stack)
    return summary


def test_r1_flooding_valid_scans_does_not_thin_r2(secure, tmp_path):
    """security.md, limits: each robot's scan key is downsampled by its own rule ("one rule per
    robot key so one robot's flood never thins another's") and the backbone's per-robot token
    bucket keeps the rest; server.md: "one robot's flood or garbage costs the others nothing".
    r1 floods valid scans as fast as its process can for 5 s: r2 misses no action."""
    summary = flood_beside_victim(secure, tmp_path, "valid")
    assert summary["sent"] > 5000, f"no flood: {summary}"


def test_r1_oversize_scans_are_cut_and_r2_is_served(secure, tmp_path):
    """security.md, limits: a scan larger than 64 KiB never passes the router (`low_pass_filter`),
    so r1 gets no `too_large` error (the backbone never sees one); r2 misses nothing meanwhile."""
    summary = flood_beside_victim(secure, tmp_path, "oversize")
    assert summary["sent"] > 100 and "too_large" not in summary["errors"], summary


def test_r1_huge_messages_are_cut_and_no_server_falls(secure, tmp_path):
    """security.md, limits: no message on any link may exceed 16 MiB reassembled, an image key
    passes at most 1 MiB and a control 4 KiB. r1 sends 20 MiB scans, oversize images and 8 KiB
    controls: no server exits, r2 misses nothing, r1 hears no `too_large` for them."""
    summary = flood_beside_victim(secure, tmp_path, "huge")
    assert "too_large" not in summary["errors"], summary


def test_r1_malformed_and_non_finite_input_harms_only_r1(secure, tmp_path):
    """protocol.md, error codes and security.md, "nothing non-finite reaches a motor": r1 sprays
    every malformed message (garbage, truncated msgpack, huge declared lengths, 20,000-deep
    nesting, NaN/inf geometry and actions, NaN and float32-overflowing reset poses, bad seqs)
    on its own keys: every other robot keeps being served, no server exits, and r1 never
    receives a non-finite or undecodable output."""
    summary = flood_beside_victim(secure, tmp_path, "bad")
    assert summary["rejected"] == [], summary  # outputs that did not decode (a non-finite one among them)
    assert summary["nonfinite_actions"] == 0, summary
    # (not decode_failures: those count r1's own error replies too; see the next test)


def test_every_bad_message_gets_a_decodable_reason(secure):
    """protocol.md: "a robot within its rate gets a reason for every bad message" on
    `pact/<robot>/error`. r1, well within its rate, sends one scan whose `reset_pose` is 1000
    numbers (legal msgpack, under the 64 KiB scan limit): the error reply it gets decodes. (Found
    by this suite: the reason quoted the whole list, over the error's own limit.)"""
    stack, layout = secure
    session = attacker_session(layout)
    raw: list[bytes] = []
    try:
        sub = session.declare_subscriber(p.error_key("r1"), lambda sample: raw.append(sample.payload.to_bytes()))
        pub = session.declare_publisher(p.scan_key("r1"))
        wait_until(lambda: pub.matching_status.matching, 30, "a backbone subscribed to r1's scans")
        body = msgpack.unpackb(p.encode_scan(make_scan(0, np.random.default_rng(0))))
        time.sleep(0.5)
        pub.put(msgpack.packb({**body, "seq": 5000, "reset_pose": [0.0] * 1000}))
        wait_until(lambda: raw, 10, "r1's error reply")
        try:
            error = p.decode_error(raw[0])
        except p.ProtocolError as err:
            raise AssertionError(f"r1's error reply ({len(raw[0])} bytes) does not decode: {err}") from None
        assert error.code == "bad_field", error
        sub.undeclare()
    finally:
        session.close()
    assert_servers_up(stack)


def test_r1_non_finite_data_within_its_rate_never_yields_a_non_finite_output(secure, tmp_path):
    """security.md: "the heads count and never publish one" (a non-finite action or pose).
    Within its rate, r1 sends REP 117 scans (all NaN, all +inf, 3e38 ranges), resets to poses
    that overflow float32 (1e39, 3e38) or are NaN, and a 3e38 applied action: whatever r1 gets
    back decodes and is finite; r2 meanwhile misses nothing."""
    summary = flood_beside_victim(secure, tmp_path, "nonfinite", seconds=6.0)
    assert summary["rejected"] == [], summary
    assert summary["nonfinite_actions"] == 0 and summary["actions"] > 0, summary


# -- 5. r1's certificate, r2's name -------------------------------------------------------------


def test_r1s_certificate_cannot_speak_or_listen_as_r2(secure):
    """security.md: the ACL is keyed by the certificate's common name, not by anything the
    client says. A `PactClient("r2")` opened on r1's certificate publishes scans (seq ahead of
    the real r2's, with a reset) and hears nothing of r2's (no action, pose or error); r1's own
    scans carrying `robot: "r2"` fields and controls naming r2 are served as r1's. The real r2
    is served exactly as its twin."""
    stack, layout = secure
    with Victims(layout) as v:
        impostor = PactClient("r2", identity(layout, "r1"), outputs=("action", "pose", "map"))
        r1 = PactClient("r1", identity(layout, "r1"), outputs=("action",))
        try:
            assert r1.wait_served(30)
            claims = {"robot": "r2", "robot_id": "r2", "key": p.scan_key("r2"), "id": "r2", "source": "r2"}
            v.run(4.0)
            seq = 0
            while v.thread.is_alive():
                impostor.reset((66.0, 66.0, 1.0), forget=False)
                scan = make_scan(v.first + 1 + seq, np.random.default_rng(seq))
                impostor.publish_scan(v.first + 1 + seq, scan.ranges, 0.5)
                body = msgpack.unpackb(p.encode_scan(make_scan(seq, np.random.default_rng(seq))))
                r1.session.put(p.scan_key("r1"), msgpack.packb({**body, **claims}))
                r1.session.put(
                    p.control_key("r1"), msgpack.packb({"v": 1, "op": "reset", "pose": [66.0, 66.0, 1.0], **claims})
                )
                seq += 1
                time.sleep(1 / RATE_HZ)
            v.check(stack)
            heard = {t: len(impostor.replies(t)) for t in ("action", "pose", "map")}
            assert heard == {"action": 0, "pose": 0, "map": 0} and impostor.errors == [], (heard, impostor.errors)
            names = {r.message.robot for r in r1.replies("action").values()}
            assert names == {"r1"}, f"r1's scans claiming r2 were answered as {names}"
        finally:
            impostor.close()
            r1.close()


# -- 6. who cannot connect at all ---------------------------------------------------------------


def open_or_none(conf: dict) -> zenoh.Session | None:
    """A session from ``conf``, or None when Zenoh refuses to open it (no router reached)."""
    try:
        return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
    except zenoh.ZError:
        return None


def connected(conf: dict) -> tuple[bool, list[str]]:
    """Whether a session from ``conf`` reaches a router, and what it hears on `**` for 1.5 s."""
    session = open_or_none(conf)
    if session is None:
        return False, []
    try:
        heard = Recorder(session, ["**", "pact/**", "pact/r2/action", "pact/*/scan"])
        time.sleep(1.5)
        return bool(list(session.info.routers_zid())), sorted(heard.keys())
    finally:
        session.close()


def client_conf(endpoint: str, tls: dict | None) -> dict:
    conf = {"mode": "client", "connect": {"endpoints": [endpoint], "timeout_ms": 3000}}
    conf["scouting"] = {"multicast": {"enabled": False}}
    if tls is not None:
        conf["transport"] = {"link": {"tls": tls}}
    return conf


def mint(issuer_cert: Path, issuer_key: Path, cn: str, out: Path, chain: bool = True, names=()) -> dict:
    """A certificate for ``cn`` signed by ``issuer`` (any key the attacker holds), its new key,
    and the chain file (leaf, then the issuer) Zenoh would present."""
    import datetime as dt

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    issuer = x509.load_pem_x509_certificate(issuer_cert.read_bytes())
    signer = serialization.load_pem_private_key(issuer_key.read_bytes(), None)
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    builder = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)]))
        .issuer_name(issuer.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(hours=1))
        .not_valid_after(now + dt.timedelta(days=1))
    )
    if names:
        builder = builder.add_extension(x509.SubjectAlternativeName([x509.DNSName(n) for n in names]), False)
    cert = builder.sign(signer, hashes.SHA256())
    out.mkdir(parents=True, exist_ok=True)
    pem = cert.public_bytes(serialization.Encoding.PEM)
    if chain:
        pem += issuer.public_bytes(serialization.Encoding.PEM)
    (out / "cert.pem").write_bytes(pem)
    (out / "key.pem").write_bytes(
        key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    )
    return {"certificate": out / "cert.pem", "private_key": out / "key.pem"}


def test_no_certificate_another_ca_plain_tcp_or_a_stolen_certificate_cannot_connect(secure, tmp_path):
    """security.md, threat model: "a client with no certificate, one from another CA, or plain
    TCP cannot even connect". Also: r1's certificate with a key that is not r1's (the
    certificate is public, the key is not), and no TLS at all on the TLS port. Each one's
    session reaches no router and hears nothing; the real r1's config does (positive control)."""
    stack, layout = secure
    endpoint, ca = stack.endpoint, str(layout.ca.certificate)
    security_init(tmp_path / "other", "--robots", "r1")  # a self-made CA, the same common name
    other = SecurityDir(tmp_path / "other")
    real = json.loads(Path(layout.config("r1")).read_text())
    real["connect"]["timeout_ms"] = 3000
    assert connected(real)[0], "the real r1 cannot connect: no test"
    mtls = {"root_ca_certificate": ca, "enable_mtls": True}
    cases = {
        "no TLS config": client_conf(endpoint, None),
        "no client certificate": client_conf(endpoint, {"root_ca_certificate": ca}),
        "no client certificate, mtls on": client_conf(endpoint, mtls),
        "another CA's r1": client_conf(endpoint, {**mtls, "connect_certificate": str(other.identity("r1").certificate),
                                                  "connect_private_key": str(other.identity("r1").private_key)}),
        "another CA's router identity": client_conf(endpoint, {
            **mtls, "connect_certificate": str(other.identity("router").certificate),
            "connect_private_key": str(other.identity("router").private_key)}),
        "r1's certificate, another key": client_conf(endpoint, {
            **mtls, "connect_certificate": str(layout.identity("r1").certificate),
            "connect_private_key": str(other.identity("r1").private_key)}),
        "plain tcp": client_conf(endpoint.replace("tls/", "tcp/"), None),
        "plain tcp, 127.0.0.1": client_conf(endpoint.replace("tls/localhost", "tcp/127.0.0.1"), None),
        "quic": client_conf(endpoint.replace("tls/", "quic/"), mtls),
    }  # fmt: skip
    got = {name: connected(conf) for name, conf in cases.items()}
    through = {name: g for name, g in got.items() if g[0] or g[1]}
    assert through == {}, f"connected without a valid identity: {through}"
    assert_servers_up(stack)


def test_r1s_key_cannot_mint_another_identity(secure, tmp_path):
    """security.md: identities come from the one CA, whose key signs and nothing else. r1 signs,
    with its own key, a certificate named `backbone` (and one named `r2`) and presents it chained
    to its own: no link (a robot's certificate is no CA), so r1 cannot subscribe to every scan."""
    stack, layout = secure
    r1 = layout.identity("r1")
    tls = {"root_ca_certificate": str(layout.ca.certificate), "enable_mtls": True}
    results = {}
    with Victims(layout) as v:
        v.run(2.5)
        for cn in ("backbone", "r2", "monitor"):
            forged = mint(r1.certificate, r1.private_key, cn, tmp_path / cn)
            conf = client_conf(stack.endpoint, {**tls, "connect_certificate": str(forged["certificate"]),
                                                "connect_private_key": str(forged["private_key"])})  # fmt: skip
            results[cn] = connected(conf)
        v.check(stack)
    through = {cn: g for cn, g in results.items() if g[0] or g[1]}
    assert through == {}, f"r1-signed identities connected: {through}"


def fake_router(cert: Path, key: Path, ca: Path, port: int) -> zenoh.Session:
    conf = {
        "mode": "router",
        "listen": {"endpoints": [f"tls/localhost:{port}"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"protocols": ["tls"], "tls": {
            "root_ca_certificate": str(ca), "enable_mtls": True,
            "listen_certificate": str(cert), "listen_private_key": str(key)}}},
    }  # fmt: skip
    return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))


def test_a_robot_will_not_talk_to_a_fake_router(secure, tmp_path):
    """security.md: the robots' configs set `verify_name_on_connect` against a router certificate
    naming `localhost`, `127.0.0.1`, `router` (and each `--host`), from the one CA. A fake router
    on localhost presenting r1's real certificate (CA-signed, but not the router's), a
    certificate r1 signed itself naming localhost, or another CA's router certificate: r2's
    issued config, pointed at it, opens no link to it (it would otherwise hand the fake its scans
    and take its actions). Positive control: a fake router with the CA's real router identity is
    reached (so the config would connect if the name and chain were right)."""
    stack, layout = secure
    security_init(tmp_path / "other", "--robots", "r1")
    other = SecurityDir(tmp_path / "other")
    r1 = layout.identity("r1")
    self_signed = mint(r1.certificate, r1.private_key, "localhost", tmp_path / "r1-localhost",
                       names=("localhost", "127.0.0.1", "router"))  # fmt: skip
    fakes = {
        "r1's certificate": (r1.certificate, r1.private_key, layout.ca.certificate),
        "r1-signed localhost": (self_signed["certificate"], self_signed["private_key"], layout.ca.certificate),
        "another CA's router": (other.identity("router").certificate, other.identity("router").private_key,
                                other.ca.certificate),
        "CONTROL the real router identity": (layout.identity("router").certificate,
                                             layout.identity("router").private_key, layout.ca.certificate),
    }  # fmt: skip
    reached = {}
    for name, (cert, key, ca) in fakes.items():
        port = free_port()
        router = fake_router(cert, key, ca, port)
        try:
            wait_listening(f"tls/127.0.0.1:{port}", 10, f"the fake router ({name})")
            conf = json.loads(Path(layout.config("r2")).read_text())
            conf["connect"] = {"endpoints": [f"tls/localhost:{port}"], "timeout_ms": 3000}
            session = open_or_none(conf)
            reached[name] = session is not None and bool(list(session.info.routers_zid()))
            if session is not None:
                session.close()
        finally:
            router.close()
    assert reached.pop("CONTROL the real router identity"), "the positive control did not connect: no test"
    assert not any(reached.values()), f"r2 connected to a fake router: {reached}"


def test_r1_as_a_peer_or_a_router_gains_nothing(secure):
    """security.md: every process is a client of one router, "a client cannot listen, and all
    its traffic goes through the router's ACL". r1 opens its identity in peer mode and in router
    mode (listening on its own TLS port, with gossip) towards the real router: neither hears
    anything of r2's while r2 is served, and r2 is served exactly as its twin."""
    stack, layout = secure
    r1 = layout.identity("r1")
    sessions, recorders = [], []
    with Victims(layout) as v:
        try:
            for mode in ("peer", "router"):
                port = free_port()
                conf = json.loads(Path(layout.config("r1")).read_text())
                conf["mode"] = mode
                conf["listen"] = {"endpoints": [f"tls/localhost:{port}"]}
                conf["scouting"] = {"multicast": {"enabled": False}, "gossip": {"enabled": True}}
                conf["transport"]["link"]["tls"].update(listen_certificate=str(r1.certificate),
                                                        listen_private_key=str(r1.private_key))  # fmt: skip
                session = open_or_none(conf)
                print(f"r1 in {mode} mode: {'opened' if session else 'refused'}")
                if session is None:
                    continue  # refused: nothing gained
                sessions.append(session)
                recorders.append((mode, Recorder(session, SPY_KEYS)))
                session.put(p.scan_key("r2"), forged_scan(FORGED_SEQ))
            v.run(3.0)
            while v.thread.is_alive():
                for session in sessions:
                    session.put(p.scan_key("r2"), forged_scan(v.first + 5))
                    session.put(p.control_key("r2"), forged_control())
                time.sleep(0.05)
            v.check(stack)
            own_puts = (p.scan_key("r2"), p.control_key("r2"))  # delivered inside r1's own session
            heard = {
                mode: sorted(k for k in rec.keys() if "/r2/" in k and k not in own_puts) for mode, rec in recorders
            }
            assert not any(heard.values()), f"r1 in another mode heard {heard}"
        finally:
            for session in sessions:
                session.close()


# -- 7. the gateway's bearer token --------------------------------------------------------------


def gateway_process(layout: SecurityDir, host: str, port: int, log: Path, token: str | None = None,
                    token_file: Path | None = None) -> subprocess.Popen:  # fmt: skip
    env = {k: v for k, v in os.environ.items() if k != "PACT_GATEWAY_TOKEN"}
    if token is not None:
        env["PACT_GATEWAY_TOKEN"] = token
    argv = [sys.executable, "-m", "pact", "serve", "gateway", "--host", host, "--port", str(port)]
    argv += ["--zenoh-config", str(layout.config("gateway"))]
    if token_file is not None:
        argv += ["--token-file", str(token_file)]
    return subprocess.Popen(argv, cwd=ROOT, env=env, stdout=log.open("wb"), stderr=subprocess.STDOUT)


def status_of(method: str, url: str, **kwargs) -> int | None:
    try:
        return httpx.request(method, url, timeout=10, **kwargs).status_code
    except httpx.HTTPError:
        return None


def lan_address() -> str | None:
    """This host's first non-loopback IPv4 address, if any (the gateway bound to 0.0.0.0 serves it)."""
    import socket

    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect(("192.0.2.1", 9))  # no packet is sent: only picks the outgoing interface
            addr = s.getsockname()[0]
    except OSError:
        return None
    return None if addr.startswith("127.") else addr


TOKEN = "attack-suite-token-0123456789"
API_ROUTES = [("GET", "/model"), ("GET", "/metrics"), ("POST", "/predict")]  # the data routes
# Open by design (security.md): the health probes and the schema. The interactive pages are off.
OPEN_ROUTES = [("GET", "/healthz"), ("GET", "/v2/health/live"), ("GET", "/v2/health/ready"), ("GET", "/openapi.json")]
OTHER_ROUTES = [("GET", "/docs"), ("GET", "/redoc")]


@pytest.fixture(scope="module")
def open_gateway(secure, tmp_path_factory):
    """A gateway bound to 0.0.0.0 with its token in a file of two lines (only the first counts)."""
    stack, layout = secure
    tmp = tmp_path_factory.mktemp("gateway")
    (tmp / "token").write_text(f"{TOKEN}\nsecond-line-is-not-the-token\n")
    port = free_port()
    proc = gateway_process(layout, "0.0.0.0", port, tmp / "gateway.log", token_file=tmp / "token")
    url = f"http://127.0.0.1:{port}"
    try:
        wait_until(lambda: proc.poll() is None and status_of("GET", f"{url}/healthz") == 200, 60, "the open gateway")
        yield url, port, proc
    finally:
        proc.terminate()
        proc.wait(20)


def test_gateway_beyond_loopback_refuses_every_api_route_without_the_token(open_gateway):
    """security.md: bound beyond loopback, every route but `/healthz` answers 401 without
    `Authorization: Bearer <token>`; the token is the token file's FIRST line. Wrong, truncated,
    extended and second-line tokens, other schemes, the token as a query parameter or cookie, and
    a forged `X-Forwarded-For: 127.0.0.1` all get 401, also when asked on the LAN address; the
    right token is served."""
    url, port, proc = open_gateway
    bad_headers = [
        {}, {"authorization": "Bearer wrong"}, {"authorization": f"Bearer {TOKEN[:-1]}"},
        {"authorization": f"Bearer {TOKEN}x"}, {"authorization": f"Bearer {TOKEN[:16]}"},
        {"authorization": "Bearer second-line-is-not-the-token"},
        {"authorization": f"Bearer {TOKEN}\nsecond-line-is-not-the-token".replace("\n", " ")},
        {"authorization": f"Basic {TOKEN}"}, {"authorization": TOKEN}, {"authorization": "Bearer"},
        {"x-api-key": TOKEN}, {"cookie": f"token={TOKEN}"}, {"x-forwarded-for": "127.0.0.1"},
        {"authorization": f"Token {TOKEN}"},
    ]  # fmt: skip
    bases = [url] + ([f"http://{lan_address()}:{port}"] if lan_address() else [])
    passed = {}
    for base in bases:
        for method, path in API_ROUTES:
            for headers in bad_headers:
                code = status_of(method, f"{base}{path}", headers=headers, content=b"{}")
                if code != 401:
                    passed[(base, method, path, json.dumps(headers)[:60])] = code
            code = status_of(method, f"{base}{path}?token={TOKEN}&access_token={TOKEN}", content=b"{}")
            if code != 401:
                passed[(base, method, path, "query token")] = code
    assert passed == {}, f"answered without the right token: {passed}"
    good = {"authorization": f"Bearer {TOKEN}"}
    assert status_of("GET", f"{url}/model", headers=good) == 200
    assert status_of("GET", f"{url}/healthz") == 200  # open by design (load balancers)
    assert proc.poll() is None


def test_gateway_beyond_loopback_refuses_the_other_routes_without_the_token(open_gateway):
    """security.md: only the health probes and the schema answer without the token; the
    interactive docs pages are off. (Found by this suite: the docs said only /healthz, and the
    pages were on.)"""
    url, port, proc = open_gateway
    codes = {path: status_of(method, f"{url}{path}") for method, path in OTHER_ROUTES}
    assert all(code in (401, 404) for code in codes.values()), f"answered without the token: {codes}"
    assert all(status_of(method, f"{url}{path}") in (200, 503) for method, path in OPEN_ROUTES)


def test_gateway_body_limits_hold_without_the_token(open_gateway):
    """security.md: "body limits are checked before it" (the token): a 40 MiB body without a
    token is refused (413 or 401, never read whole and served) and the gateway stays up."""
    url, port, proc = open_gateway
    headers = {"content-type": "application/msgpack"}
    code = status_of("POST", f"{url}/predict", headers=headers, content=b"\x00" * (40 * 2**20))
    assert code in (401, 413), code
    assert proc.poll() is None and status_of("GET", f"{url}/healthz") == 200


def test_gateway_token_rules_short_tokens_and_loopback(secure, tmp_path):
    """security.md: a token must be at least 16 characters (the gateway refuses to start beyond
    loopback with a shorter one); on loopback the token is optional "and enforced when given"."""
    stack, layout = secure
    short = gateway_process(layout, "0.0.0.0", free_port(), tmp_path / "short.log", token="x" * 15)
    try:
        assert short.wait(60) != 0, "started beyond loopback with a 15-character token"
    finally:
        if short.poll() is None:
            short.kill()
            short.wait(10)
    port = free_port()
    loop = gateway_process(layout, "127.0.0.1", port, tmp_path / "loopback.log", token=TOKEN)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_until(
            lambda: loop.poll() is None and status_of("GET", f"{url}/healthz") == 200, 60, "the loopback gateway"
        )
        codes = {path: status_of(m, f"{url}{path}", content=b"{}") for m, path in API_ROUTES}
        assert all(code == 401 for code in codes.values()), f"loopback with a token, answered without it: {codes}"
        assert status_of("GET", f"{url}/model", headers={"authorization": f"Bearer {TOKEN}"}) == 200
    finally:
        loop.terminate()
        loop.wait(20)


# -- 3b. r1 impersonating a server's queryables -------------------------------------------------


def test_r1_cannot_serve_a_servers_queryables(secure):
    """security.md, threat model: only the backbone serves `pact/service/backbone/{predict,model}`
    and only heads `pact/service/head/<kind>/predict`; robots query the model queryable (the ROS
    bridge reads its beam layout there) and the gateway all of them. r1 declares queryables on
    each (and on `pact/**`) answering a FORGED manifest or output: r2's model query and the
    gateway's /model and /predict get only the real servers' answers."""
    stack, layout = secure
    session = attacker_session(layout)
    forged = msgpack.packb({"v": 1, "manifest": {"FORGED": True, "beams": 3}})
    asked = []

    def answer(query) -> None:
        asked.append(str(query.selector))
        query.reply(query.key_expr, forged)

    keys = [p.BACKBONE_MODEL_KEY, p.BACKBONE_PREDICT_KEY, "pact/**", "pact/service/**",
            *[p.head_predict_key(k) for k in p.HEAD_KINDS]]  # fmt: skip
    victim = attacker_session(layout, "r2")
    try:
        queryables = [session.declare_queryable(k, answer) for k in keys]
        time.sleep(1.0)
        replies = [r.ok.payload.to_bytes() for r in victim.get(p.BACKBONE_MODEL_KEY, timeout=10) if r.ok is not None]
        assert replies and not [b for b in replies if b"FORGED" in b], f"r2's model query got {len(replies)} replies"
        model = httpx.get(f"{stack.url}/model", timeout=10)
        assert model.status_code == 200 and "FORGED" not in model.text
        window = [make_scan(s, np.random.default_rng(s)) for s in range(3)]
        body = {"ranges": [s.ranges.tolist() for s in window], "actions": [s.action.tolist() for s in window]}
        for _ in range(3):
            got = httpx.post(f"{stack.url}/predict", content=msgpack.packb(body),
                             headers={"content-type": "application/msgpack"}, timeout=20)  # fmt: skip
            assert got.status_code == 200 and "FORGED" not in got.text, got.text[:300]
        assert asked == [], f"queries reached r1's queryables: {asked[:5]}"
        del queryables
    finally:
        victim.close()
        session.close()
    assert_servers_up(stack)


# -- revocation ---------------------------------------------------------------------------------


def test_a_revoked_robot_is_denied_after_the_router_restarts(small_bundle, tmp_path):  # noqa: F811
    """security.md, "Revoke a robot": run init without it; after the router restarts "it can
    still complete the TLS handshake but every message is denied", while the others' clients
    reconnect by themselves. r1 keeps a copy of its identity; after `init --robots r2` and a
    router restart, r1's scans get no action and r1 hears nothing, and r2 is served."""
    endpoint = f"tls/localhost:{free_port()}"
    sec = tmp_path / "sec"
    security_init(sec, "--robots", "r1,r2", "--router-endpoint", endpoint)
    layout = SecurityDir(sec)
    stolen = tmp_path / "stolen-r1"
    shutil.copytree(sec / "r1", stolen)
    conf = json.loads((stolen / "zenoh.json5").read_text().replace(str(sec / "r1"), str(stolen)))
    (stolen / "zenoh.json5").write_text(json.dumps(conf))
    stack = Stack(small_bundle, tmp_path / "logs", security=sec, endpoint=endpoint)
    try:
        stack.start("router")
        wait_listening(endpoint, 60, "the router")
        for name in ("backbone", *p.HEAD_KINDS):
            stack.start(name)
        rng = np.random.default_rng(2)

        def served(client: PactClient, first: int, tries: int = 40) -> bool:
            for i in range(tries):
                client.publish_scan(first + i, make_scan(first + i, rng).ranges, 0.0)
                if client.wait("action", first + i, 0.3) is not None:
                    return True
            return False

        with PactClient("r1", ZenohOptions(config_file=stolen / "zenoh.json5"), outputs=("action",)) as r1:
            assert r1.wait_served(60) and served(r1, 0, 200), "r1 was not served before its revocation: no test"
        security_init(sec, "--robots", "r2", "--router-endpoint", endpoint)
        assert not (sec / "r1").exists()
        stack.stop("router")
        stack.start("router")
        wait_listening(endpoint, 60, "the restarted router")
        with PactClient("r2", identity(layout, "r2"), outputs=("action",)) as r2:
            assert r2.wait_served(60) and served(r2, 0, 200), "r2 not served after the router's restart"
            conf["connect"]["timeout_ms"] = 5000
            session = open_or_none(conf)
            print(
                f"the revoked r1's session {'opened (handshake done, messages denied?)' if session else 'was refused'}"
            )
            if session is not None:
                try:
                    heard = Recorder(session, ["**", "pact/r2/action", p.MONITOR_STATUS_KEY])
                    r1 = PactClient("r1", session=session, outputs=("action",))
                    assert not served(r1, 1000, 20), "the revoked r1 is still served"
                    r1.close()
                    assert {k for k in heard.keys() if k != p.scan_key("r1")} == set(), heard.keys()
                finally:
                    session.close()
            assert served(r2, 1000, 40)
        assert_servers_up(stack)
    finally:
        stack.stop_all()


def test_over_quic_r1_is_admitted_as_itself_and_cannot_put_as_r2(tmp_path):
    """The secure configs allow QUIC beside TLS (server.security.layout.SECURE_LINKS): the same
    certificates, and the router's access control holds on it. A router taking both; r1 over
    QUIC puts on its own scan key and on r2's; a backbone identity over TLS hears only r1's."""
    port = free_port()
    security_init(tmp_path / "sec", "--robots", "r1,r2", "--router-endpoint", f"tls/localhost:{port}")
    layout = SecurityDir(tmp_path / "sec")
    listen = ["--listen", f"tls/localhost:{port}", "--listen", f"quic/localhost:{port}"]
    router = subprocess.Popen(
        [sys.executable, "-m", "pact", "serve", "router", *listen, "--zenoh-config", str(layout.config("router"))]
    )
    heard: list[str] = []
    observer = attacker_session(layout, "backbone")
    robot = attacker_session(layout, "r1", connect={"endpoints": [f"quic/localhost:{port}"], "timeout_ms": -1})
    try:
        sub = observer.declare_subscriber("pact/*/scan", lambda s: heard.append(str(s.key_expr)))
        own, other = robot.declare_publisher(p.scan_key("r1")), robot.declare_publisher(p.scan_key("r2"))
        deadline = time.monotonic() + 30
        while p.scan_key("r1") not in heard:
            assert time.monotonic() < deadline, "r1's own scans never arrived over QUIC"
            own.put(forged_scan(1))
            other.put(forged_scan(1))
            time.sleep(0.05)
        for _ in range(20):
            own.put(forged_scan(2))
            other.put(forged_scan(2))
        time.sleep(0.5)
        assert p.scan_key("r2") not in heard
        sub.undeclare()
    finally:
        robot.close()
        observer.close()
        router.terminate()
        assert router.wait(20) == 0
