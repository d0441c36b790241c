"""The network test bed (loadtests/netbed.py, netrelay.py, network.py) on real namespaces.

Root is needed (CI has it); without it these tests skip with the reason. The short runs of
loadtests/network.py are slow tests; the long profiles are benchmarks (docs/deploy.md)."""

from __future__ import annotations

import json
import os
import signal
import statistics
import subprocess
import sys
from pathlib import Path

import pytest

from loadtests.netbed import ETC_NETNS, PREFIX, LinkProfile, NetBed, nft_ingress_rules, remove_stale, run

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(os.geteuid() != 0, reason="network namespaces need root")


def namespaces() -> set[str]:
    return {n for n in run(["ip", "netns", "list"]).split() if n.startswith(PREFIX)}


def probe(bed: NetBed, netns: str, call: str):
    """What the robot probe ``call`` (of loadtests/netrobot.py) measures on that host."""
    code = f"import json; from loadtests.netrobot import *; print(json.dumps({call}))"
    command = [*bed.exec_prefix(netns), sys.executable, "-c", code]
    done = subprocess.run(command, capture_output=True, text=True, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout)


def test_loss_is_dropped_at_a_link_ends_ingress_never_at_a_senders_output():
    rules = nft_ingress_rules("t_r1", "r1", 0.005)
    assert 'hook ingress device "r1"' in rules and "mod 10000 < 50 drop" in rules
    assert "numgen" not in nft_ingress_rules("t_r1", "r1", 1.0)  # an outage drops every packet
    bursty = nft_ingress_rules("t_r1", "r1", 0.015, burst_loss=1 / 3, burst_end=0.25)
    assert "mod 10000 < 150 add @bad" in bursty and "@bad numgen random mod 10000 < 3333 drop" in bursty


def test_each_link_is_what_its_profile_says_and_the_bed_leaves_nothing_behind(tmp_path):
    """Two robot hosts, one on a 20 ± 4 ms link losing 5 % each way in bursts (2.5 % of packets
    start one, a burst loses one more on average), one on a plain link: the robots' own probes
    measure that; a blackout cuts one link both ways and gives it back."""
    slow = LinkProfile("slow", rtt_ms=20.0, jitter_ms=4.0, loss=0.025, burst_loss=1 / 3, burst_end=0.25)
    profiles = [slow, LinkProfile("plain", rtt_ms=0.2)]
    with NetBed(profiles) as bed:
        links = [{"address": r.server_address, "rtt_ms": r.profile.rtt_ms, "jitter_ms": r.profile.jitter_ms}
                 for r in bed.robots]  # fmt: skip
        (tmp_path / "links.json").write_text(json.dumps(links))
        relay_cmd = [sys.executable, "-m", "loadtests.netrelay", "--links", str(tmp_path / "links.json")]
        relay = subprocess.Popen([*bed.exec_prefix(bed.server), *relay_cmd, "--router", "127.0.0.1:1"],
                                 stdout=subprocess.PIPE, text=True, cwd=ROOT)  # fmt: skip
        try:
            assert relay.stdout.readline().strip() == "ready"
            both = "[probe_round_trip('pact-router'), probe_loss('pact-router', 2000)]"
            slow_rtts, slow_loss = probe(bed, bed.robots[0].netns, both)
            plain_rtts, plain_loss = probe(bed, bed.robots[1].netns, both)
            assert 17 <= statistics.median(slow_rtts) <= 26, statistics.median(slow_rtts)
            assert statistics.median(plain_rtts) < 3
            assert 0.025 <= slow_loss <= 0.08 and plain_loss < 0.005  # (an echo later than 50 ms reads as lost)
            bed.blackout(bed.robots[1], True)
            assert probe(bed, bed.robots[1].netns, "probe_loss('pact-router', 50, 0.01)") == 1.0
            bed.blackout(bed.robots[1], False)
            assert probe(bed, bed.robots[1].netns, "probe_loss('pact-router', 50)") < 0.1
        finally:
            relay.terminate()
            relay.wait(10)
        made = {bed.server, *(r.netns for r in bed.robots)}
        assert made <= namespaces()
    assert not made & namespaces()
    assert not any((ETC_NETNS / n).exists() for n in made)


def test_a_killed_runs_hosts_are_removed_by_the_next_run():
    code = "import time; from loadtests.netbed import *; bed = NetBed([PROFILES['lan']]).__enter__(); "
    code += "print(bed.server, flush=True); time.sleep(60)"
    orphan = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    server = orphan.stdout.readline().strip()
    assert server in namespaces()
    orphan.send_signal(signal.SIGKILL)
    orphan.wait(10)
    assert server in namespaces()  # a SIGKILL leaves it
    assert server in remove_stale()
    assert server not in namespaces()


@pytest.mark.slow
def test_two_robots_on_wifi_are_answered_and_never_given_a_wrong_action(tmp_path):
    from loadtests import network

    out = tmp_path / "wifi.json"
    code = network.main(["--robots", "2", "--profile", "wifi", "--duration", "8", "--json", str(out)])
    assert code == 0
    phase = json.loads(out.read_text())["phases"]["wifi"]
    assert phase["fleet"]["wrong"] == 0
    for robot in phase["robots"].values():
        assert robot["answered"] >= 0.9 * robot["sent"] and 3 <= robot["link"]["rtt_ms_p50"] <= 10


@pytest.mark.slow
def test_a_robot_whose_link_goes_dark_stops_and_drives_again_and_no_other_robot_misses(tmp_path):
    from loadtests import network

    out = tmp_path / "blackout.json"
    assert network.main(["--robots", "2", "--profile", "blackout", "--duration", "10", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    b = result["phases"]["blackout"]["blackout"]
    assert b["outage_s"] >= network.BLACKOUT_S
    # The stop comes when the newest action is older than the deadline (plus this machine's
    # scheduling slack); the figure itself is the benchmark's.
    assert b["stopped_after_last_action_ms"] <= b["deadline_ms"] + 20
    assert b["resumed_after_link_back_s"] <= network.RESUME_WITHIN_S
    assert b["others_missed"] == 0 and result["phases"]["blackout"]["fleet"]["wrong"] == 0


@pytest.mark.slow
def test_link_faults_leave_no_wrong_output_and_every_robot_acts_again_soon(tmp_path):
    """chaos.py --links: a loss burst, a delay spike and a blackout of the fleet's link, and the
    backbone's host cut off from the router's, each for 2 s; --check holds (0 wrong outputs,
    acting again within 1 s of the link's return). Run as a process: it moves onto the fleet's
    host (its network namespace), which this test process must not."""
    from loadtests.chaos import LINK_FAULTS

    out = tmp_path / "chaos.json"
    command = [sys.executable, str(ROOT / "loadtests" / "chaos.py"), "--links", "--robots", "2", "--observe", "3"]
    done = subprocess.run([*command, "--settle", "1", "--check", "--json", str(out)], capture_output=True, text=True)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    faults = json.loads(out.read_text())["faults"]
    assert set(LINK_FAULTS) <= set(faults)
    assert all(f["wrong_outputs"]["total"] == 0 for f in faults.values())
