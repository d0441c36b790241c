"""A multi-host network on one machine: a server host and N robot hosts, as Linux network namespaces.

Each robot host has its own link to the server host (a veth pair: ``eth0`` in the robot's
namespace, ``r<i>`` in the server's), addressed 10.77.<i>.2 (robot) and 10.77.<i>.1 (server).
On a robot's link, the kernel does what it can do here: random loss and outages with ``nft``
at each end's ingress (as the air loses frames), a bandwidth cap with ``tc tbf`` on both ends.
This kernel has no ``netem``, so delay and jitter come from a relay in user space on the server
host (loadtests/netrelay.py), which a robot on a link with delay dials instead of the router.

Everything is named ``pactnb-<pid>-…`` after the process that made it: :func:`remove_stale`
removes what a killed run left (its pid is gone), and :class:`NetBed` removes its own on exit,
on SIGTERM and on Ctrl-C. Root is needed; :func:`check_available` says so in one line.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

PREFIX = "pactnb-"
ETC_NETNS = Path("/etc/netns")  # `ip netns exec NS` bind-mounts /etc/netns/NS/* over /etc/*
ROUTER_NAME = "pact-router"  # the name robots dial (their hosts file maps it to their link's server end)


@dataclass(frozen=True)
class LinkProfile:
    """What a robot's link does. ``rtt_ms`` ± ``jitter_ms``: added round trip (half each way, by
    the relay); ``loss``: the chance that a packet is dropped, each direction; with
    ``burst_loss``, each such drop starts a burst (Gilbert-Elliott, counted in packets): each
    packet after it ends the burst with chance ``burst_end``, else is lost with chance
    ``burst_loss``, so a burst loses (1 - burst_end) x burst_loss / burst_end more packets on
    average; ``rate_kbit``: a bandwidth cap each direction (0: none)."""

    name: str
    rtt_ms: float = 0.0
    jitter_ms: float = 0.0
    loss: float = 0.0
    burst_loss: float = 0.0
    burst_end: float = 1.0
    rate_kbit: int = 0
    about: str = ""


PROFILES = {
    p.name: p
    for p in (
        LinkProfile("lan", rtt_ms=0.2, about="wired LAN: 0.2 ms, no loss"),
        LinkProfile("wifi", rtt_ms=5.0, jitter_ms=2.0, loss=0.005, about="Wi-Fi: 5 ± 2 ms, 0.5 % loss"),
        # A burst loses 1 more packet on average (0.75 x 1/3 / 0.25): 3 % in all, and the packet
        # after a loss is lost with 25 % (0.75 x 1/3).
        LinkProfile(
            "poor-wifi",
            rtt_ms=30.0,
            jitter_ms=10.0,
            loss=0.015,
            burst_loss=1 / 3,
            burst_end=0.25,
            about="far from the access point: 30 ± 10 ms, 3 % loss in bursts (after a loss, 25 %)",
        ),
        LinkProfile("narrow", rate_kbit=1000, about="1 Mbit/s, no added delay"),
    )
}


# TCP on a lossy, narrow link, as docs/deploy.md#real-networks recommends for robots and the
# server (measured with loadtests/network.py and chaos.py --links): retransmit a lost segment
# after about 10 ms, not Linux's 200 ms floor (on Wi-Fi's 0.5 % loss that floor alone makes
# 0.4 % of actions late); back off to at most 1 s between retries, not 120 s, so a link that
# comes back is used within a second (kernel 6.15 and later); keep at most 16 kB unsent in a
# socket, so a backlog waits in Zenoh's queues, by priority.
RECOMMENDED_SYSCTLS = {
    "net.ipv4.tcp_rto_min_us": 10_000,
    "net.ipv4.tcp_rto_max_ms": 1_000,
    "net.ipv4.tcp_notsent_lowat": 16_384,
}


def enter(netns: str) -> None:
    """Move this thread (and the threads it starts later) onto that host: open Zenoh sessions
    after this, so their runtime's threads are born there too."""
    import ctypes

    clone_newnet = 0x40000000
    libc = ctypes.CDLL(None, use_errno=True)
    fd = os.open(f"/run/netns/{netns}", os.O_RDONLY)
    try:
        if libc.setns(fd, clone_newnet) != 0:
            raise NetBedError(f"cannot enter {netns}: {os.strerror(ctypes.get_errno())}")
    finally:
        os.close(fd)


