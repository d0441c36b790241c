"""The delay of a robot's link, in user space: a relay that holds each TCP chunk (or UDP datagram,
for QUIC) for half the link's round trip (± jitter) each way, in order, as a slower wire would.

This kernel has no ``netem``, so the network test bed (loadtests/netbed.py) puts this relay on
the server host, listening on each robot link's server end: the robot dials it instead of the
router and the relay forwards to the router. Per link it also answers the robot's probes: TCP
echo through the same delay (``PROBE_PORT``: the round trip) and UDP echo (``LOSS_PORT``: the
loss of the link itself, which nft applies below the relay).
"""

from __future__ import annotations

import asyncio
import contextlib
import random
import socket
import threading
from dataclasses import dataclass
from pathlib import Path

ZENOH_PORT = 7447  # where robots dial the router (through the relay)
PROBE_PORT = 7448  # TCP echo through the link's delay
LOSS_PORT = 7449  # UDP echo, no delay
# asyncio sleeps at least about a millisecond (epoll's resolution): a shorter hold is sent at once.
MIN_SLEEP_S = 0.001
# What the relay may buffer per direction (held chunks, and each socket's receive buffer): little,
# so that the router's own socket to the robot is where a slow link's backlog builds, as it is
# in a deployment, not an endless queue in here.
HOLD_BYTES = 1 << 14


@dataclass(frozen=True)
class Link:
    """One robot's link as the relay serves it: its server-end address and added delay."""

    address: str
    rtt_ms: float
    jitter_ms: float

    @property
    def relayed(self) -> bool:
        """Whether Zenoh goes through the relay (a link with delay) or straight to the router."""
        return self.rtt_ms > 0 or self.jitter_ms > 0


# Round trip added on top of a link's own while a delay spike lasts (address -> ms), as set
# through the control socket (:func:`set_spike`): a fault of loadtests/chaos.py --links.
SPIKES_MS: dict[str, float] = {}


def one_way_s(link: Link, rng: random.Random) -> float:
    """Half the round trip (and of a spike's), ± half the jitter (uniform), never negative."""
    half = (link.rtt_ms + SPIKES_MS.get(link.address, 0.0)) / 2
    return max(0.0, rng.uniform(half - link.jitter_ms / 2, half + link.jitter_ms / 2)) / 1000


async def _pipe(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, link: Link, rng: random.Random) -> None:
    """Copy ``reader`` to ``writer``, each chunk released one delay after it arrived, never
    before the chunk ahead of it (TCP delivers in order). At most ``HOLD_BYTES`` wait in the
    relay: beyond that it stops reading, so a slow link pushes back on the sender as a wire's
    own buffer would, instead of hiding an endless queue in here."""
    loop = asyncio.get_running_loop()
    queue: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue()
    held = 0
    room = asyncio.Event()
    room.set()
    writer.transport.set_write_buffer_limits(high=HOLD_BYTES // 4)

    async def release() -> None:
        nonlocal held
        while True:
            due, data = await queue.get()
            if not data:
                break
            wait = due - loop.time()
            if wait > MIN_SLEEP_S:
                await asyncio.sleep(wait)
            writer.write(data)
            await writer.drain()
            held -= len(data)
            if held < HOLD_BYTES:
                room.set()

    releaser = asyncio.create_task(release())
    last_due = 0.0
    try:
        while data := await reader.read(1 << 14):
            last_due = max(loop.time() + one_way_s(link, rng), last_due)
            held += len(data)
            queue.put_nowait((last_due, data))
            if held >= HOLD_BYTES:
                room.clear()
                await room.wait()
    except ConnectionError:
        pass
    queue.put_nowait((0.0, b""))
    try:
        await releaser
    except ConnectionError:
        pass
    finally:
        writer.close()


class _DelayedSender:
    """Sends datagrams through ``send`` one delay after each arrived, in order; beyond
    ``HOLD_BYTES`` waiting, a datagram is dropped (a full queue on the wire)."""

    def __init__(self, send, link: Link, rng: random.Random):
        self.send, self.link, self.rng = send, link, rng
        self.loop = asyncio.get_running_loop()
        self.last_due = 0.0
        self.held = 0

    def __call__(self, data: bytes) -> None:
        if self.held + len(data) > HOLD_BYTES:
            return
        self.last_due = max(self.loop.time() + one_way_s(self.link, self.rng), self.last_due)
        self.held += len(data)
        self.loop.call_at(self.last_due, self._release, data)

    def _release(self, data: bytes) -> None:
        self.held -= len(data)
        self.send(data)


class _UdpRelay(asyncio.DatagramProtocol):
    """QUIC (UDP) to the router: one upstream socket per robot address, both ways delayed."""

    def __init__(self, router: tuple[str, int], link: Link, rng: random.Random):
        self.router, self.link, self.rng = router, link, rng
        self.upstreams: dict[tuple, _DelayedSender] = {}

    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:
        if addr not in self.upstreams:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.connect(self.router)  # a UDP "connection" is immediate: nothing to wait for
            sock.setblocking(False)
            back = _DelayedSender(lambda reply: self.transport.sendto(reply, addr), self.link, self.rng)
            upstream = _DirectUdp(sock, back)
            asyncio.get_running_loop().add_reader(sock, upstream.readable)
            self.upstreams[addr] = _DelayedSender(upstream.send, self.link, self.rng)
        self.upstreams[addr](data)


class _DirectUdp:
    """One robot's socket towards the router: what it reads goes back through ``back``."""

    def __init__(self, sock: socket.socket, back: _DelayedSender):
        self.sock, self.back = sock, back

    def send(self, data: bytes) -> None:
        with contextlib.suppress(OSError):  # the router is not there (yet): lost, as on a wire
            self.sock.send(data)

    def readable(self) -> None:
        while True:
            try:
                self.back(self.sock.recv(1 << 16))
            except (BlockingIOError, OSError):
                return


def _nodelay(writer: asyncio.StreamWriter) -> None:
    sock = writer.get_extra_info("socket")
    if sock is not None:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)


