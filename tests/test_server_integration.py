"""The serving system as real processes over real Zenoh on loopback: backbone, three heads,
monitor and gateway (`pact serve ...`), with test robots publishing scans.

One stack is shared by the tests of this module (starting processes costs seconds); the tests
that kill and restart servers come last and leave it running again.
"""

import re
import shutil
import subprocess
import time

import httpx
import msgpack
import numpy as np
import pytest
from server_fixtures import (  # noqa: F401
    ROOT,
    Driver,
    RobotFleet,
    Stack,
    make_scan,
    post_predict,
    scrape,
    small_bundle,
    wait_until,
    watch_for_strays,
)

from server import gateway
from server import protocol as p
from server.ownership import JOIN_GRACE_S, rendezvous_owner

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def stack(small_bundle, tmp_path_factory):  # noqa: F811
    s = Stack(small_bundle, tmp_path_factory.mktemp("stack"))
    s.start_all()
    yield s
    codes = s.stop_all()
    assert "Application shutdown complete" in s.log("gateway")
    assert all(code == 0 for code in codes.values()), f"servers exited with {codes}"


@pytest.fixture(scope="module")
def openapi(stack) -> dict:
    return httpx.get(f"{stack.url}/openapi.json", timeout=5).json()


def assert_documented(openapi: dict, path: str, method: str, r: httpx.Response) -> None:
    """``r``'s status is in the schema for the route, and its JSON body is the model named there."""
    documented = openapi["paths"][path][method]["responses"]
    assert str(r.status_code) in documented, f"{method} {path} answered {r.status_code}, not documented"
    assert r.headers["content-type"] == "application/json"
    model = documented[str(r.status_code)]["content"]["application/json"]["schema"]["$ref"].rsplit("/", 1)[-1]
    getattr(gateway, model).model_validate(r.json())


@pytest.fixture
def fleet(stack):
    f = stack.fleet([])
    yield f
    f.close()


def test_a_robot_gets_action_pose_and_map(stack, fleet):
    d = Driver(fleet)
    d.scans(["solo"], 20)
    d.wait_outputs(["solo"])
    actions = fleet.outputs("solo", "action")
    assert [a.seq for a in actions] == list(range(20))  # one action per scan, in order, none doubled
    assert all(a.action.shape == (1,) and np.isfinite(a.action).all() for a in actions)
    poses, maps = fleet.outputs("solo", "pose"), fleet.outputs("solo", "map")
    assert poses[-1].seq == 19 and sum(q.steps for q in poses) == 19  # every step integrated once
    assert maps[-1].occupancy.shape == (64, 64) and maps[-1].occupancy.max() <= 100
    assert {"bb_trunk", "policy_pub", "scan_sent"} <= set(actions[-1].stamps)


def test_pose_map_and_embedding_go_only_to_a_subscriber_and_the_monitor_sees_every_stage(stack, fleet):
    from server.transport import LEARN_SUBSCRIBERS_S

    fleet.add("actions-only", topics=("action", "error"))  # a fleet robot that takes nothing else
    d = Driver(fleet, seed=5)
    d.scans(["everything", "actions-only"], 8)
    time.sleep(LEARN_SUBSCRIBERS_S)  # the heads' new publishers have learnt who listens
    d.scans(["everything", "actions-only"], 8)
    d.wait_outputs(["everything"], topics=("action", "pose", "map", "embedding"))
    d.wait_outputs(["actions-only"], topics=("action",))
    assert [a.seq for a in fleet.outputs("actions-only", "action")] == list(range(16))
    assert fleet.count("actions-only", "embedding") == 0

    def both_reported():
        status = monitor_status(fleet, "actions-only")
        robots = status["robots"] if status else {}
        complete = robots.get("everything", {}).get("stages", {}).get("mapping", {}).get("n") == 16 and all(
            robots.get(r, {}).get("scans") == 16 and robots[r].get("stages", {}).get("e2e_policy", {}).get("n") == 16
            for r in ("everything", "actions-only")
        )  # each process reports every 0.25 s, so one robot's last steps can arrive a report later
        return status if complete else None

    robots = wait_until(both_reported, 10, "both robots' stages in the monitor's status")["robots"]
    for robot in ("everything", "actions-only"):  # from the backbone's and the heads' reports
        assert {"transport_in", "tokenize", "trunk", "to_policy", "policy", "e2e_policy"} <= set(
            robots[robot]["stages"]
        )
        assert robots[robot]["steps"] == 16 and robots[robot]["scans"] == 16
        assert robots[robot]["stages"]["e2e_policy"]["n"] == 16
    # Maps for nobody: at most while the new publishers were learning, none after.
    assert robots["actions-only"]["stages"].get("mapping", {"n": 0})["n"] <= 8

    # A tool that starts following the robot's map gets it from the next scan on.
    fleet.subscribers.append(
        fleet.session.declare_subscriber("pact/actions-only/map", fleet._record("actions-only", "map"))
    )  # declared on links that exist: it reaches the mapping head before the next scan's embedding
    d.scans(["actions-only"], 3)
    wait_until(lambda: fleet.count("actions-only", "map") >= 3, 10, "maps for the new subscriber")
    assert [m.seq for m in fleet.outputs("actions-only", "map")] == [16, 17, 18]


