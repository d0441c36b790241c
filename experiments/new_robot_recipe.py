"""The new-robot odometry recipe, rehearsed on a simulated stand-in for a dense indoor log.

A user with a new robot runs ``pact train finetune --task odometry --init model/default
--trainable --data DS`` with no other option, then ``pact eval``. This script does exactly that
on a simulated robot shaped like the real log it stands in for (a differential-drive robot, its
(v, omega) commands not the default's steering, so read as none sent; a 180-degree SICK-class
scanner with its error model at 4.3 Hz; each episode cruising at 0.2-0.8 m/s, with its stops and
turns on the spot; ~4,000 training scans) and scores the result against
ICP and zero motion on the same trajectories, twice: on held-out episodes of the same building
and on a building the robot never drove. Beside it, the default model zero-shot.

    python experiments/new_robot_recipe.py --work runs/new_robot --out docs/results   # ~10 min here

The two buildings are generated offices, or with ``--maps SAME OTHER`` floor plans drawn from real
robots' logs (``pact data import LOG --out DS`` then ``pact data floorplan DS --out SAME.yaml``):
the real buildings' walls, clutter and corridors, scanned by the simulated SICK.

Writes ``data/new_robot_recipe.json`` under ``--out`` (``new_robot_recipe_floorplans.json`` with
``--maps``, ``_dropoutP`` added with ``--dropout P``): per model and held-out set the mean ATE,
zero motion's and ICP's on the same trajectories, the finetune's wall time, and paired 95 %
bootstrap intervals (``model.stats``) of model - zero motion and model - 2 x ICP (the issue's
bar: "holds" means the model's ATE is under twice ICP's beyond the interval).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

DEFAULT_MODEL = Path("model/default")
ROBOT, SENSOR, RATE_HZ = "diffdrive", "sick-lms5xx", 4.3
SPEED, SPEED_SPREAD = 0.5, 0.3  # m/s: the log's 420 m in 18 min is 0.39 m/s on average, stops included
# (out name, seed, episodes): 40 episodes of 110 steps give 36 training episodes (3,960 scans) and
# 4 held out (the recorder's val and test rule); the procedural seed 12 is another building.
DATASETS = {"same_building": ("robot_log", 11, 40), "other_building": ("robot_log_b", 12, 20)}
STEPS_PER_EPISODE, TRAJECTORY_STEPS = 110, 80


def record(work: Path, maps: dict[str, str], dropout: float) -> dict[str, Path]:
    """Each building's recording (kept when there); ``maps`` the floor plan of each, or
    "procedural"; ``dropout`` lost returns on top of the scanner preset's."""
    out = {}
    for key, (name, seed, episodes) in DATASETS.items():
        path = work / name
        if not (path / "meta.json").is_file():
            subprocess.run(
                [sys.executable, "-m", "pact", "sim", "record", "--map", maps[key], "--seed", str(seed),
                 "--episodes", str(episodes), "--max-steps", str(STEPS_PER_EPISODE), "--sensor", SENSOR,
                 "--rate", str(RATE_HZ), "--speed", str(SPEED), "--speed-spread", str(SPEED_SPREAD),
                 "--robot", ROBOT, "--dropout", str(dropout), "--out", str(path)],
                check=True,
            )  # fmt: skip
        out[key] = path
    return out


def finetune(data: Path, out: Path) -> float:
    """The recipe, with no option but the data and where the run goes; its wall seconds."""
    began = time.perf_counter()
    if not (out / "model.safetensors").is_file():
        subprocess.run(
            [sys.executable, "-m", "pact", "train", "finetune", "--task", "odometry", "--init", str(DEFAULT_MODEL),
             "--trainable", "--data", str(data), "--out", str(out)],
            check=True,
        )  # fmt: skip
    return time.perf_counter() - began


def score(run: Path, data: Path, splits: tuple[str, ...]) -> dict:
    """Per-trajectory ATE of the model, zero motion and ICP, and their means and intervals."""
    from model.checkpoint import load_checkpoint
    from model.evaluation import heldout_open_loop, per_trajectory
    from model.stats import paired_bootstrap

    model = load_checkpoint(run)[0]
    _, _, results = heldout_open_loop(model, str(data), splits, TRAJECTORY_STEPS, None, icp=True)
    items = per_trajectory(results)
    model_ate, still, icp = (np.asarray(items[k]) for k in ("ate_m", "ate_zero_motion_m", "ate_icp_m"))
    out = {
        "trajectories": len(model_ate),
        "ate_m": model_ate.mean(),
        "zero_motion_m": still.mean(),
        "icp_m": icp.mean(),
    }
    for name, reference in (("minus_zero_motion", still), ("minus_twice_icp", 2 * icp)):
        interval = paired_bootstrap(reference, model_ate)
        out[name] = [interval.diff, interval.low, interval.high, interval.verdict("lower")]
    return {k: float(v) if isinstance(v, np.floating) else v for k, v in out.items()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--work", type=Path, default=Path("runs/new_robot"), help="datasets and the run (resumable)")
    p.add_argument("--out", type=Path, default=Path("docs/results"), help="where data/new_robot_recipe.json goes")
    p.add_argument(
        "--maps",
        nargs=2,
        metavar=("SAME", "OTHER"),
        help="floor plans of the two buildings "
        "(map_server YAML, e.g. from pact data floorplan); default: two generated offices",
    )
    p.add_argument(
        "--dropout",
        type=float,
        default=0.0,
        help="returns lost on top of the preset's (the real "
        "logs lose 0-10 %% where their own floor plan has a wall; docs/sim.md)",
    )
    args = p.parse_args(argv)
    maps = dict(zip(DATASETS, args.maps or ("procedural", "procedural"), strict=True))
    data = record(args.work, maps, args.dropout)
    run = args.work / "finetuned"
    seconds = finetune(data["same_building"], run)
    held_out = {"same_building": (data["same_building"], ("val", "test")),
                "other_building": (data["other_building"], ("train", "val", "test"))}  # fmt: skip
    results: dict = {
        "robot": ROBOT,
        "sensor": SENSOR,
        "rate_hz": RATE_HZ,
        "speed_m_s": [SPEED - SPEED_SPREAD, SPEED + SPEED_SPREAD],
        "finetune_s": round(seconds, 1),
        "maps": maps,
        "extra_dropout": args.dropout,
    }
    for name, (path, splits) in held_out.items():
        results[name] = {"zero_shot_default": score(DEFAULT_MODEL, path, splits), "finetuned": score(run, path, splits)}
        print(json.dumps({name: results[name]}, indent=1), flush=True)
    name = (
        "new_robot_recipe"
        + ("_floorplans" if args.maps else "")
        + (f"_dropout{args.dropout:g}" if args.dropout else "")
    )
    written = args.out / "data" / f"{name}.json"
    written.parent.mkdir(parents=True, exist_ok=True)
    written.write_text(json.dumps(results, indent=1) + "\n")
    print(f"wrote {written}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