class NetBedError(RuntimeError):
    """The test bed cannot be built here (one line: why)."""


def run(args: Sequence[str], netns: str | None = None, check: bool = True, stdin: str | None = None) -> str:
    """One command (in ``netns``), its stdout; NetBedError with its stderr when it fails."""
    command = (["ip", "netns", "exec", netns] if netns else []) + list(args)
    done = subprocess.run(command, input=stdin, capture_output=True, text=True)
    if check and done.returncode != 0:
        raise NetBedError(f"{' '.join(command)}: {done.stderr.strip() or done.returncode}")
    return done.stdout


def check_available() -> None:
    """NetBedError unless this process may make namespaces, links and nft rules."""
    if os.geteuid() != 0:
        raise NetBedError("the network test bed needs root (network namespaces, veth links, nft)")
    for tool, package in (("ip", "iproute2"), ("tc", "iproute2"), ("nft", "nftables"), ("sysctl", "procps")):
        if shutil.which(tool) is None:
            raise NetBedError(f"the network test bed needs {tool!r} (Debian: apt install {package})")


def remove_stale() -> list[str]:
    """Remove the namespaces of runs whose process is gone; returns their names."""
    gone = []
    for name in run(["ip", "netns", "list"]).split():
        if not name.startswith(PREFIX):
            continue
        pid = name.removeprefix(PREFIX).split("-")[0]
        if pid.isdigit() and not Path(f"/proc/{pid}").exists():
            _remove_netns(name)
            gone.append(name)
    return gone


def _remove_netns(name: str) -> None:
    """Kill what still runs on that host (a killed run's servers and robots), then remove it."""
    for pid in run(["ip", "netns", "pids", name], check=False).split():
        if int(pid) == os.getpid():  # this process, moved onto the host (:func:`enter`)
            continue
        with contextlib.suppress(ProcessLookupError):
            os.kill(int(pid), signal.SIGKILL)
    run(["ip", "netns", "del", name], check=False)
    shutil.rmtree(ETC_NETNS / name, ignore_errors=True)


def nft_ingress_rules(table: str, device: str, loss: float, burst_loss: float = 0.0, burst_end: float = 1.0) -> str:
    """An nft table dropping each packet that arrives on ``device`` with chance ``loss`` (1:
    every one); with ``burst_loss``, a drop puts the link in a bad state (its name in a set)
    where each packet ends the burst with chance ``burst_end`` (and passes), else is lost with
    chance ``burst_loss``. On the ingress hook, before the host's IP stack, as the air loses a
    frame: a drop on the sender's own output hook would be reported to its TCP, which no radio
    does."""

    def chance(p: float) -> str:
        return f"numgen random mod 10000 < {round(p * 10_000)}"

    hook = f'type filter hook ingress device "{device}" priority 0'
    if loss >= 1:
        rules = ["drop"]
    elif burst_loss <= 0:
        rules = [f"{chance(loss)} drop"]
    else:
        rules = [
            f"iifname @bad {chance(burst_end)} delete @bad {{ iifname }} accept",
            f"iifname @bad {chance(burst_loss)} drop",
            "iifname @bad accept",
            f"{chance(loss)} add @bad {{ iifname }} drop",
        ]
    body = "".join(f"    {rule}\n" for rule in [f"{hook};", *rules])
    bad = "  set bad { type ifname; flags dynamic; }\n" if burst_loss > 0 else ""
    return f"table netdev {table} {{\n{bad}  chain in {{\n{body}  }}\n}}\n"


@dataclass(frozen=True)
class RobotHost:
    index: int
    netns: str
    profile: LinkProfile

    @property
    def address(self) -> str:
        return f"10.77.{self.index}.2"

    @property
    def server_device(self) -> str:
        """The server host's end of this robot's link."""
        return f"r{self.index}"

    @property
    def server_address(self) -> str:
        """The server host's end of this robot's link (the relay listens there)."""
        return f"10.77.{self.index}.1"


