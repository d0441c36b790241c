"""Concurrent /predict clients against a running gateway: status codes and latency, on loopback.

Each of ``--clients`` clients (asyncio + httpx, its own connection) POSTs a full window of K
random LaserScans (msgpack, the bundle's beams and action size from ``GET /model``) and sends the
next when the answer arrives, for ``--seconds``; then it prints the p50/p99 latency and the count
of every status code (``error``: no HTTP answer at all). Stops by itself; refuses a gateway
beyond loopback, since this is a load generator.

    python loadtests/gateway_concurrency.py --url http://127.0.0.1:8000 --clients 32 --seconds 20 \
        --json reports/gateway_concurrency.json
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import httpx
import msgpack
import numpy as np

LOOPBACK = {"127.0.0.1", "localhost", "::1"}


def window_body(manifest: dict[str, Any], rng: np.random.Generator) -> bytes:
    """A msgpack /predict body: K steps of the bundle's beam count and action size."""
    steps, beams = manifest["context_steps"], manifest["config"]["scan"]["num_beams"]
    ranges = rng.uniform(0.5, 9.5, (steps, beams)).astype(np.float32)
    actions = rng.uniform(-0.1, 0.1, (steps, manifest["action_dim"])).astype(np.float32)
    return msgpack.packb({"ranges": ranges.tolist(), "actions": actions.tolist()})


async def client(url: str, bodies: list[bytes], until: float, headers: dict[str, str], out: list) -> None:
    """Requests back to back until ``until``; appends (status or "error", seconds) to ``out``."""
    async with httpx.AsyncClient(base_url=url, headers=headers, timeout=30) as http:
        i = 0
        while time.perf_counter() < until:
            start = time.perf_counter()
            try:
                status: int | str = (await http.post("/predict", content=bodies[i % len(bodies)])).status_code
            except httpx.HTTPError:
                status = "error"
            out.append((status, time.perf_counter() - start))
            i += 1


def run(url: str, clients: int = 32, seconds: float = 10.0, token: str | None = None, seed: int = 0) -> dict[str, Any]:
    """Run the load and return its summary (latencies in ms over every answered request)."""
    if urlparse(url).hostname not in LOOPBACK:
        raise ValueError(f"{url} is not on loopback; this load generator only targets this host")
    headers = {"content-type": "application/msgpack", **({"authorization": f"Bearer {token}"} if token else {})}
    manifest = httpx.get(f"{url}/model", headers=headers, timeout=10).raise_for_status().json()
    if manifest["config"].get("observation", "lidar") != "lidar":
        raise ValueError("this load sends LaserScan windows; the gateway serves an rgb bundle")
    rng = np.random.default_rng(seed)
    bodies = [window_body(manifest, rng) for _ in range(8)]
    results: list[tuple[int | str, float]] = []

    async def all_clients() -> None:
        until = time.perf_counter() + seconds
        await asyncio.gather(*(client(url, bodies, until, headers, results) for _ in range(clients)))

    start = time.perf_counter()
    asyncio.run(all_clients())
    elapsed = time.perf_counter() - start
    ms = np.asarray([s for status, s in results if status != "error"]) * 1e3
    p50, p99 = np.percentile(ms, [50, 99]).tolist() if ms.size else (float("nan"),) * 2
    return {
        "url": url,
        "clients": clients,
        "seconds": round(elapsed, 2),
        "requests": len(results),
        "requests_per_s": round(len(results) / elapsed, 1),
        "status": {str(k): n for k, n in sorted(Counter(s for s, _ in results).items(), key=str)},
        "p50_ms": round(p50, 1),
        "p99_ms": round(p99, 1),
        "max_ms": round(float(ms.max()), 1) if ms.size else float("nan"),
    }


def server_errors(summary: dict[str, Any]) -> int:
    """Answers that were 5xx, or no answer at all."""
    return sum(n for code, n in summary["status"].items() if code == "error" or code.startswith("5"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--url", default="http://127.0.0.1:8000", help="the gateway (loopback only)")
    parser.add_argument("--clients", type=int, default=32, help="concurrent clients")
    parser.add_argument("--seconds", type=float, default=20.0, help="how long to send")
    parser.add_argument("--token", default=None, help="the gateway's bearer token, if it has one")
    parser.add_argument("--json", type=Path, default=None, help="write the summary here")
    args = parser.parse_args(argv)
    summary = run(args.url, args.clients, args.seconds, args.token)
    print(
        f"{summary['clients']} clients, {summary['requests']} requests in {summary['seconds']} s "
        f"({summary['requests_per_s']}/s): p50 {summary['p50_ms']} ms, p99 {summary['p99_ms']} ms, "
        f"max {summary['max_ms']} ms; status {summary['status']}"
    )
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary, indent=2) + "\n")
    return 1 if server_errors(summary) else 0


if __name__ == "__main__":
    sys.exit(main())
