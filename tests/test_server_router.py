"""Client mode towards a router (the multi-host layout): a Python router, the backbone and a
policy head as clients, a robot as a client."""

import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh
from server_fixtures import ROOT, free_port, make_scan, small_bundle, wait_until  # noqa: F401

from server import protocol as p
from server.transport import zenoh_config

pytestmark = pytest.mark.timeout(90)


def test_backbone_and_head_as_clients_of_a_router(small_bundle, tmp_path):  # noqa: F811
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(zenoh_config("router", listen=[endpoint]))
    client = ["--mode", "client", "--connect", endpoint]
    serve = [sys.executable, "-m", "pact", "serve"]
    procs = [
        subprocess.Popen(
            [*serve, "backbone", "--bundle", str(small_bundle), *client],
            cwd=ROOT,
            stdout=open(tmp_path / "backbone.log", "wb"),
            stderr=subprocess.STDOUT,
        ),
        subprocess.Popen(
            [*serve, "head", "policy", "--bundle", str(small_bundle), *client],
            cwd=ROOT,
            stdout=open(tmp_path / "policy.log", "wb"),
            stderr=subprocess.STDOUT,
        ),
    ]
    robot = zenoh.open(zenoh_config("client", connect=[endpoint]))
    try:
        alive = lambda: {str(r.ok.key_expr).split("/")[2] for r in robot.liveliness().get("pact/alive/**") if r.ok}  # noqa: E731
        wait_until(lambda: {"backbone", "head"} <= alive(), 60, "backbone and head behind the router", 0.3)
        rng = np.random.default_rng(0)
        probe = []  # a first robot's scans until it is answered: the route through the router is up
        robot.declare_subscriber(p.output_key("near", "policy"), lambda s: probe.append(s))
        wait_until(
            lambda: robot.put(p.scan_key("near"), p.encode_scan(make_scan(0, rng))) or probe, 30, "a first action"
        )
        actions = []
        sub = robot.declare_subscriber(p.output_key("far", "policy"), lambda s: actions.append(s.payload.to_bytes()))
        pub = robot.declare_publisher(p.scan_key("far"))
        for seq in range(10):
            pub.put(p.encode_scan(make_scan(seq, rng)))
            time.sleep(1 / 13)
        wait_until(lambda: len(actions) == 10, 10, "ten actions through the router")
        assert [p.decode_action(a).seq for a in actions] == list(range(10))
        sub.undeclare()
    finally:
        robot.close()
        for proc in procs:
            proc.terminate()
        codes = [proc.wait(20) for proc in procs]
        router.close()
    assert codes == [0, 0], (tmp_path / "backbone.log").read_text()[-2000:]
