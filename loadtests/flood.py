"""Robots that misbehave beside the measured fleet (`python loadtests/latency.py --secure
--flood`): each floods its own key with its own certificate, from a process of its own so the
load generator's robots keep their pace. What the others see is the measurement.

- ``flood-junk`` sends 1 MiB of zeros 100 times a second (the router's size limit drops it);
- ``flood-fast`` sends valid scans, numbered, at 2 kHz (the backbone's per-robot limit rejects
  the excess as ``rate_limited``; the router's rate limit is off in this deployment, as by default).
"""

from __future__ import annotations

import contextlib
import multiprocessing
import time
from collections.abc import Iterator
from pathlib import Path

# Robot id -> (payload bytes, 0 for a valid scan; messages a second).
FLOODERS: dict[str, tuple[int, float]] = {"flood-junk": (1 << 20, 100.0), "flood-fast": (0, 2000.0)}


def flood(port: int, security: str, robot: str, junk_bytes: int, rate_hz: float, stop, report) -> None:
    """One flooding robot until ``stop`` is set; its totals go into ``report[robot]``."""
    import numpy as np

    from clients.stack import join_options
    from server import protocol as p
    from server.transport import open_session

    session = open_session(join_options(port, Path(security), robot))
    try:
        publisher = session.declare_publisher(p.scan_key(robot))
        ranges = np.full(720, 4.0, np.float32)
        junk = b"\x00" * junk_bytes
        sent, start = 0, time.monotonic()
        while not stop.is_set():
            payload = junk if junk_bytes else p.encode_scan(p.full_circle_scan(sent, ranges, [0.0]))
            publisher.put(payload)
            sent += 1
            time.sleep(max(0.0, start + sent / rate_hz - time.monotonic()))
        seconds = time.monotonic() - start
        report[robot] = {"bytes": len(payload), "target_hz": rate_hz, "sent": sent, "rate_hz": round(sent / seconds, 1)}
    finally:
        session.close()


@contextlib.contextmanager
def flooding(port: int, security: Path) -> Iterator[dict]:
    """:data:`FLOODERS` flooding the stack on ``port`` while the block runs; yields their
    totals (filled in when the block ends)."""
    spawn = multiprocessing.get_context("spawn")
    with spawn.Manager() as manager:
        stop, report = manager.Event(), manager.dict()
        workers = [
            spawn.Process(target=flood, args=(port, str(security), robot, junk, hz, stop, report), daemon=True)
            for robot, (junk, hz) in FLOODERS.items()
        ]
        for worker in workers:
            worker.start()
        totals: dict = {}
        try:
            yield totals
        finally:
            stop.set()
            for worker in workers:
                worker.join(15)
                if worker.is_alive():
                    worker.kill()
            totals.update(dict(report))
