"""Link faults for loadtests/chaos.py (``--links``): the stack split across the network test bed.

Three hosts (loadtests/netbed.py): the server host (router with the access control over mTLS,
heads, monitor, and the delay relay; loadtests/netserver.py ``--backbone-elsewhere``), the
backbone's own host on a LAN link to it, and the fleet's host on a Wi-Fi link, where this
process moves (:func:`loadtests.netbed.enter`) before it opens the robots' sessions, one per
robot with its own certificate. The faults of ``chaos.LINK_FAULTS`` are then injected one at a
time on those links, and chaos.py's own figures and ledger judge them.
"""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

from rich.progress import Progress

from loadtests.bundles import prepare_model
from loadtests.chaos import (
    DELAY_SPIKE_MS,
    LINK_FAULTS,
    LOSS_BURST,
    Fault,
    Fleet,
    all_answered,
    checks,
    run_phase,
    watch_outputs,
)
from loadtests.netbed import PROFILES, RECOMMENDED_SYSCTLS, ROUTER_NAME, NetBed, enter
from loadtests.netrelay import ZENOH_PORT, set_spike
from loadtests.traffic import scan_pool
from server.launch import StackPlan
from server.security.deployment import init_deployment
from server.security.layout import SecurityDir
from server.supervisor import python_command
from server.transport import ZenohOptions, close_within, open_session
from sim.sensor import SCAN_RATE_HZ

READY_TIMEOUT_S = 180.0


class LinkStack:
    """The split stack on the test bed, and the link faults chaos.py injects into it."""

    def __init__(self, work: Path, robots: list[str]):
        self.work, self.robots = work, robots
        self.bundle, _ = prepare_model(0, 0, None, Path("model/default"))
        self.bed = NetBed([PROFILES["wifi"], PROFILES["lan"]], RECOMMENDED_SYSCTLS)
        self.fleet_host, self.backbone_host = self.bed.robots
        # This process dials the router by address (entering a namespace by hand does not bring
        # its hosts file along), so the router's certificate names the fleet link's address too.
        self.security = work / "security"
        hosts = [ROUTER_NAME, self.fleet_host.server_address]
        init_deployment(self.security, robots, router_endpoint=f"tls/{ROUTER_NAME}:{ZENOH_PORT}", hosts=hosts)
        self.control = work / "relay.sock"
        self.processes: list[subprocess.Popen] = []

    def __enter__(self) -> LinkStack:
        self.bed.__enter__()
        try:
            self._start()
        except BaseException:
            self.__exit__()
            raise
        return self

    def _start(self) -> None:
        links = [{"address": r.server_address, "rtt_ms": r.profile.rtt_ms, "jitter_ms": r.profile.jitter_ms}
                 for r in self.bed.robots]  # fmt: skip
        (self.work / "links.json").write_text(json.dumps(links))
        server = self._spawn(self.bed.server, "server", python_command(
            "loadtests.netserver", "--bundle", str(self.bundle), "--security", str(self.security),
            "--links", str(self.work / "links.json"), "--logs", str(self.work / "server-logs"),
            "--control", str(self.control), "--backbone-elsewhere"))  # fmt: skip
        if server.stdout.readline().strip() != "ready":
            raise SystemExit(f"error: the server host did not start; see {self.work}/server.log")
        plan = StackPlan(self.bundle, f"tls/{ROUTER_NAME}:{ZENOH_PORT}", security=self.security)
        self._spawn(self.backbone_host.netns, "backbone", plan.command("backbone"))

    def _spawn(self, netns: str, name: str, command: list[str]) -> subprocess.Popen:
        log = open(self.work / f"{name}.log", "wb")
        process = subprocess.Popen(
            [*self.bed.exec_prefix(netns), *command], stdout=subprocess.PIPE, stderr=log, text=True
        )
        self.processes.append(process)
        return process

    def sessions(self) -> dict:
        """Move onto the fleet's host and open each robot's session there (its certificate)."""
        enter(self.fleet_host.netns)
        layout = SecurityDir(self.security)
        connect = [f"tls/{self.fleet_host.server_address}:{ZENOH_PORT}"]
        return {r: open_session(ZenohOptions(config_file=layout.config(r), connect=connect)) for r in self.robots}

    def link_fault(self, name: str, on: bool) -> None:
        """Start (``on``) or end one of chaos.LINK_FAULTS."""
        if name == "link-loss-burst":
            self.bed.loss_burst(self.fleet_host, LOSS_BURST if on else None)
        elif name == "link-delay-spike":
            set_spike(self.control, self.fleet_host.server_address, DELAY_SPIKE_MS if on else 0.0)
        elif name == "link-blackout":
            self.bed.blackout(self.fleet_host, on)
        elif name == "partition-backbone":
            self.bed.blackout(self.backbone_host, on)
        else:
            raise ValueError(f"no link fault {name!r}")

    def __exit__(self, *exc: object) -> None:
        for process in self.processes:
            process.terminate()
        for process in self.processes:
            try:
                process.wait(30)
            except subprocess.TimeoutExpired:
                process.kill()
        self.bed.__exit__()


def run_links(robots: int, faults: list[str] | None, observe_s: float, settle_s: float, log_dir: Path) -> dict:
    """chaos.py's run, with link faults on the test bed instead of process faults."""
    names = [f"c{i}" for i in range(robots)]
    chosen = ["none-1", *(f for f in LINK_FAULTS if faults is None or f in faults), "none-2"]
    print("simulating the robots' scans and issuing their certificates ...", flush=True)
    pool = scan_pool(trajectories=min(robots, 4), steps=400)
    results: dict = {"robots": robots, "rate_hz": SCAN_RATE_HZ, "observe_s": observe_s, "links": True, "faults": {}}
    with LinkStack(log_dir, names) as stack:
        own = stack.sessions()
        session = next(iter(own.values()))
        fleet = None
        try:
            fleet = Fleet.start(session, pool, names, own=own)
            subscribers = watch_outputs(session, fleet.ledger, own=own)
            deadline = time.monotonic() + READY_TIMEOUT_S
            while not all_answered(fleet):
                if time.monotonic() > deadline:
                    raise SystemExit(f"error: the robots got no answers within {READY_TIMEOUT_S:.0f} s; see {log_dir}")
            time.sleep(settle_s)
            with Progress() as progress:
                task = progress.add_task("link faults", total=len(chosen))
                for name in chosen:
                    progress.update(task, description=name)
                    fault = Fault(name, involved=() if name.startswith("none") else tuple(names))
                    results["faults"][name] = run_phase(stack, fleet, session, fault, observe_s)
                    time.sleep(settle_s)
                    progress.advance(task)
            for s in subscribers:
                s.undeclare()
        finally:
            if fleet is not None:
                fleet.close()
            for s in own.values():
                close_within(s)
    results["checks"] = checks(results["faults"])
    return results
