"""Resident memory of each head worker while it serves one simulated robot.

    python experiments/head_memory.py [--checkpoint model/default | --bundle B] [--seconds 18] [--json F]

Starts the serving stack the way `pact up` does (server.launch.StackPlan through
clients.stack.serving: backbone, one `pact serve head KIND` process per kind, monitor), drives
one robot publishing pre-simulated scans at 13 Hz on loopback, and after ``--seconds`` of
serving reads each head process's /proc/PID/status: VmRSS (what the ≤ 80 MB budget of issue
#27 is about), VmHWM (its peak) and its parts RssAnon, RssFile (mapped files: mostly the
shared libraries, whose pages every pact process shares) and RssShmem; and from smaps_rollup
Pss, the process's share of what it maps (a page shared by n processes counts 1/n). Stops by
itself.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from clients.stack import open_peer, serving
from loadtests.bundles import prepare_model
from loadtests.traffic import Fleet, scan_pool
from server.protocol import HEAD_KINDS

FIELDS = ("VmRSS", "VmHWM", "RssAnon", "RssFile", "RssShmem", "Pss")


def memory_mb(pid: int) -> dict[str, float]:
    """The ``FIELDS`` of /proc/PID/status and smaps_rollup (Pss) in MiB (the kernel reports kB)."""
    values = {}
    for file in ("status", "smaps_rollup"):
        for line in Path(f"/proc/{pid}/{file}").read_text().splitlines():
            name, _, rest = line.partition(":")
            if name in FIELDS:
                values[name] = round(int(rest.split()[0]) / 1024, 1)
    return values


def measure(bundle: Path, seconds: float, rate_hz: float, heads_together: bool, log_dir: Path) -> dict:
    """Serve one robot for ``seconds``, then each head process's memory by process name."""
    pool = scan_pool(trajectories=1, steps=400)
    with serving(bundle, log_dir, rate_hz, heads_together=heads_together) as (group, port):
        session = open_peer(port)
        fleet = Fleet(session, ["rss0"], pool, rate_hz)
        try:
            fleet.run(seconds)
            group.check_alive()
            heads = [s for s in group.services if s.name == "heads" or s.name in HEAD_KINDS]
            processes = {s.name: {"pid": s.process.pid, **memory_mb(s.process.pid)} for s in heads}
            answered = len(fleet.collect(0.5)[0].replies)
        finally:
            fleet.close()
            session.close()
    return {"bundle": str(bundle), "seconds": seconds, "rate_hz": rate_hz, "actions": answered, "heads": processes}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, default=Path("model/default"), help="model to export and serve")
    parser.add_argument("--bundle", type=Path, help="serve this bundle instead of exporting --checkpoint")
    parser.add_argument("--seconds", type=float, default=18.0, help="seconds of serving before reading (default 18)")
    parser.add_argument("--rate", type=float, default=13.0, help="the robot's scan rate (Hz)")
    parser.add_argument("--heads-together", action="store_true", help="the three heads in one process")
    parser.add_argument("--json", type=Path, help="write the figures here")
    args = parser.parse_args(argv)
    bundle, _ = prepare_model(0, 0, args.bundle, args.checkpoint)
    with tempfile.TemporaryDirectory() as tmp:
        results = measure(bundle, args.seconds, args.rate, args.heads_together, Path(tmp))
    print(f"{results['actions']} actions in {args.seconds:.0f} s at {args.rate:g} Hz")
    for name, figures in results["heads"].items():
        print(f"{name:<9} " + "  ".join(f"{k} {figures[k]:6.1f} MiB" for k in FIELDS))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
