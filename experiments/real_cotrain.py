"""Real logs beside simulated ones: does finetuning the default model's odometry on real LiDAR
gain from simulated scans of the same kind of scanner added to the same training?

    python -m experiments.real_cotrain --logs DIR --work runs/real_h1 --out docs/results   # ~25 min here

The real side is ``experiments/real_h1.py``'s PACT T (``model/default`` finetuned end to end on
the eight real training buildings; its finished runs under --work are reused). The co-trained
side is the same finetune (steps, learning rate, batches, seeds) with a simulated stand-in for
those logs added to its data: the SICK-class 180° preset with its error model, one scan a second
at 0.5-0.9 m/s, so one scan every 0.5-0.9 m as in the logs (``SIM_RECORD``; about as many scans as
the real training set, the batches drawn uniformly over both). Both are scored on the four
held-out buildings' trajectories beside ICP and zero motion; the verdicts use ``model.stats``'
paired bootstrap (trajectories paired, seeds resampled per side).

Writes ``data/real_cotrain.json`` under --out.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from experiments.odometry_transfer import interval
from experiments.real_h1 import DEFAULT_MODEL, HELD_OUT, SEEDS, finetune, import_logs, score

TASK, METRIC = "odometry", "ate_m"
RUNS = {"real": "odometry_pact", "real_and_sim": "odometry_pact_and_sim"}  # real: real_h1.py's PACT T runs
SIM_NAME = "sim_sick_sparse"
# pact sim record's settings for the stand-in: 60 episodes of at most 120 scans (~5,000 scans)
SIM_RECORD = ["--map", "procedural", "--episodes", "60", "--seed", "40", "--sensor", "sick-lms5xx", "--rate", "1",
              "--speed", "0.7", "--speed-spread", "0.2", "--max-steps", "120", "--workers", "2"]  # fmt: skip


def record_stand_in(out: Path) -> Path:
    """The simulated stand-in for the real logs (kept when already recorded)."""
    if not (out / "meta.json").is_file():
        pact = Path(sys.executable).with_name("pact")
        subprocess.run([str(pact), "sim", "record", *SIM_RECORD, "--out", str(out)], check=True)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--logs", type=Path, required=True, help="folder of CARMEN *.log.gz logs")
    p.add_argument("--work", type=Path, default=Path("runs/real_h1"), help="datasets and runs (resumable)")
    p.add_argument("--out", type=Path, default=Path("docs/results"), help="where data/real_cotrain.json goes")
    args = p.parse_args(argv)
    datasets = import_logs(args.logs, args.work / "data")
    heldout = {b: datasets[b] for b in HELD_OUT}
    train = [d for name, d in datasets.items() if name not in HELD_OUT]
    sim = record_stand_in(args.work / SIM_NAME)
    sides: dict[str, list[dict[str, list[float]]]] = {side: [] for side in RUNS}  # per seed: per-trajectory
    for seed in SEEDS:
        for side, data in (("real", train), ("real_and_sim", [*train, sim])):
            run = finetune(DEFAULT_MODEL, data, TASK, seed, args.work / f"{RUNS[side]}_s{seed}")
            sides[side].append(score(run, heldout, icp=False)["items"])
    baselines = score(DEFAULT_MODEL, heldout, icp=True)["items"]
    real, both = ([items[METRIC] for items in sides[side]] for side in sides)

    results = {
        "task": TASK, "metric": METRIC, "held_out": list(HELD_OUT), "trained_on": [d.name for d in train],
        "sim_record": SIM_RECORD, "trajectories": len(real[0]),
        "real": float(np.mean(real)), "real_and_sim": float(np.mean(both)),
        "per_seed": {"real": [float(np.mean(v)) for v in real], "real_and_sim": [float(np.mean(v)) for v in both]},
        "zero_motion": float(np.mean(baselines["ate_zero_motion_m"])), "icp": float(np.mean(baselines["ate_icp_m"])),
        "real_and_sim_minus_real": interval(real, both),
        "real_and_sim_minus_icp": interval(baselines["ate_icp_m"], both),
        "real_and_sim_minus_zero_motion": interval(baselines["ate_zero_motion_m"], both),
    }  # fmt: skip
    written = args.out / "data" / "real_cotrain.json"
    written.parent.mkdir(parents=True, exist_ok=True)
    written.write_text(json.dumps(results, indent=1) + "\n")
    print(json.dumps(results, indent=1))
    print(f"wrote {written}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