class NetBed:
    """The namespaces and links of one run; a context manager that removes them on exit."""

    def __init__(self, profiles: Sequence[LinkProfile], sysctls: dict[str, int] | None = None):
        """``sysctls``: kernel settings every host gets (per namespace: TCP's, for instance)."""
        check_available()
        self.sysctls = sysctls or {}
        if len(profiles) > 250:
            raise NetBedError(f"at most 250 robot hosts, got {len(profiles)}")
        tag = f"{PREFIX}{os.getpid()}"
        self.server = f"{tag}-srv"
        self.robots = [RobotHost(i + 1, f"{tag}-r{i + 1}", p) for i, p in enumerate(profiles)]

    def __enter__(self) -> NetBed:
        remove_stale()
        try:
            self._build()
        except BaseException:
            self.remove()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.remove()

    def _build(self) -> None:
        for netns in (self.server, *(r.netns for r in self.robots)):
            run(["ip", "netns", "add", netns])
            run(["ip", "link", "set", "lo", "up"], netns)
            for key, value in self.sysctls.items():
                if Path("/proc/sys", *key.split(".")).exists():  # (tcp_rto_max_ms: kernel 6.15+)
                    run(["sysctl", "-qw", f"{key}={value}"], netns)
        for robot in self.robots:
            peer = robot.server_device
            run(["ip", "link", "add", peer, "netns", self.server, "type", "veth", "peer", "name", "eth0",
                 "netns", robot.netns])  # fmt: skip
            run(["ip", "addr", "add", f"{robot.server_address}/24", "dev", peer], self.server)
            run(["ip", "link", "set", peer, "up"], self.server)
            run(["ip", "addr", "add", f"{robot.address}/24", "dev", "eth0"], robot.netns)
            run(["ip", "link", "set", "eth0", "up"], robot.netns)
            hosts = ETC_NETNS / robot.netns / "hosts"
            hosts.parent.mkdir(parents=True, exist_ok=True)
            hosts.write_text(f"127.0.0.1 localhost\n{robot.server_address} {ROUTER_NAME}\n")
            self._shape(robot)

    def _shape(self, robot: RobotHost) -> None:
        profile = robot.profile
        if profile.loss > 0:
            self._drop(robot, "pactnb_loss", profile.loss, profile.burst_loss, profile.burst_end)
        if profile.rate_kbit > 0:
            for netns, dev in self._ends(robot):
                tbf = ["rate", f"{profile.rate_kbit}kbit", "burst", "16kb", "latency", "100ms"]
                run(["tc", "qdisc", "add", "dev", dev, "root", "tbf", *tbf], netns)

    def blackout(self, robot: RobotHost, on: bool) -> None:
        """Cut ``robot``'s link entirely (``on``), or give it back."""
        self._fault(robot, "pactnb_blackout", 1.0 if on else None)

    def loss_burst(self, robot: RobotHost, loss: float | None) -> None:
        """Lose ``loss`` more of ``robot``'s packets each way, on top of its profile (None: stop)."""
        self._fault(robot, "pactnb_burst", loss)

    def _fault(self, robot: RobotHost, table: str, loss: float | None) -> None:
        if loss is not None:
            self._drop(robot, table, loss)
        else:
            for netns, device in self._ends(robot):
                run(["nft", "delete", "table", "netdev", f"{table}_{device}"], netns)

    def _ends(self, robot: RobotHost) -> tuple[tuple[str, str], tuple[str, str]]:
        """(namespace, device) of each end of ``robot``'s link."""
        return (robot.netns, "eth0"), (self.server, robot.server_device)

    def _drop(self, robot: RobotHost, table: str, loss: float, burst_loss: float = 0.0, burst_end: float = 1.0) -> None:
        """Lose packets each way on ``robot``'s link (:func:`nft_ingress_rules`): at each end's
        ingress, a table per device (a shared one would chain every link's rule on every packet)."""
        for netns, device in self._ends(robot):
            rules = nft_ingress_rules(f"{table}_{device}", device, loss, burst_loss, burst_end)
            run(["nft", "-f", "-"], netns, stdin=rules)

    def remove(self) -> None:
        for robot in self.robots:
            _remove_netns(robot.netns)
        _remove_netns(self.server)

    def exec_prefix(self, netns: str) -> list[str]:
        """The command prefix that runs a program on that host."""
        return ["ip", "netns", "exec", netns]
