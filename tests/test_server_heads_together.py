"""Several head kinds in one process (`pact serve head policy odometry mapping`), beside a
second policy replica in a process of its own: to robots, the gateway and the other replica it
is three ordinary head workers."""

import time

import httpx
import numpy as np
import pytest
from server_fixtures import Driver, RobotFleet, Stack, post_predict, small_bundle, wait_until, watch_for_strays  # noqa: F401

from export.bundle import manifest_config, read_manifest
from server.ownership import JOIN_GRACE_S, rendezvous_owner

pytestmark = pytest.mark.timeout(150)


def heads_of(stack: Stack) -> dict[str, list[str]]:
    return httpx.get(f"{stack.url}/healthz", timeout=5).json()["heads"]


def test_one_process_of_all_heads_serves_beside_a_separate_replica(small_bundle, tmp_path):  # noqa: F811
    stack = Stack(small_bundle, tmp_path)
    fleet = None
    try:
        stack.start_all(heads=("heads",))
        stack.start("policy")  # a second policy replica, a process of its own
        wait_until(lambda: len(heads_of(stack)["policy"]) == 2, 30, "two policy replicas")
        time.sleep(JOIN_GRACE_S)  # the joiner owns nothing in its grace (by design: outputs lost there)
        live = heads_of(stack)
        assert len(live["odometry"]) == len(live["mapping"]) == 1

        # 12 robots: each gets one action per scan from its rendezvous owner among the two policy
        # replicas, and a pose and a map for every scan from the combined process.
        fleet = stack.fleet([])
        robots = [f"t{i}" for i in range(12)]
        d = Driver(fleet, seed=21)
        d.scans(robots, 10)
        d.wait_outputs(robots)
        watch_for_strays()
        policy = set(live["policy"])
        for r in robots:
            actions = fleet.outputs(r, "action")
            assert [a.seq for a in actions] == list(range(10)), "doubled or missing actions"
            assert {a.replica for a in actions} == {rendezvous_owner(r, policy)}
            poses = fleet.outputs(r, "pose")
            assert [q.seq for q in poses] == list(range(10)) and sum(q.steps for q in poses) == 9
            assert {q.replica for q in poses} == set(live["odometry"])
            assert [m.seq for m in fleet.outputs(r, "map")] == list(range(10))
        assert {rendezvous_owner(r, policy) for r in robots} == policy  # both replicas serve some robots

        # The gateway's /predict reaches every kind through the combined process's queryables, and
        # its action for the last K scans is the one streamed for the last scan.
        k = manifest_config(read_manifest(small_bundle), small_bundle).context_steps
        r = post_predict(stack.url, d.sent["t0"][-k:])
        assert r.status_code == 200, r.text
        got = r.json()
        assert got["missing_heads"] == [] and set(got["pose"]) >= {"x", "y", "theta"}
        np.testing.assert_allclose(got["action"], fleet.outputs("t0", "action")[-1].action, atol=1e-4)
        assert np.abs(np.asarray(got["map"]["occupancy"]) - fleet.outputs("t0", "map")[-1].occupancy).max() <= 1

        # Killing the combined process leaves the separate replica with every robot's actions.
        stack.stop("heads", sig="kill")
        wait_until(lambda: len(heads_of(stack)["policy"]) == 1, 30, "the killed process's tokens to go")
        d.scans(robots, 3)
        d.wait_outputs(robots, topics=("action",))
        assert all(fleet.count(r, "pose") == 10 for r in robots)  # no odometry head left
    finally:
        if fleet is not None:
            fleet.close()
        codes = stack.stop_all()
    assert all(code == 0 for code in codes.values()), f"servers exited with {codes}"
