"""How often real scanners lose a return, measured on the public CARMEN logs, against the scanner
presets' assumed dropout rates (docs/sim.md).

Each log's floor plan is drawn from its own scans at their SLAM poses (``pact data floorplan``'s
``floorplan_from_scans``). Each real scan is then raycast in that plan from its own pose: a beam
that the plan says meets a wall within ``FLOORPLAN_RANGE_M`` but whose reading is no return (or
one beyond that range: some logs write no return as 50-51 m) is a lost return. Glass, black or
glossy surfaces and grazing walls lose returns; the count also holds whatever the plan drew
wrongly. A reading 0.3 m or more short of the plan is something the plan does not hold (a person,
a door that moved) or a mixed pixel.

    python experiments/real_scan_misses.py --logs DIR --json docs/results/data/real_scan_misses.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from clients.logs.carmen import CarmenError, read_carmen
from clients.logs.floorplan import FLOORPLAN_RANGE_M, floorplan_from_scans
from sim.fields import clearance_field
from sim.lidar import scan_at

SHORT_M = 0.3
WHEELBASE_M = 0.3  # read_carmen turns velocities into steering with it; only scans and poses are used here
FILE_ORDER_HZ = 0.5  # for the logs whose stamps carry no time (read in file order)


def read(path: Path):
    try:
        return read_carmen(path, wheelbase=WHEELBASE_M)
    except CarmenError:
        return read_carmen(path, wheelbase=WHEELBASE_M, scan_rate_hz=FILE_ORDER_HZ)


def misses(path: Path) -> dict:
    """Lost and short returns of one log's scans against its own floor plan."""
    streams = read(path)
    ranges = streams.ranges
    plan = floorplan_from_scans(ranges, streams.pose, streams.layout, name=path.name)
    blocked = plan.blocked
    clearance = clearance_field(blocked, plan.resolution)
    angles = streams.layout.angles()
    origin, res = plan.origin[:2], plan.resolution
    expected = np.stack([scan_at(blocked, clearance, origin, res, p, angles, FLOORPLAN_RANGE_M) for p in streams.pose])
    wall = np.isfinite(expected) & (expected > 0)
    lost = wall & ~(ranges <= FLOORPLAN_RANGE_M)
    read_back = wall & (ranges <= FLOORPLAN_RANGE_M)
    short = read_back & (ranges < expected - SHORT_M)
    return {
        "log": path.name,
        "scans": len(ranges),
        "beams": streams.layout.num_beams,
        "lost_returns": float(lost.sum() / wall.sum()),
        "short_readings": float(short.sum() / read_back.sum()),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--logs", type=Path, required=True, help="folder of CARMEN *-corrected.log.gz files")
    p.add_argument("--json", type=Path, help="where to write the per-log rates")
    args = p.parse_args(argv)
    rows = [misses(path) for path in sorted(args.logs.glob("*.log.gz"))]
    for r in rows:
        print(f"{r['log']:36s} {r['scans']:5d} scans {r['beams']:4d} beams  lost {100 * r['lost_returns']:5.2f} %  "
              f"short {100 * r['short_readings']:5.2f} %")  # fmt: skip
    lost = np.array([r["lost_returns"] for r in rows])
    print(f"lost returns: median {100 * np.median(lost):.2f} %, range {100 * lost.min():.2f}-{100 * lost.max():.2f} %")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"short_m": SHORT_M, "logs": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
