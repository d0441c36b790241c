"""`pact up` runs every server with no router and stops them all, leaving no orphans."""

import signal
import subprocess
import sys

import httpx
import psutil
import pytest
from server_fixtures import ROOT, free_port, small_bundle, wait_until  # noqa: F401

from server.launch import heads_together_by_default

pytestmark = pytest.mark.timeout(120)


def start_up(bundle, tmp_path, extra: tuple[str, ...] = (), processes: int | None = None):
    """`pact up` with ``extra`` flags; ``processes``: the children it must have (default: the
    backbone, the heads as this machine's default layout has them, monitor, gateway)."""
    processes = processes or (4 if heads_together_by_default() else 6)
    port = free_port()
    argv = [
        sys.executable,
        "-m",
        "pact",
        "up",
        "--bundle",
        str(bundle),
        "--endpoint",
        f"tcp/127.0.0.1:{free_port()}",
        "--gateway-port",
        str(port),
        "--metrics-port",
        str(free_port()),
        *extra,
    ]
    log = open(tmp_path / "up.log", "wb")
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)

    def healthy():
        assert proc.poll() is None, (tmp_path / "up.log").read_text()
        try:
            return httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=2).status_code == 200
        except httpx.HTTPError:
            return False

    wait_until(healthy, 60, "pact up to be healthy", 0.3)
    proc.gateway_url = f"http://127.0.0.1:{port}"
    children = psutil.Process(proc.pid).children(recursive=True)
    assert len(children) == processes  # backbone, three heads (or one process of them), monitor, gateway
    return proc, children


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_pact_up_stops_everything_on_a_signal(small_bundle, tmp_path, sig):  # noqa: F811
    proc, children = start_up(small_bundle, tmp_path)
    proc.send_signal(sig)
    assert proc.wait(30) == 0, (tmp_path / "up.log").read_text()
    gone, alive = psutil.wait_procs(children, timeout=5)
    assert not alive, f"orphans: {alive}"


def test_children_die_with_a_killed_pact_up(small_bundle, tmp_path):  # noqa: F811
    proc, children = start_up(small_bundle, tmp_path)
    proc.kill()
    proc.wait(10)
    gone, alive = psutil.wait_procs(children, timeout=20)
    assert not alive, f"orphans: {alive}"


def test_pact_up_heads_together_is_one_head_process_serving_every_kind(small_bundle, tmp_path):  # noqa: F811
    proc, children = start_up(small_bundle, tmp_path, ("--heads-together",), processes=4)
    heads = [c for c in children if "head" in c.cmdline()]
    assert len(heads) == 1 and {"policy", "odometry", "mapping"} <= set(heads[0].cmdline())
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(30) == 0, (tmp_path / "up.log").read_text()


def test_pact_up_restarts_a_killed_backbone_and_serves_again(small_bundle, tmp_path):  # noqa: F811
    proc, children = start_up(small_bundle, tmp_path)
    backbone = next(c for c in children if "backbone" in c.cmdline())
    backbone.kill()
    log = tmp_path / "up.log"
    wait_until(lambda: "restarted backbone" in log.read_text(), 30, "the backbone's restart")
    wait_until(lambda: httpx.get(f"{proc.gateway_url}/healthz", timeout=2).status_code == 200, 60, "health again", 0.3)
    assert "backbone exited (code -9)" in log.read_text()
    wait_until(lambda: "ALERT backbone is back" in log.read_text(), 30, "the monitor's alerts")
    assert "ALERT no live backbone instance" in log.read_text()
    children = psutil.Process(proc.pid).children(recursive=True)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(30) == 0, log.read_text()
    gone, alive = psutil.wait_procs(children, timeout=5)
    assert not alive, f"orphans: {alive}"


def test_pact_up_restart_never_stops_everything_when_one_dies(small_bundle, tmp_path):  # noqa: F811
    proc, children = start_up(small_bundle, tmp_path, ("--restart", "never"))
    next(c for c in children if "monitor" in c.cmdline()).kill()
    assert proc.wait(30) == 1
    gone, alive = psutil.wait_procs(children, timeout=10)
    assert not alive, f"orphans: {alive}"


def test_the_heads_run_together_on_a_small_machine_and_apart_on_a_big_one(small_bundle, tmp_path):  # noqa: F811
    assert heads_together_by_default(2) and heads_together_by_default(4) and not heads_together_by_default(8)
    proc, children = start_up(small_bundle, tmp_path, ("--heads-apart",), processes=6)
    heads = [c for c in children if "head" in c.cmdline()]
    assert sorted(c.cmdline()[c.cmdline().index("head") + 1] for c in heads) == ["mapping", "odometry", "policy"]
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(30) == 0
