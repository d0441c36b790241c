"""How far a robot whose LiDAR is not the model's drives: the checked-in model in closed loop
with its own 360-degree, 720-beam scans and with a 270-degree, 1081-beam sensor's scans put
through the ROS bridge's resampling (the rear quarter NaN), from the same starts.

    python experiments/fov_closed_loop.py --checkpoint model/default --deployments 50

Prints metres until a crash (mean +- standard error, median) per sensor and the deployment by
deployment difference; ``--json F`` keeps them.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from sim.sensor import BeamLayout, resample_ranges

SENSOR_270 = BeamLayout(1081, -math.radians(135), math.radians(0.25), 0.02, 30.0)


class OtherLidar:
    """A simulator whose ``scan()`` comes from ``sensor`` and is resampled onto the model's
    beams, exactly as `pact ros bridge` feeds a robot with that sensor to the server."""

    def __init__(self, sim, sensor: BeamLayout, model: BeamLayout):
        self.sim, self.sensor, self.model = sim, sensor, model

    def scan(self) -> np.ndarray:
        return resample_ranges(self.sim.scan_of(self.sensor), self.sensor, self.model)

    def __getattr__(self, name: str):
        return getattr(self.sim, name)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", default="model/default")
    parser.add_argument("--map", default="procedural", help="'procedural' (seed --map-seed) or a map_server YAML")
    parser.add_argument("--map-seed", type=int, default=0)
    parser.add_argument("--deployments", type=int, default=50)
    parser.add_argument("--max-steps", type=int, default=2600)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()

    from model.checkpoint import load_checkpoint
    from model.evaluation import RollingPolicy, closed_loop, simulator_factory

    model, _ = load_checkpoint(Path(args.checkpoint))
    layout = model.cfg.scan.layout()
    make_sim = simulator_factory("", args.map, args.map_seed)
    runs = {}
    for name, make in (
        ("360 deg, 720 beams (the model's)", make_sim),
        ("270 deg, 1081 beams, resampled", lambda seed: OtherLidar(make_sim(seed), SENSOR_270, layout)),
    ):
        runs[name] = closed_loop(make, RollingPolicy(model), args.deployments, args.max_steps)
        r = runs[name]
        print(f"{name:34s} {r['metres_mean']:7.1f} +- {r['metres_sem']:.1f} m (median {r['metres_median']:.1f})")
    (a, b) = (np.array(r["metres"]) for r in runs.values())
    diff = b - a
    sem = float(np.std(diff, ddof=1) / math.sqrt(len(diff)))
    shorter = int((diff < 0).sum())
    print(f"270 minus 360, same starts: {diff.mean():+.1f} +- {sem:.1f} m; shorter in {shorter} of {len(diff)}")
    if args.json:
        args.json.write_text(json.dumps({"runs": runs, "difference_mean": float(diff.mean()), "difference_sem": sem}))


if __name__ == "__main__":
    main()
