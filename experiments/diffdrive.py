"""A model built for the Ackermann car on a differential-drive robot: its odometry and local map,
zero-shot, on simulated diff-drive drives it never trained on.

    python -m experiments.diffdrive [--run model/default] [--json docs/results/data/diffdrive.json]

The robot (``pact sim record --robot diffdrive``: (v, omega) commands at 0.2-1.5 m/s, turns on
the spot and stops) drives new procedural floor plans with two scanners (``HELD_OUT``; each set is
recorded under data/scan/ when missing). Its commands are not the car model's action space, so
the model reads them as none sent (``sim.dataset.foreign_commands``) and its policy is not scored.
Beside the model on the same trajectories: ICP and zero motion (odometry), the mean map and the
scan lookup (mapping, on all known cells and on those the newest scan observes), each with the
paired 95 % interval of the model against it (``model.stats``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from experiments.odometry_transfer import interval
from experiments.real_h1 import DEFAULT_MODEL

RECORD = ["--map", "procedural", "--workers", "2", "--episodes", "20", "--robot", "diffdrive"]
# name -> (pact sim record's scanner settings, trajectory steps): a SICK-class 180° at 4.3 Hz as in
# the filed robot's log, and the simulator's 360° LiDAR at 13 Hz
HELD_OUT = {
    "dd_sick43": (["--seed", "12", "--sensor", "sick-lms5xx", "--rate", "4.3", "--max-steps", "110"], 80),
    "dd_sim13": (["--seed", "5", "--sensor", "sim", "--max-steps", "300"], 100),
}
TRAJECTORIES = 60
VERSUS = {  # the model's metric -> the baselines it is paired against
    "ate_m": ("ate_icp_m", "ate_zero_motion_m"),
    "map_mse": ("map_mse_mean_map", "map_mse_scan_lookup"),
    "map_mse_observed": ("map_mse_observed_mean_map", "map_mse_observed_scan_lookup"),
}


def recorded(name: str, root: Path) -> Path:
    """The held-out set ``name`` under ``root`` (recorded when missing)."""
    out = root / name
    if not (out / "meta.json").is_file():
        pact = Path(sys.executable).with_name("pact")
        subprocess.run([str(pact), "sim", "record", *RECORD, *HELD_OUT[name][0], "--out", str(out)], check=True)
    return out


def main(argv: list[str] | None = None) -> int:
    from model.checkpoint import load_checkpoint
    from model.evaluation import heldout_open_loop, per_trajectory

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", type=Path, default=DEFAULT_MODEL, help="checkpoint run directory or model/default")
    p.add_argument("--data", type=Path, default=Path("data/scan"), help="where the held-out sets are (recorded)")
    p.add_argument("--json", type=Path, default=Path("docs/results/data/diffdrive.json"))
    args = p.parse_args(argv)
    model = load_checkpoint(args.run)[0]
    results: dict = {"run": str(args.run), "record": RECORD, "sets": {}}
    for name, (settings, steps) in HELD_OUT.items():
        data = recorded(name, args.data)
        _, _, scored = heldout_open_loop(model, str(data), ("train", "val", "test"), steps, TRAJECTORIES, icp=True)
        items = per_trajectory(scored)
        results["sets"][name] = {
            "record": settings,
            "trajectories": len(items["ate_m"]),
            "trajectory_steps": steps,
            "means": {k: round(float(np.mean(items[k])), 4) for m, bs in VERSUS.items() for k in (m, *bs)},
            "minus": {f"{m}-{b}": interval(items[b], items[m]) for m, bs in VERSUS.items() for b in bs},
        }
        print(name, json.dumps(results["sets"][name]), flush=True)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=1) + "\n")
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