def _small_buffer_connection(address: tuple[str, int]) -> socket.socket:
    sock = socket.create_connection(address)  # on this host: at once
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, HOLD_BYTES)
    sock.setblocking(False)
    return sock


def _small_buffer_listener(host: str, port: int) -> socket.socket:
    """A listening socket whose connections take at most ``HOLD_BYTES`` unread."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, HOLD_BYTES)
    sock.bind((host, port))
    return sock


def _relay_to(upstream: tuple[str, int], link: Link, rng: random.Random):
    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            up_reader, up_writer = await asyncio.open_connection(sock=_small_buffer_connection(upstream))
        except OSError:
            writer.close()
            return
        _nodelay(writer)
        _nodelay(up_writer)
        await asyncio.gather(_pipe(reader, up_writer, link, rng), _pipe(up_reader, writer, link, rng))

    return handle


async def _echo(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
    _nodelay(writer)
    while data := await reader.read(1 << 16):
        writer.write(data)
        await writer.drain()
    writer.close()


class _UdpEcho(asyncio.DatagramProtocol):
    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:
        self.transport.sendto(data, addr)


class _Control(asyncio.DatagramProtocol):
    """Datagrams ``ADDRESS MS``: add MS of round trip to that link (0: the spike is over)."""

    def datagram_received(self, data: bytes, addr) -> None:
        address, ms = data.decode().split()
        SPIKES_MS[address] = float(ms)


def set_spike(control: Path, address: str, rtt_ms: float) -> None:
    """Tell the relay listening on ``control`` to add ``rtt_ms`` to the link at ``address``
    (a Unix socket: the file system is shared by every network namespace)."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.sendto(f"{address} {rtt_ms}".encode(), str(control))


async def serve_links(links: list[Link], router: tuple[str, int], seed: int = 0, control: Path | None = None) -> list:
    """Listen on every link: Zenoh to ``router`` (on links with delay) and the TCP probe through
    the delay, UDP echo; and on ``control`` (a Unix socket path) for delay spikes."""
    loop = asyncio.get_running_loop()
    if control is not None:
        await loop.create_datagram_endpoint(_Control, local_addr=str(control), family=socket.AF_UNIX)
    echo = await asyncio.start_server(_echo, "127.0.0.1", 0)
    echo_at = echo.sockets[0].getsockname()[:2]
    servers = [echo]
    for i, link in enumerate(links):
        rng = random.Random(seed * 1000 + i)
        for port, upstream in ((ZENOH_PORT, router), (PROBE_PORT, echo_at))[0 if link.relayed else 1 :]:
            listener = _small_buffer_listener(link.address, port)
            servers.append(await asyncio.start_server(_relay_to(upstream, link, rng), sock=listener))
        if link.relayed:  # QUIC: the same port, UDP
            await loop.create_datagram_endpoint(
                lambda link=link, rng=rng: _UdpRelay(router, link, rng), local_addr=(link.address, ZENOH_PORT)
            )
        await loop.create_datagram_endpoint(_UdpEcho, local_addr=(link.address, LOSS_PORT))
    return servers


def start_in_thread(
    links: list[Link], router: tuple[str, int], seed: int = 0, control: Path | None = None
) -> threading.Thread:
    """Run the relay on its own event loop in a daemon thread (it lives as long as the process)."""
    ready = threading.Event()
    failed: list[BaseException] = []

    def main() -> None:
        loop = asyncio.new_event_loop()
        try:
            loop.run_until_complete(serve_links(links, router, seed, control))
        except BaseException as err:  # reported to the starting thread
            failed.append(err)
            ready.set()
            return
        ready.set()
        loop.run_forever()

    thread = threading.Thread(target=main, name="link-relay", daemon=True)
    thread.start()
    ready.wait(10)
    if failed:
        raise failed[0]
    return thread


def main(argv: list[str] | None = None) -> int:
    """Run the relay alone (on a server host of the test bed) until SIGTERM."""
    import argparse
    import json
    import signal

    from server.process import stop_event_on_signals, wait_until_stopped

    parser = argparse.ArgumentParser(description="The delay relay of the network test bed (loadtests/netrelay.py).")
    parser.add_argument("--links", type=Path, required=True, help="JSON list of {address, rtt_ms, jitter_ms}")
    parser.add_argument("--router", required=True, help="HOST:PORT the Zenoh links are relayed to")
    args = parser.parse_args(argv)
    host, _, port = args.router.rpartition(":")
    stop = stop_event_on_signals((signal.SIGTERM,))
    start_in_thread([Link(**link) for link in json.loads(args.links.read_text())], (host, int(port)))
    print("ready", flush=True)
    wait_until_stopped(stop)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
