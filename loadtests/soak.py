"""A long run at steady load with a changing fleet: does anything grow that should not?

    python loadtests/soak.py --robots 20 --minutes 10 [--json F] [--check]

Serves the default model with a real `pact up` and drives ``--robots`` simulated robots at
13 Hz. Every ``--churn-s`` seconds a quarter of the fleet goes silent and as many new robot ids
join, as robots come and go in a real fleet (each id must be forgotten everywhere once it is
gone). Between rounds it samples every server's resident memory (VmRSS) and open file
descriptors. At the end it reports, per process, RSS after warm-up (the first 30 % of the run:
allocator pools and ONNX Runtime's arenas grow until they have seen the largest batch, which
one CPU spike can make bigger) and at the end, the growth between (judged) and from the first
sample (reported); deadline misses per round; and whether the monitor's /metrics still lists
robots that went silent more than twice its window ago.

``--check`` exits 1 unless: every process grew at most 5 % after warm-up, no process's file
descriptors grew by more than a few, and no forgotten robot is left in the metrics.
"""

from __future__ import annotations

import argparse
import math
import re
import sys
import tempfile
import time
from pathlib import Path

import httpx

from clients.stack import peer_options
from loadtests.bundles import prepare_model
from loadtests.traffic import Fleet, scan_pool
from loadtests.upstack import UpStack, live_instances
from loadtests.verdict import add_report_options, check, conclude
from server.supervisor import ServiceGroup
from server.transport import open_session
from sim.sensor import SCAN_RATE_HZ

RSS_GROWTH_MAX = 0.05
FD_GROWTH_MAX = 8  # sockets come and go with peers; a leak grows with every round
WARMUP_FRACTION = 0.3  # the first 30 % of the run: allocators and ONNX Runtime's arenas reach their peak batch
MONITOR_WINDOW_S = 10.0  # `pact serve monitor --window-s` default: a robot silent that long is forgotten


def process_sample(pid: int) -> dict:
    """VmRSS (MB) and open file descriptors of one process."""
    status = Path(f"/proc/{pid}/status").read_text()
    rss_kb = int(re.search(r"VmRSS:\s+(\d+)", status).group(1))
    return {"rss_mb": round(rss_kb / 1024, 1), "fds": len(list(Path(f"/proc/{pid}/fd").iterdir()))}


def sample(stack: UpStack) -> dict[str, dict]:
    return {role: process_sample(pids[0]) for role, pids in sorted(stack.children().items())}


def robots_in_metrics(port: int) -> set[str]:
    """Robot label values the monitor exports right now."""
    text = httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=5).text
    return set(re.findall(r'^pact_\w+\{[^}]*robot="([^"]+)"', text, re.M))


def misses_of(logs, start_ns: int) -> tuple[int, int]:
    """(deadline misses, scans) of the round: an action later than the budget, or none."""
    budget_ns = 1e9 / SCAN_RATE_HZ
    scans = misses = 0
    for log in logs:
        for seq, sent in log.sent_ns.items():
            if sent < start_ns:
                continue
            scans += 1
            reply = log.replies.get(seq)
            misses += reply is None or reply.received_ns - sent > budget_ns
    return misses, scans


