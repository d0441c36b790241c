"""The compose stack under podman, and what its containers use while robots drive it.

    python loadtests/containers.py --robots 10 --seconds 30 [--json F]

starts docker/compose.yaml with podman-compose (the images from `make images`), drives
``--robots`` simulated robots at 13 Hz from this host, samples every container's CPU time and
memory with `podman stats` once a second, prints per service the CPU (cores, mean and p95) and
the peak memory, and removes the stack. deploy/k8s/'s resource requests come from these numbers
(docs/deploy.md). :class:`ComposeStack` is also what tests/test_images.py runs.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import re
import secrets
import subprocess
import sys
import threading
import time
from pathlib import Path

from clients.stack import free_port

ROOT = Path(__file__).resolve().parents[1]
SERVING_SERVICES = ["router", "backbone", "head-policy", "head-odometry", "head-mapping", "monitor", "gateway"]
RATE_HZ = 13.0


def podman_env() -> dict[str, str]:
    """The environment podman runs in here: docker/podman.conf unless CONTAINERS_CONF says otherwise."""
    return {**os.environ, "CONTAINERS_CONF": os.environ.get("CONTAINERS_CONF", str(ROOT / "docker" / "podman.conf"))}


def podman(*args: str, check: bool = True, timeout: float = 120) -> subprocess.CompletedProcess:
    result = subprocess.run(["podman", *args], capture_output=True, text=True, timeout=timeout, env=podman_env())
    if check and result.returncode != 0:
        raise AssertionError(f"podman {' '.join(args)}: {result.stdout}{result.stderr}")
    return result


class ComposeStack:
    """docker/compose.yaml (plus ``files``' overrides) under podman-compose, on free host ports."""

    def __init__(self, log_dir: Path, files: tuple[str, ...] = ("compose.yaml",), **env: str):
        self.project = f"pact-test-{secrets.token_hex(3)}"
        self.files = [arg for name in files for arg in ("-f", str(ROOT / "docker" / name))]
        self.router_port = free_port()
        self.env = {
            **podman_env(),
            "PACT_GATEWAY_TOKEN": secrets.token_hex(16),
            "PACT_ROUTER_PORT": str(self.router_port),
            "PACT_METRICS_PORT": str(free_port()),
            "PACT_GATEWAY_PORT": str(free_port()),
            **env,
        }
        self.log = log_dir / "compose.log"

    def compose(self, *args: str) -> None:
        argv = [str(Path(sys.executable).parent / "podman-compose"), "-p", self.project, *self.files, *args]
        with open(self.log, "a") as log:
            subprocess.run(argv, check=True, stdout=log, stderr=subprocess.STDOUT, timeout=180, env=self.env)

    def __enter__(self) -> ComposeStack:
        self.compose("up", "-d", "--no-build")
        return self

    def __exit__(self, *exc) -> None:
        self.compose("down", "-t", "2")

    def container(self, service: str) -> str:
        return f"{self.project}_{service}_1"

    def healthy(self, service: str) -> bool:
        """Run the service's HEALTHCHECK now (podman schedules it with systemd timers, which a host
        without systemd has not) and say whether the container is healthy."""
        podman("healthcheck", "run", self.container(service), check=False)
        return self.health(service) == "healthy"

    def health(self, service: str) -> str:
        return podman("inspect", "--format", "{{.State.Health.Status}}", self.container(service)).stdout.strip()

    def wait_healthy(self, timeout_s: float = 90) -> None:
        deadline = time.monotonic() + timeout_s
        for service in SERVING_SERVICES:
            while not self.healthy(service):
                if time.monotonic() > deadline:
                    raise AssertionError(f"{service} not healthy within {timeout_s:.0f} s\n{self.logs()}")
                time.sleep(1.0)

    def restarts(self, service: str) -> int:
        return int(podman("inspect", "--format", "{{.RestartCount}}", self.container(service)).stdout)

    def main_process(self, service: str) -> int:
        """The host pid of the `pact` process in ``service``'s container (under its init)."""
        init = int(podman("inspect", "--format", "{{.State.Pid}}", self.container(service)).stdout)
        children = Path(f"/proc/{init}/task/{init}/children").read_text().split()
        if len(children) != 1:
            raise AssertionError(f"{service}'s init has children {children}")
        return int(children[0])

    def logs(self) -> str:
        out = [self.log.read_text() if self.log.exists() else ""]
        for service in SERVING_SERVICES:
            tail = podman("logs", "--tail", "20", self.container(service), check=False)
            out.append(f"--- {service}\n{tail.stdout}{tail.stderr}")
        return "\n".join(out)


_DURATION = re.compile(r"([\d.]+)(h|m(?!s)|s|ms|µs|us|ns)")
_SECONDS = {"h": 3600.0, "m": 60.0, "s": 1.0, "ms": 1e-3, "µs": 1e-6, "us": 1e-6, "ns": 1e-9}
_BYTES = {"B": 1, "kB": 1e3, "KB": 1e3, "MB": 1e6, "GB": 1e9, "KiB": 1024, "MiB": 1024**2, "GiB": 1024**3}


def go_duration_s(text: str) -> float:
    """`podman stats`' cpu_time, a Go duration ("1m2.5s", "31.4ms"), in seconds."""
    return sum(float(value) * _SECONDS[unit] for value, unit in _DURATION.findall(text))


def size_bytes(text: str) -> float:
    """`podman stats`' "3.498MB" in bytes."""
    value, unit = re.fullmatch(r"([\d.]+)\s*([A-Za-z]+)", text.strip()).groups()
    return float(value) * _BYTES[unit]


def sample(stack: ComposeStack) -> dict[str, tuple[float, float]]:
    """Each service's (CPU seconds so far, memory bytes) now."""
    names = [stack.container(s) for s in SERVING_SERVICES]
    rows = json.loads(podman("stats", "--no-stream", "--format", "json", *names).stdout)
    by_name = {row["name"]: row for row in rows}
    return {
        service: (go_duration_s(by_name[name]["cpu_time"]), size_bytes(by_name[name]["mem_usage"].split("/")[0]))
        for service, name in zip(SERVING_SERVICES, names, strict=True)
        if name in by_name
    }


def usage(samples: list[tuple[float, dict[str, tuple[float, float]]]]) -> dict[str, dict[str, float]]:
    """Per service: mean and p95 cores over the sampling intervals, peak memory (MiB)."""
    import numpy as np

    out = {}
    for service in SERVING_SERVICES:
        points = [(t, s[service]) for t, s in samples if service in s]
        cores = [(b[0] - a[0]) / (tb - ta) for (ta, a), (tb, b) in itertools.pairwise(points) if tb > ta]
        out[service] = {
            "cpu_mean_cores": float(np.mean(cores)) if cores else 0.0,
            "cpu_p95_cores": float(np.percentile(cores, 95)) if cores else 0.0,
            "memory_peak_mib": max(m for _, (_, m) in points) / 2**20 if points else 0.0,
        }
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--robots", type=int, default=10, help="simulated robots at 13 Hz (default 10)")
    parser.add_argument("--seconds", type=float, default=30.0, help="how long they drive (default 30)")
    parser.add_argument("--json", type=Path, help="write the numbers here")
    args = parser.parse_args(argv)
    if podman("image", "exists", "pact-serving:latest", check=False).returncode != 0:
        print("containers: no pact-serving:latest image; run `make images` first", file=sys.stderr)
        return 2

    from tqdm import tqdm

    from loadtests.traffic import Fleet, scan_pool
    from server.transport import ZenohOptions, open_session

    pool = scan_pool(trajectories=4, steps=200)
    log_dir = Path(os.environ.get("TMPDIR", "/tmp"))
    with ComposeStack(log_dir) as stack:
        stack.wait_healthy()
        session = open_session(ZenohOptions(mode="client", connect=[f"tcp/127.0.0.1:{stack.router_port}"]))
        try:
            fleet = Fleet(session, [f"c{i}" for i in range(args.robots)], pool, RATE_HZ)
            samples, stop = [], threading.Event()

            def sampler() -> None:
                while not stop.wait(1.0):
                    samples.append((time.monotonic(), sample(stack)))

            thread = threading.Thread(target=sampler, daemon=True)
            with tqdm(total=round(args.seconds), desc=f"{args.robots} robots", unit="s") as bar:
                thread.start()
                fleet.run(args.seconds, on_tick=lambda t: bar.update(round(t) - bar.n))
            stop.set()
            thread.join()
            logs = fleet.collect(linger_s=1.0)
        finally:
            session.close()
    sent = sum(len(log.sent_ns) for log in logs)
    answered = sum(len(log.replies) for log in logs)
    result = {
        "robots": args.robots,
        "seconds": args.seconds,
        "sent": sent,
        "answered": answered,
        "usage": usage(samples),
    }
    print(f"{args.robots} robots x {args.seconds:g} s at {RATE_HZ:g} Hz: {answered} of {sent} scans answered")
    print(f"{'service':14s} {'cpu mean':>9s} {'cpu p95':>8s} {'mem peak':>9s}")
    for service, row in result["usage"].items():
        cpu = f"{row['cpu_mean_cores']:8.2f}c {row['cpu_p95_cores']:7.2f}c"
        print(f"{service:14s} {cpu} {row['memory_peak_mib']:6.0f} MiB")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
