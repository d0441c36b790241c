"""Every server stops on SIGTERM even when the kernel hands the signal to a Zenoh thread.

`kill` (and `docker stop`) signal the process, and the kernel may deliver to any thread that does
not block the signal: often one of Zenoh's Rust threads rather than Python's main thread. The
test makes that case certain by directing SIGTERM at a non-main thread with tgkill(2).
"""

from __future__ import annotations

import ctypes
import os
import platform
import signal
import subprocess
import sys

import pytest
from server_fixtures import ROOT, free_port, small_bundle, wait_until  # noqa: F401

from server.health import live_instances
from server.transport import ZenohOptions

pytestmark = [
    pytest.mark.timeout(150),
    pytest.mark.skipif(platform.system() != "Linux", reason="tgkill and /proc are Linux's"),
]

SYS_TGKILL = {"x86_64": 234, "aarch64": 131}


def blocks(pid: int, tid: int, signum: int) -> bool:
    """Whether thread ``tid`` of ``pid`` has ``signum`` in its blocked mask (/proc's SigBlk)."""
    for line in open(f"/proc/{pid}/task/{tid}/status"):
        if line.startswith("SigBlk:"):
            return bool(int(line.split()[1], 16) >> (signum - 1) & 1)
    raise AssertionError(f"no SigBlk for thread {tid}")


def sigterm_a_non_main_thread(pid: int) -> int:
    """Send SIGTERM to one thread of ``pid`` other than its main thread; return that thread's id."""
    tids = [int(t) for t in os.listdir(f"/proc/{pid}/task") if int(t) != pid]
    tid = next(t for t in sorted(tids, reverse=True) if not blocks(pid, t, signal.SIGTERM))
    libc = ctypes.CDLL("libc.so.6", use_errno=True)
    assert libc.syscall(SYS_TGKILL[platform.machine()], pid, tid, signal.SIGTERM) == 0, os.strerror(ctypes.get_errno())
    return tid


def test_each_server_stops_on_a_sigterm_delivered_to_another_thread(small_bundle, tmp_path):  # noqa: F811
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    client = ["--mode", "client", "--connect", endpoint]
    argvs = {
        "router": ["serve", "router", "--listen", endpoint],
        "backbone": ["serve", "backbone", "--bundle", str(small_bundle), *client],
        "head/policy": ["serve", "head", "policy", "--bundle", str(small_bundle), *client],
        "monitor": ["serve", "monitor", "--metrics-port", str(free_port()), *client],
        "gateway": ["serve", "gateway", "--port", str(free_port()), *client],
    }
    probe = ZenohOptions(mode="client", connect=[endpoint])
    procs: dict[str, subprocess.Popen] = {}
    try:
        for role, argv in argvs.items():
            log = open(tmp_path / f"{role.replace('/', '_')}.log", "wb")
            procs[role] = subprocess.Popen(
                [sys.executable, "-m", "pact", *argv], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT
            )
        for role in argvs:
            wait_until(lambda role=role: live_instances(probe, role, 1.0), 60, f"{role} to be alive", 0.3)
        # The router last: the others' sessions would otherwise be cut from under them.
        for role in [*list(argvs)[1:], "router"]:
            tid = sigterm_a_non_main_thread(procs[role].pid)
            try:
                code = procs[role].wait(15)
            except subprocess.TimeoutExpired:
                pytest.fail(f"{role} ignored a SIGTERM delivered to its thread {tid}")
            assert code == 0, (tmp_path / f"{role.replace('/', '_')}.log").read_text()[-2000:]
    finally:
        for proc in procs.values():
            proc.kill()
            proc.wait()


STUCK = """
import threading
from server.transport import close_and_exit

class Stuck:  # a session whose close waits on an event nobody sets, as a close on a dead link can
    def close(self):
        threading.Event().wait()

threading.Thread(target=threading.Event().wait).start()  # a non-daemon thread that never ends
try:
    {body}
finally:
    close_and_exit(Stuck(), within_s=0.5)
"""


@pytest.mark.parametrize(("body", "code"), [("pass", 0), ("raise RuntimeError('the run failed')", 1)])
def test_a_stopping_server_exits_though_its_session_will_not_close(body, code):
    """``close_and_exit`` ends the process past a close that blocks and a thread that never ends
    (zenoh-python's callback threads can outlive a closed session); a failed run exits 1 with
    its traceback."""
    script = STUCK.format(body=body)
    done = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert done.returncode == code, done.stderr
    assert "zenoh session still closing after 0.5 s; exiting" in done.stderr
    assert ("RuntimeError: the run failed" in done.stderr) == (code == 1)