def run(robots: int, minutes: float, churn_s: float, log_dir: Path) -> dict:
    bundle, _ = prepare_model(0, 0, None, Path("model/default"))
    print("simulating the robots' scans ...", flush=True)
    pool = scan_pool(trajectories=4, steps=400)
    rounds = max(2, math.ceil(minutes * 60 / churn_s))
    leaving = max(1, robots // 4)
    fleet_ids = [f"s0-{i}" for i in range(robots)]
    gone: dict[str, float] = {}  # robot -> when it went silent (monotonic)
    result: dict = {"robots": robots, "minutes": minutes, "churn_s": churn_s, "rounds": []}
    with ServiceGroup(log_dir) as group:
        stack = UpStack(group, bundle)
        session = open_session(peer_options(stack.port))
        try:
            group.wait_until(lambda: live_instances(session, "monitor") > 0, 180, "the stack")
            for n in range(rounds):
                fleet = Fleet(session, fleet_ids, pool, SCAN_RATE_HZ, seed=n)
                start_ns = fleet.run(churn_s, on_tick=None)
                logs = fleet.collect(linger_s=0.3)
                fleet.close()
                misses, scans = misses_of(logs, start_ns)
                now = time.monotonic()
                stale = {r for r, t in gone.items() if now - t > 2 * MONITOR_WINDOW_S}
                listed = robots_in_metrics(stack.metrics_port)
                row = {"round": n, "misses": misses, "scans": scans, "processes": sample(stack),
                       "forgotten_still_listed": sorted(stale & listed)}  # fmt: skip
                result["rounds"].append(row)
                print(f"round {n + 1}/{rounds}: {misses}/{scans} misses, "
                      f"{len(stale & listed)} forgotten robots still in /metrics", flush=True)  # fmt: skip
                for robot in fleet_ids[:leaving]:
                    gone[robot] = now
                fleet_ids = fleet_ids[leaving:] + [f"s{n + 1}-{i}" for i in range(leaving)]
        finally:
            session.close()
    warmup_rounds = max(0, math.ceil(WARMUP_FRACTION * rounds) - 1)  # the sample that ends the warm-up
    result["warmup_rounds"] = warmup_rounds + 1
    result["growth"] = growth(result["rounds"], warmup_rounds)
    result["checks"] = checks(result)
    return result


def growth(rounds: list[dict], warmup_rounds: int) -> dict[str, dict]:
    """Per process: RSS and fds after warm-up and at the end, the growth between (judged), and
    the growth from the first sample (reported: what warm-up took)."""
    first, warm, last = (rounds[i]["processes"] for i in (0, min(warmup_rounds, len(rounds) - 1), -1))
    out = {}
    for role in first.keys() & warm.keys() & last.keys():
        a, b = warm[role], last[role]
        out[role] = {"rss_mb": [a["rss_mb"], b["rss_mb"]], "rss_growth": round(b["rss_mb"] / a["rss_mb"] - 1, 4),
                     "rss_growth_from_first": round(b["rss_mb"] / first[role]["rss_mb"] - 1, 4),
                     "fds": [a["fds"], b["fds"]]}  # fmt: skip
    return out


def checks(result: dict) -> list[dict]:
    out = []
    for role, g in sorted(result["growth"].items()):
        rss, fds = g["rss_mb"], g["fds"]
        out.append(check(f"{role}: RSS grew at most {RSS_GROWTH_MAX:.0%} after warm-up",
                         g["rss_growth"] <= RSS_GROWTH_MAX, f"{rss[0]} -> {rss[1]} MB"))  # fmt: skip
        out.append(check(f"{role}: file descriptors did not grow", fds[1] - fds[0] <= FD_GROWTH_MAX,
                         f"{fds[0]} -> {fds[1]}"))  # fmt: skip
    listed = sorted({r for row in result["rounds"] for r in row["forgotten_still_listed"]})
    name = "robots gone for twice the monitor's window are not in its metrics"
    out.append(check(name, not listed, ", ".join(listed) or "none"))
    return out


def print_summary(result: dict) -> None:
    print(f"\n{'process':<12}{'RSS after warm-up':>19}{'at the end':>12}{'growth':>9}{'from start':>12}{'fds':>12}")
    for role, g in sorted(result["growth"].items()):
        print(f"{role:<12}{g['rss_mb'][0]:>16.1f} MB{g['rss_mb'][1]:>9.1f} MB{g['rss_growth']:>+9.1%}"
              f"{g['rss_growth_from_first']:>+12.1%}{g['fds'][0]:>6} ->{g['fds'][1]:>3}")  # fmt: skip
    misses = sum(r["misses"] for r in result["rounds"])
    scans = sum(r["scans"] for r in result["rounds"])
    print(f"deadline misses: {misses} of {scans} scans")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--robots", type=int, default=20, help="robots at 13 Hz at any time (default 20)")
    parser.add_argument("--minutes", type=float, default=10.0, help="length of the run (default 10)")
    parser.add_argument("--churn-s", type=float, default=60.0,
                        help="seconds between fleet changes and samples (default 60)")  # fmt: skip
    add_report_options(parser)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        result = run(args.robots, args.minutes, args.churn_s, args.logs or Path(tmp))
    return conclude(result, args, print_summary)


if __name__ == "__main__":
    sys.exit(main())