HEAD_RSS_CEILING_MIB = 120  # ~95 MiB measured (docs/journal/serving.md): room for other machines, not for a pool


def test_a_serving_head_holds_neither_typer_nor_a_shared_memory_pool(stack, fleet):
    """What took a head worker's RSS past issue #27's budget stays out: pydantic (typer's
    parameter adapters) and Zenoh's 16 MiB shared-memory pool for payloads over 3 kB (a map is 4 kB)."""
    d = Driver(fleet, seed=3)
    d.scans(["rss"], 10)
    d.wait_outputs(["rss"])
    for kind in p.HEAD_KINDS:
        pid = stack.procs[kind].pid
        assert "pydantic_core" not in open(f"/proc/{pid}/maps").read(), kind
        status = dict(line.split(":", 1) for line in open(f"/proc/{pid}/status").read().splitlines())
        mib = {name: int(status[name].split()[0]) / 1024 for name in ("VmRSS", "RssShmem")}
        assert mib["RssShmem"] < 2 and mib["VmRSS"] < HEAD_RSS_CEILING_MIB, (kind, mib)


def test_two_robots_stay_isolated_and_predict_matches_the_zenoh_path(stack, fleet):
    d = Driver(fleet, seed=5)
    d.scans(["alpha", "beta"], 8)
    d.wait_outputs(["alpha", "beta"])
    for robot in ("alpha", "beta"):
        r = post_predict(stack.url, d.sent[robot])
        assert r.status_code == 200, r.text
        got = r.json()
        assert got["missing_heads"] == [] and got["step"] == 7
        action = fleet.outputs(robot, "action")[-1]
        pose = fleet.outputs(robot, "pose")[-1]
        grid = fleet.outputs(robot, "map")[-1]
        np.testing.assert_allclose(got["action"], action.action, atol=1e-4)
        np.testing.assert_allclose(
            [got["pose"]["x"], got["pose"]["y"], got["pose"]["theta"]], [pose.x, pose.y, pose.theta], atol=1e-4
        )
        assert np.abs(np.asarray(got["map"]["occupancy"]) - grid.occupancy.astype(int)).max() <= 1
    a, b = fleet.outputs("alpha", "action")[-1], fleet.outputs("beta", "action")[-1]
    assert a.robot == "alpha" and b.robot == "beta" and not np.allclose(a.action, b.action)


def test_micro_batching_batches_robots_that_arrive_together(stack, fleet):
    robots = [f"m{i}" for i in range(6)]
    d = Driver(fleet, seed=7)
    d.scans(robots, 15)
    d.wait_outputs(robots, topics=("embedding", "action"))
    sizes = [e.batch_size for r in robots for e in fleet.outputs(r, "embedding")]
    assert max(sizes) > 1, sizes

    def batched() -> bool:  # the backbone's totals, exported by the monitor: robots per trunk call > 1
        got = {name: v for (name, labels), v in scrape(f"http://127.0.0.1:{stack.metrics_port}").items()}
        return got.get("pact_trunk_robot_steps_total", 0) > got.get("pact_trunk_calls_total", 0) > 0

    wait_until(batched, 5, "pact_trunk_robot_steps_total > pact_trunk_calls_total on the monitor's /metrics")


