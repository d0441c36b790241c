"""Start and stop a group of service processes with guaranteed cleanup.

The load test and the demo start the backbone, the head workers and the monitor as separate
processes. Whatever happens to the parent — a normal end, an exception, Ctrl-C, SIGTERM, a
service that fails to start, even SIGKILL of the parent — no child is left behind:

- each child runs in its own session (process group), so stopping it also stops anything it
  spawned, and a terminal's Ctrl-C reaches only the parent, which then stops the children in
  order instead of racing them;
- each child asks the kernel for SIGTERM when its parent dies (``PR_SET_PDEATHSIG``, set by a
  tiny launcher that then execs the real command, because ``preexec_fn`` is unsafe once Zenoh's
  threads run in the parent), the one guarantee that survives a SIGKILL of the parent;
- ``ServiceGroup`` is a context manager whose exit stops every child (SIGTERM, a grace period,
  then SIGKILL of the whole group), and ``handle_termination`` turns SIGTERM/SIGHUP into
  ``SystemExit`` so that exit runs then too.

Children's stdout and stderr go to one log file each, so a full pipe never blocks them and a
failed start can show the tail of its log.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

# Runs as ``python -c LAUNCHER PARENT_PID NICE CMD...``: set the parent-death signal, give up if
# the parent already died before that took effect, apply the nice value (before any thread
# exists, so every thread inherits it), then become CMD (same pid, same session).
_LAUNCHER = """
import ctypes, os, signal, sys
try:
    ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM, 0, 0, 0)  # PR_SET_PDEATHSIG
except (OSError, AttributeError):
    pass
if os.getppid() != int(sys.argv[1]):
    sys.exit(1)
if int(sys.argv[2]):
    os.setpriority(os.PRIO_PROCESS, 0, int(sys.argv[2]))
os.execvp(sys.argv[3], sys.argv[3:])
"""


class ServiceError(RuntimeError):
    """A service that exited or never became ready; the message carries the tail of its log."""


def handle_termination() -> None:
    """Make SIGTERM and SIGHUP raise SystemExit and SIGINT KeyboardInterrupt in the main thread,
    so ``with`` blocks unwind. SIGINT is set explicitly because a process started in the
    background of a non-interactive shell inherits it ignored, and Python then keeps it ignored:
    ``kill -INT`` (or a supervisor's Ctrl-C) would leave the services running."""

    def _raise(signum: int, _frame: object) -> None:
        raise SystemExit(128 + signum)

    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, _raise)
    signal.signal(signal.SIGINT, signal.default_int_handler)


def python_command(module: str, *args: str) -> list[str]:
    """``python -m module args…`` with this interpreter (the project's virtualenv)."""
    return [sys.executable, "-m", module, *args]


@dataclass
class Service:
    name: str
    process: subprocess.Popen
    log_path: Path

    def log_tail(self, lines: int = 30) -> str:
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return ""
        return "\n".join(text.splitlines()[-lines:])

    @property
    def running(self) -> bool:
        return self.process.poll() is None


class ServiceGroup:
    """Child processes that live exactly as long as this object's ``with`` block."""

    def __init__(self, log_dir: str | Path, env: dict[str, str] | None = None, grace_s: float = 5.0, nice: int = 0):
        """``nice``: scheduling priority of every service (0: unchanged; negative needs root)."""
        self.nice = nice
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self.grace_s = grace_s
        self.services: list[Service] = []

    def __enter__(self) -> ServiceGroup:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()

    def start(self, name: str, command: Sequence[str], env: dict[str, str] | None = None) -> Service:
        """Start ``command`` as service ``name``; its output goes to ``<log_dir>/<name>.log``."""
        log_path = self.log_dir / f"{name}.log"
        with open(log_path, "wb") as log:
            process = subprocess.Popen(
                [sys.executable, "-c", _LAUNCHER, str(os.getpid()), str(self.nice), *command],
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                env={**self.env, **(env or {})},
                start_new_session=True,
            )
        service = Service(name, process, log_path)
        self.services.append(service)
        return service

    def check_alive(self) -> None:
        """Raise ServiceError naming the first service that has exited, with its log tail."""
        for s in self.services:
            code = s.process.poll()
            if code is not None:
                raise ServiceError(f"service {s.name!r} exited with code {code}; last log lines:\n{s.log_tail()}")

    def wait_until(self, ready: Callable[[], bool], timeout_s: float, what: str, poll_s: float = 0.1) -> None:
        """Poll ``ready()`` until true; fail early if a service dies, or after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while not ready():
            self.check_alive()
            if time.monotonic() > deadline:
                tails = "\n".join(f"--- {s.name}:\n{s.log_tail(10)}" for s in self.services)
                raise ServiceError(f"timed out after {timeout_s:.0f} s waiting for {what}\n{tails}")
            time.sleep(poll_s)

    def stop(self, service: Service) -> int | None:
        """SIGTERM the service's process group, wait up to the grace period, then SIGKILL it."""
        if service.running:
            _signal_group(service.process, signal.SIGTERM)
            try:
                service.process.wait(self.grace_s)
            except subprocess.TimeoutExpired:
                pass
        # Also reaps anything the service started in its group that outlived it.
        _signal_group(service.process, signal.SIGKILL)
        try:
            return service.process.wait(self.grace_s)
        except subprocess.TimeoutExpired:  # unkillable (D state): nothing more we can do
            return None

    def stop_all(self) -> None:
        """Stop every service, newest first; safe to call twice; Ctrl-C while stopping is held off."""
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if _in_main_thread() else None
        try:
            while self.services:
                self.stop(self.services.pop())
        finally:
            if previous is not None:
                signal.signal(signal.SIGINT, previous)


def _signal_group(process: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(process.pid, sig)  # start_new_session made pid the group id
    except (ProcessLookupError, PermissionError):
        pass


def _in_main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()
