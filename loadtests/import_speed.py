"""How fast `pact data import` reads a bag: scans per second on this machine.

Writes a synthetic robot log of ``--scans`` 720-beam scans at 13 Hz (one hour = 46,800 scans)
with odometry and Ackermann commands as an MCAP file through clients/logs/mcaplog.py (what
`pact data export` writes, which rosbags opens like any ROS 2 MCAP), then imports it and prints
one JSON line: write and import seconds, scans per second. ``--map`` adds local-map rendering
(a procedural office's map_server YAML).

    python loadtests/import_speed.py                 # 46,800 scans, no map labels
    python loadtests/import_speed.py --map           # the same with local-map labels
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from clients.logs.importer import ImportSettings, import_bag
from clients.logs.mcaplog import McapLog
from sim.sensor import SCAN_RATE_HZ, BeamLayout

START_NS = 1_700_000_000_000_000_000


def write_log(path: Path, scans: int) -> float:
    """A car circling at 2.5 m/s with a constant steering; returns the seconds it took."""
    t0 = time.perf_counter()
    layout, rng = BeamLayout.default(), np.random.default_rng(0)
    steering, speed, radius = 0.1, 2.5, 0.33 / math.tan(0.1)
    with McapLog(path) as log:
        for i in range(scans):
            ns = START_NS + round(i * 1e9 / SCAN_RATE_HZ)
            yaw = speed * i / SCAN_RATE_HZ / radius
            ranges = rng.uniform(0.2, 12.0, layout.num_beams).astype(np.float32)
            ranges[ranges > layout.range_max] = np.inf
            log.scan(ns, ranges, layout)
            log.pose(ns, 20 + radius * math.sin(yaw), 10 - radius * math.cos(yaw), yaw, speed)
            log.action(ns, steering, speed)
    return time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scans", type=int, default=46_800, help="scans in the log (46,800 = one hour at 13 Hz)")
    parser.add_argument("--map", action="store_true", help="render local-map labels from a procedural office")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        write_s = write_log(root / "run.mcap", args.scans)
        map_yaml = None
        if args.map:
            from sim.maps import save_map
            from sim.office import generate_office

            map_yaml = str(save_map(generate_office(0), root / "map.yaml"))
        settings = ImportSettings(bag=str(root / "run.mcap"), out=str(root / "ds"), odom_topic="/odom",
                                  map_yaml=map_yaml)  # fmt: skip
        t0 = time.perf_counter()
        summary = import_bag(settings, progress=False)
        seconds = time.perf_counter() - t0
    print(json.dumps({
        "scans": args.scans, "map_labels": args.map, "write_s": round(write_s, 1), "import_s": round(seconds, 1),
        "scans_per_s": round(args.scans / seconds), "episodes": summary["episodes"], "steps": summary["steps"],
    }))  # fmt: skip


if __name__ == "__main__":
    main()