def nan_scan(seq: int) -> bytes:
    scan = make_scan(seq, np.random.default_rng(seq))
    scan.ranges[::7] = np.nan
    scan.ranges[1::7] = -np.inf
    return p.encode_scan(scan)


def bad_payloads() -> dict[str, tuple[str, bytes]]:
    rng = np.random.default_rng(9)
    good = msgpack.unpackb(p.encode_scan(make_scan(0, rng)))
    return {
        "beams": ("beam_count", p.encode_scan(make_scan(0, rng, beams=90))),
        "oversize": ("too_large", b"\x00" * (p.MAX_SCAN_BYTES + 1)),
        "types": ("bad_field", msgpack.packb({**good, "seq": "zero"})),
        "schema": ("schema_version", msgpack.packb({**good, "v": 99})),
        "garbage": ("garbage", b"\xc1 definitely not msgpack"),
        "bad.id": ("bad_robot_id", p.encode_scan(make_scan(0, rng))),
        "nanrobot": (None, b""),  # NaN and -inf ranges are data: served, not rejected (nan_scan below)
    }


def test_bad_input_is_rejected_with_a_reason_while_a_good_robot_keeps_its_rate(stack, fleet):
    bad = bad_payloads()
    for robot in bad:
        for topic in ("error", "action"):
            fleet.subscribers.append(
                fleet.session.declare_subscriber(f"pact/{robot}/{topic}", fleet._record(robot, topic))
            )
    publishers = {robot: fleet.session.declare_publisher(f"pact/{robot}/scan") for robot in bad}
    d = Driver(fleet, seed=11)
    d.scans(["steady"], 1)
    for i in range(26):
        for robot, (_, payload) in bad.items():
            if i % 5 == 0:
                publishers[robot].put(nan_scan(i // 5) if robot == "nanrobot" else payload)
        d.scans(["steady"], 1)
    d.wait_outputs(["steady"], topics=("action",))
    assert [a.seq for a in fleet.outputs("steady", "action")] == list(range(27))  # every one, in order
    for robot, (code, _) in bad.items():
        if code is None:
            wait_until(lambda r=robot: fleet.count(r, "action") >= 1, 5, f"{robot} served")
            assert fleet.count(robot, "error") == 0
            continue
        wait_until(lambda r=robot: fleet.count(r, "error") >= 5, 5, f"errors on pact/{robot}/error")
        errors = fleet.outputs(robot, "error")
        assert {e.code for e in errors} == {code} and all(e.reason and e.source == "backbone" for e in errors)
        assert fleet.count(robot, "action") == 0

    def errors_in_status() -> bool:
        status = monitor_status(fleet, "garbage")
        return status is not None and status["robots"]["garbage"]["errors"] >= 5

    wait_until(errors_in_status, 10, "the monitor's status to count garbage's 5 errors")


def test_a_flooding_robot_is_rate_limited_and_garbage_gets_few_replies(stack, fleet):
    """A robot at 3x the backbone's limit gets that limit (after a burst of one second's worth)
    and ``rate_limited`` for the rest; one spraying garbage at ~1 kHz gets no more reasons a
    second than that; a steady robot beside them gets every action."""
    from server.backbone import BackboneConfig

    limit, seconds = BackboneConfig().max_rate_hz, 1.5
    for robot in ("flood", "steady", "spray"):
        fleet.add(robot)
    rng = np.random.default_rng(21)
    start, seq = time.monotonic(), 0
    while (elapsed := time.monotonic() - start) < seconds:
        fleet.put("flood", p.encode_scan(make_scan(seq, rng)))
        if seq % 20 == 0:
            fleet.put("steady", p.encode_scan(make_scan(seq // 20, rng)))
        for _ in range(4):
            fleet.put("spray", rng.integers(0, 256, 64, np.uint8).tobytes())
        seq += 1
        time.sleep(max(0.0, seq / (3 * limit) - elapsed))
    steady = (seq + 19) // 20
    wait_until(lambda: fleet.count("steady", "action") >= steady, 5, "every steady action")
    watch_for_strays()
    assert [a.seq for a in fleet.outputs("steady", "action")] == list(range(steady))
    admitted, allowed = fleet.count("flood", "action"), limit + seconds * limit
    assert seq > 1.3 * allowed, f"the flood sent only {seq} scans: no test of the limit"
    assert 0.7 * allowed < admitted < 1.2 * allowed, (admitted, allowed)  # not the {seq} it sent
    assert {e.code for e in fleet.outputs("flood", "error")} == {"rate_limited"}
    spray = fleet.outputs("spray", "error")
    assert {e.code for e in spray} <= {"garbage", "rate_limited"} and limit <= len(spray) <= 1.2 * allowed
    assert fleet.count("spray", "action") == 0


def test_a_head_computes_only_on_embeddings_of_its_own_trunk(stack, fleet, small_bundle):  # noqa: F811
    """Embeddings stamped by another trunk (a new model's backbone beside the old heads) are
    counted as ``trunk_mismatch`` and never computed; the bundle's own trunk's are."""
    from export.bundle import read_manifest, trunk_id

    manifest = read_manifest(small_bundle)
    own, dim = trunk_id(manifest), manifest["n_embd"]
    for robot in ("v1robot", "v2robot"):
        fleet.add(robot)

    def batch(robot: str, seq: int, trunk: str) -> bytes:
        states, actions = np.full((1, dim), 0.1, np.float32), np.zeros((0, dim), np.float32)
        return p.encode_embedding_batch(
            [p.Embedding(robot, seq, p.now_ns(), 7, 0, [seq], states, actions, trunk=trunk)]
        )

    def mismatches() -> float:
        samples = scrape(f"http://127.0.0.1:{stack.metrics_port}")
        return sum(v for (name, labels), v in samples.items() if ("code", "trunk_mismatch") in labels)

    before = mismatches()
    foreign = fleet.session.declare_publisher(p.embedding_batch_key("v2-backbone"))
    wait_until(lambda: foreign.matching_status.matching, 30, "the heads to subscribe to the v2 backbone's key")
    for seq in range(5):
        foreign.put(batch("v2robot", seq, "f" * 16))
        foreign.put(batch("v1robot", seq, own))
        time.sleep(0.1)
    wait_until(lambda: fleet.count("v1robot", "action") >= 5, 10, "v1robot's actions from its own trunk")
    wait_until(lambda: mismatches() >= before + 5, 15, "the 5 foreign embeddings counted as mismatches")
    assert all(fleet.count("v2robot", topic) == 0 for topic in ("action", "pose", "map"))


def monitor_status(fleet: RobotFleet, robot: str):
    replies = []
    sub = fleet.session.declare_subscriber(p.MONITOR_STATUS_KEY, lambda s: replies.append(s.payload.to_bytes()))
    try:
        wait_until(lambda: replies, 3, "pact/monitor/status")
    finally:
        sub.undeclare()
    status = p.decode_status(replies[-1])
    return status if robot in status["robots"] else None


def test_a_window_the_model_cannot_read_is_a_422_with_the_backbones_reason(stack, openapi):
    """The request checks alone are TestClient tests (test_server_gateway.py); the beam count is
    the served model's, so only a running backbone can refuse it."""
    body = b'{"ranges": [[1, 2, 3]], "actions": [[0]]}'
    r = httpx.post(f"{stack.url}/predict", content=body, headers={"content-type": "application/json"}, timeout=10)
    assert r.status_code == 422 and "beam_count" in str(r.json()["detail"]), r.text
    assert_documented(openapi, "/predict", "post", r)


def test_predict_answers_msgpack_when_asked(stack):
    window = [make_scan(seq, np.random.default_rng(seq)) for seq in range(3)]
    body = {"ranges": [s.ranges.tolist() for s in window], "actions": [s.action.tolist() for s in window]}
    headers = {"content-type": gateway.MSGPACK, "accept": gateway.MSGPACK}
    r = httpx.post(f"{stack.url}/predict", content=msgpack.packb(body), headers=headers, timeout=10)
    assert r.status_code == 200 and r.headers["content-type"] == gateway.MSGPACK
    gateway.PredictResponse.model_validate(msgpack.unpackb(r.content))  # the documented msgpack answer


def test_a_predict_row_of_null_is_a_step_that_sent_no_command(stack):
    """The stack's model has no no-command token, so it reads a step that sent none as the action
    0, over /predict as over Zenoh: null rows answer what rows of zeros answer."""
    rng = np.random.default_rng(7)
    window = [make_scan(seq, rng) for seq in range(4)]
    ranges = [s.ranges.tolist() for s in window]
    headers = {"content-type": gateway.MSGPACK}  # the scans hold inf, which JSON cannot
    answers = [
        httpx.post(f"{stack.url}/predict", content=msgpack.packb({"ranges": ranges, "actions": a}), headers=headers)
        for a in ([None] * 4, [[0.0]] * 4, [[0.0], None, [0.0], None], [[0.3]] * 4)
    ]
    assert all(r.status_code == 200 for r in answers), [r.text for r in answers]
    none, zeros, mixed, steering = (r.json()["state_embedding"] for r in answers)
    np.testing.assert_allclose(none, zeros, atol=1e-5)
    np.testing.assert_allclose(mixed, zeros, atol=1e-5)
    assert not np.allclose(steering, zeros, atol=1e-3)  # the actions are read at all


def test_gateway_model_health_and_openapi(stack):
    manifest = httpx.get(f"{stack.url}/model", timeout=5).json()
    assert manifest["config"]["n_layer"] == 1
    health = httpx.get(f"{stack.url}/healthz", timeout=5).json()
    assert health["ok"] and len(health["backbone"]) == 1 and all(len(v) == 1 for v in health["heads"].values())
    schema = httpx.get(f"{stack.url}/openapi.json", timeout=5).json()
    assert "PredictResponse" in schema["components"]["schemas"]
    metrics = httpx.get(f"{stack.url}/metrics", timeout=5).text
    assert 'path="/healthz"' in metrics and 'path="/model"' in metrics
    httpx.get(f"{stack.url}/no/such/route/42", timeout=5)
    assert "/no/such/route/42" not in httpx.get(f"{stack.url}/metrics", timeout=5).text  # bounded labels
    assert httpx.get(f"{stack.url}/v2/health/live", timeout=5).json() == {"live": True}
    assert httpx.get(f"{stack.url}/v2/health/ready", timeout=5).json() == {"ready": True}
    assert "503" in schema["paths"]["/v2/health/ready"]["get"]["responses"]


def test_32_concurrent_predict_clients_get_no_5xx(stack):
    from loadtests.gateway_concurrency import run, server_errors

    summary = run(stack.url, clients=32, seconds=3)  # the short version of the benchmark
    assert summary["requests"] >= 32 and server_errors(summary) == 0, summary
    assert set(summary["status"]) == {"200"} and summary["p99_ms"] > 0, summary


PROMETHEUS = ROOT / "docker" / "prometheus"


def promtool(*args: str, stdin: str | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(["promtool", *args], input=stdin, capture_output=True, text=True, timeout=30)


@pytest.mark.skipif(
    shutil.which("promtool") is None,
    reason="promtool not found: it is Debian's prometheus package (make install adds it where apt-get works)",
)
def test_promtool_accepts_the_real_metrics_and_the_alert_rules(stack, fleet, tmp_path):
    Driver(fleet, seed=3).scans(["prom"], 13)
    fleet.session.put("pact/promjunk/scan", b"\xc1 not msgpack")  # one rejection, so its counter has a series
    monitor = f"http://127.0.0.1:{stack.metrics_port}"

    def complete() -> dict | None:  # a robot's counters, a rejection, the backbone's build info
        got = scrape(monitor)
        labels = [dict(labels) for name, labels in got if name in ("pact_build_info", "pact_rejected_messages_total")]
        rejected = any(d.get("code") == "garbage" for d in labels)
        built = any(d.get("role") == "backbone" and d.get("bundle") for d in labels)
        return got if ("pact_scans_total", frozenset({("robot", "prom")})) in got and rejected and built else None

    names = {name for name, _ in wait_until(complete, 10, "the monitor to export the robot and the backbone")}
    for url in (monitor, stack.url):
        checked = promtool("check", "metrics", stdin=httpx.get(f"{url}/metrics", timeout=5).text)
        assert checked.returncode == 0, f"{url}: {checked.stdout}{checked.stderr}"
    rules = promtool("check", "rules", str(PROMETHEUS / "alerts.yml"))
    assert rules.returncode == 0, rules.stdout + rules.stderr
    used = set(re.findall(r"\bpact_\w+", (PROMETHEUS / "alerts.yml").read_text()))
    assert used <= names, f"the rules read metrics the monitor does not export: {used - names}"
    for name in ("prometheus.yml", "alerts.yml"):
        shutil.copy(PROMETHEUS / name, tmp_path)
    (tmp_path / "gateway-token").write_text("token\n")  # the scrape config reads the gateway's token from it
    config = promtool("check", "config", str(tmp_path / "prometheus.yml"))
    assert config.returncode == 0, config.stdout + config.stderr


def test_head_replicas_share_robots_and_a_killed_head_is_taken_over_and_restarts(stack, fleet):
    # 12 robots: replica ids are random, and with 12 the chance that rendezvous hashing gives
    # every robot to one replica is 2 / 2**12 (it was 3% with 6 robots, and that flaked).
    robots = [f"h{i}" for i in range(12)]
    stack.procs["policy2"] = stack.procs.pop("policy")
    stack.start("policy")  # a second replica
    wait_until(
        lambda: len(httpx.get(f"{stack.url}/healthz", timeout=5).json()["heads"]["policy"]) == 2,
        30,
        "two policy replicas",
    )
    live = set(httpx.get(f"{stack.url}/healthz", timeout=5).json()["heads"]["policy"])
    time.sleep(JOIN_GRACE_S)  # a joiner owns nothing in its grace: by design, its robots' outputs there are lost
    d = Driver(fleet, seed=13)
    d.scans(robots, 10)
    d.wait_outputs(robots, topics=("action",))
    watch_for_strays()
    for r in robots:
        actions = fleet.outputs(r, "action")
        assert [a.seq for a in actions] == list(range(10)), "doubled or missing outputs with two replicas"
        assert {a.replica for a in actions} == {rendezvous_owner(r, live)}  # its owner, and only it
    assert {rendezvous_owner(r, live) for r in robots} == live  # both replicas serve some robots
    stack.stop("policy2", sig="kill")
    wait_until(
        lambda: len(httpx.get(f"{stack.url}/healthz", timeout=5).json()["heads"]["policy"]) == 1,
        30,
        "the killed replica's liveliness token to go",
    )
    d.scans(robots, 5)
    d.wait_outputs(robots, topics=("action",))  # the survivor took every robot over
    stack.stop("policy", sig="kill")
    d.scans(robots, 3)
    watch_for_strays()
    assert all(fleet.count(r, "action") == 15 for r in robots)  # no policy head, no actions
    stack.start("policy")
    wait_until(stack.healthy, 30, "the restarted policy head")
    d.scans(robots, 3)
    wait_until(lambda: all(fleet.outputs(r, "action")[-1].seq == 20 for r in robots), 10, "actions to resume")


def test_backbone_restart_and_robots_recover(stack, fleet, openapi):
    d = Driver(fleet, seed=17)
    d.scans(["phoenix"], 5)
    d.wait_outputs(["phoenix"], topics=("action",))
    assert stack.stop("backbone", sig="kill") != 0
    r = post_predict(stack.url, d.sent["phoenix"])  # nobody answers the gateway's query
    assert r.status_code == 503, r.text
    assert_documented(openapi, "/predict", "post", r)
    stack.start("backbone")
    wait_until(stack.healthy, 30, "the restarted backbone")
    wait_until(
        lambda: fleet.publishers["phoenix"].matching_status.matching and fleet.links() >= len(stack.procs),
        30,
        "the robot's links to the new backbone",
    )
    d.scans(["phoenix"], 10)
    wait_until(lambda: fleet.outputs("phoenix", "action")[-1].seq == 14, 10, "actions after the restart")
    sessions = {e.session for e in fleet.outputs("phoenix", "embedding")}
    assert len(sessions) == 2  # the new backbone started a new window
