"""A quick latency probe: N simulated robots publish random scans at a rate and time every
scan published -> action received (one clock: this process's), then print percentiles.

    python -m server.probe --connect tcp/127.0.0.1:7447 --robots 1 --scans 300

It is a smoke test of a running stack (`pact up`), not the load test (loadtests/ owns that).
"""

from __future__ import annotations

import argparse
import math
import threading
import time

import numpy as np

from server import protocol as p
from server.transport import EPHEMERAL_ENDPOINT, zenoh_config


def probe(connect: str, robots: int, scans: int, rate_hz: float, beams: int, action_dim: int) -> dict[str, float]:
    import zenoh

    session = zenoh.open(zenoh_config("peer", listen=[EPHEMERAL_ENDPOINT], connect=[connect]))
    try:
        received: dict[tuple[str, int], int] = {}
        stages: list[dict[str, int]] = []
        lock = threading.Lock()

        def on_action(sample) -> None:
            now = time.time_ns()
            out = p.decode_action(sample.payload.to_bytes())
            with lock:
                received[(out.robot, out.seq)] = now
                stages.append(out.stamps)

        names = [f"probe{i}" for i in range(robots)]
        subs = [session.declare_subscriber(p.output_key(n, "policy"), on_action) for n in names]
        pubs = {n: session.declare_publisher(p.scan_key(n), express=True) for n in names}
        time.sleep(1.0)
        rng = np.random.default_rng(0)
        sent: dict[tuple[str, int], int] = {}
        period = 1.0 / rate_hz
        start = time.perf_counter()
        for seq in range(scans):
            for i, name in enumerate(names):
                # Robots spread over the period, as independent LiDARs would be.
                time.sleep(max(0.0, start + (seq + i / robots) * period - time.perf_counter()))
                ranges = rng.uniform(0.3, 9.5, beams).astype(np.float32)
                scan = p.full_circle_scan(seq, ranges, np.full(action_dim, 0.01 * math.sin(seq)))
                scan.sent_ns = time.time_ns()
                pubs[name].put(p.encode_scan(scan))
                sent[(name, seq)] = scan.sent_ns
        time.sleep(1.0)
        for s in subs:
            s.undeclare()
        with lock:
            latencies = np.array([(received[k] - t) / 1e6 for k, t in sent.items() if k in received])
            gaps = stage_medians(stages)
        warm = latencies[min(len(latencies) // 10, 20) :]  # skip the first scans (first puts, ORT warm-up)
        p50, p95, p99 = np.percentile(warm, [50, 95, 99])
        result = {"sent": len(sent), "received": len(latencies), "p50_ms": p50, "p95_ms": p95, "p99_ms": p99}
        return {**result, "max_ms": warm.max(), **gaps}
    finally:
        session.close()


def stage_medians(stages: list[dict[str, int]]) -> dict[str, float]:
    """Median ms from each stamp to the next (named by the later stamp), over the actions."""
    order = sorted(stages[-1], key=stages[-1].get) if stages else []
    return {
        f"{b}_ms": float(np.median([(s[b] - s[a]) / 1e6 for s in stages if a in s and b in s]))
        for a, b in zip(order, order[1:], strict=False)
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--connect", default="tcp/127.0.0.1:7447")
    parser.add_argument("--robots", type=int, default=1)
    parser.add_argument("--scans", type=int, default=300)
    parser.add_argument("--rate-hz", type=float, default=13.0)
    parser.add_argument("--beams", type=int, default=720)
    parser.add_argument("--action-dim", type=int, default=1)
    args = parser.parse_args()
    result = probe(args.connect, args.robots, args.scans, args.rate_hz, args.beams, args.action_dim)
    print(" ".join(f"{k}={v:.2f}" if isinstance(v, float) else f"{k}={v}" for k, v in result.items()))


if __name__ == "__main__":
    main()
