"""ServiceGroup: every child is gone after a normal exit, a failed start, SIGTERM, Ctrl-C and
even SIGKILL of the parent (real processes, real signals)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from server.supervisor import ServiceError, ServiceGroup, python_command

SLEEPER = [sys.executable, "-c", "import time; time.sleep(120)"]


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie still answers kill(0); it is dead for our purpose.
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except FileNotFoundError:
        return False


def wait_dead(pid: int, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not alive(pid):
            return True
        time.sleep(0.05)
    return False


def wait_file(path: Path, timeout: float = 20.0) -> str:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.is_file() and path.read_text().strip():
            return path.read_text().strip()
        time.sleep(0.05)
    raise AssertionError(f"{path} never appeared")


def test_stop_all_on_normal_exit_and_exception(tmp_path):
    with ServiceGroup(tmp_path) as group:
        a = group.start("a", SLEEPER)
        b = group.start("b", SLEEPER)
        group.check_alive()
    assert wait_dead(a.process.pid) and wait_dead(b.process.pid)

    with pytest.raises(RuntimeError, match="boom"), ServiceGroup(tmp_path) as group:
        c = group.start("c", SLEEPER)
        raise RuntimeError("boom")
    assert wait_dead(c.process.pid)


def test_grandchildren_are_stopped_with_their_service(tmp_path):
    pid_file = tmp_path / "grandchild.pid"
    spawner = textwrap.dedent(f"""
        import subprocess, sys, time
        p = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
        open({str(pid_file)!r}, "w").write(str(p.pid))
        time.sleep(120)
    """)
    with ServiceGroup(tmp_path) as group:
        group.start("spawner", [sys.executable, "-c", spawner])
        grandchild = int(wait_file(pid_file))
        assert alive(grandchild)
    assert wait_dead(grandchild)


def test_failed_start_reports_the_log_and_leaves_nothing(tmp_path):
    with pytest.raises(ServiceError, match="no such bundle") as err, ServiceGroup(tmp_path) as group:
        sleeper = group.start("ok", SLEEPER)
        group.start("bad", [sys.executable, "-c", "import sys; print('no such bundle'); sys.exit(3)"])
        group.wait_until(lambda: False, timeout_s=20, what="never")
    assert "'bad' exited with code 3" in str(err.value)
    assert wait_dead(sleeper.process.pid)


def test_wait_until_times_out_with_a_clear_message(tmp_path):
    with pytest.raises(ServiceError, match="timed out after 0 s waiting for the moon"), ServiceGroup(tmp_path) as g:
        g.start("s", SLEEPER)
        g.wait_until(lambda: False, timeout_s=0.3, what="the moon")


PARENT = textwrap.dedent("""
    import sys, time
    from server.supervisor import ServiceGroup, handle_termination
    handle_termination()
    with ServiceGroup(sys.argv[1]) as group:
        s = group.start("child", [sys.executable, "-c", "import time; time.sleep(120)"])
        open(sys.argv[2], "w").write(str(s.process.pid))
        time.sleep(120)
""")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGKILL])
def test_no_orphan_when_the_parent_is_signalled(tmp_path, sig):
    pid_file = tmp_path / "child.pid"
    parent = subprocess.Popen([sys.executable, "-c", PARENT, str(tmp_path / "logs"), str(pid_file)])
    try:
        child = int(wait_file(pid_file))
        assert alive(child)
        parent.send_signal(sig)
        parent.wait(20)
        assert wait_dead(child), f"child {child} outlived its parent after {sig.name}"
    finally:
        parent.kill()


HANGS_ON_STOP = textwrap.dedent("""
    import sys, time
    from server.process import stop_event_on_signals
    stop = stop_event_on_signals(exit_within_s=0.5)
    print("ready", flush=True)
    stop.wait()
    time.sleep(120)  # an orderly stop that hangs
""")


def test_a_server_whose_stop_hangs_still_exits_soon_after_the_signal():
    """server.process.stop_event_on_signals: the event is set, and a process that does not get
    out by itself within ``exit_within_s`` is ended (code 1) rather than left running."""
    proc = subprocess.Popen([sys.executable, "-c", HANGS_ON_STOP], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            cwd=Path(__file__).resolve().parent.parent, text=True)  # fmt: skip
    try:
        assert proc.stdout.readline().strip() == "ready"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 1
        assert "exiting now" in proc.stderr.read()
    finally:
        proc.kill()


def test_python_command_uses_this_interpreter():
    assert python_command("pact", "--help") == [sys.executable, "-m", "pact", "--help"]


def test_a_failing_service_is_restarted_with_backoff_until_its_budget_is_spent(tmp_path, caplog):
    import threading

    from server.supervisor import RestartPolicy

    policy = RestartPolicy(backoff_s=0.05, max_backoff_s=0.2, budget=3, window_s=60)
    crash = [sys.executable, "-c", "import sys; print('started', flush=True); sys.exit(3)"]
    with ServiceGroup(tmp_path) as group, caplog.at_level("INFO", "pact.server.supervisor"):
        group.start("flaky", crash)
        group.start("steady", SLEEPER)
        steady = group.get("steady").process.pid
        assert group.supervise(threading.Event(), policy) == 1
        assert alive(steady)  # the others are left alone until the group stops them
    assert (tmp_path / "flaky.log").read_text().count("started") == 4  # the first start and 3 restarts
    assert "restart budget spent" in caplog.text and "restarting it in 0.1 s" in caplog.text


def test_a_service_that_exits_is_not_restarted_under_never(tmp_path):
    import threading

    from server.supervisor import RestartPolicy

    with ServiceGroup(tmp_path) as group:
        group.start("once", [sys.executable, "-c", "pass"])
        assert group.supervise(threading.Event(), RestartPolicy(mode="never")) == 1
        assert (tmp_path / "once.log").exists()
