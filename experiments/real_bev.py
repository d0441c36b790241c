"""The paper's bird's-eye-view tokenizer on real LiDAR: does reading the scans as BEV images
register real scans better than the default model's PointNet, trained the same way?

    python -m experiments.real_bev --logs DIR --work runs/real_h1 --out docs/results   # ~80 min here

Every side is ``model/default``'s architecture with random weights, finetuned end to end on
odometry over the eight real training buildings exactly as ``experiments/real_h1.py``'s Scratch T
(steps, learning rate, batches, seeds; its finished runs under --work are the PointNet side).
Only the state tokenizer differs (``TOKENIZERS``): ``bev`` draws each scan as a 96 x 96 image of
20 m (0.21 m pixels, the model's 10 m range either way) inside the graph, as the paper's BEV;
``bev_pair`` draws s_{t-1} and s_t as the two channels of one. The ResNet-18 is 16-32-64-128 wide,
as ``rgb_small``'s. The odometry head is the default's, which registers the scans itself from its
learned estimate, so this measures what the tokenizer adds to that. All are scored on the four
held-out buildings' trajectories beside ICP and zero motion; the verdicts use ``model.stats``'
paired bootstrap (trajectories paired, seeds resampled per side).

Writes ``data/real_bev.json`` under --out.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from experiments.odometry_transfer import interval
from experiments.real_h1 import DEFAULT_MODEL, HELD_OUT, SEEDS, finetune, import_logs, random_like_default, score

TASK, METRIC = "odometry", "ate_m"
BEV = {"bev_size": 96, "bev_extent_m": 20.0, "resnet_base_width": 16}
# side -> (the config changes to model/default's, run and random-init directory names under --work)
TOKENIZERS = {
    "pointnet": ({}, "odometry_scratch", "random"),  # real_h1.py's Scratch T
    "bev": ({"lidar_tokenizer": "bev", **BEV}, "odometry_bev_scratch", "random_bev"),
    "bev_pair": ({"lidar_tokenizer": "bev_pair", **BEV}, "odometry_bev_pair_scratch", "random_bev_pair"),
}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--logs", type=Path, required=True, help="folder of CARMEN *.log.gz logs")
    p.add_argument("--work", type=Path, default=Path("runs/real_h1"), help="datasets and runs (resumable)")
    p.add_argument("--out", type=Path, default=Path("docs/results"), help="where data/real_bev.json goes")
    p.add_argument("--png", type=Path, default=Path("docs/images/real_bev.png"), help="the figure")
    p.add_argument("--sides", nargs="+", choices=list(TOKENIZERS), default=list(TOKENIZERS), help="tokenizers to run")
    args = p.parse_args(argv)
    datasets = import_logs(args.logs, args.work / "data")
    heldout = {b: datasets[b] for b in HELD_OUT}
    train = [d for name, d in datasets.items() if name not in HELD_OUT]
    sides: dict[str, list[list[float]]] = {side: [] for side in args.sides}  # per seed: per-trajectory ATE
    for seed in SEEDS:
        for side in args.sides:
            changes, run_name, random_name = TOKENIZERS[side]
            init = random_like_default(args.work / f"{random_name}_s{seed}", seed, **changes)
            run = finetune(init, train, TASK, seed, args.work / f"{run_name}_s{seed}")
            sides[side].append(score(run, heldout, icp=False)["items"][METRIC])
            print(f"{side} seed {seed}: {np.mean(sides[side][-1]):.3f} m", flush=True)
    baselines = score(DEFAULT_MODEL, heldout, icp=True)["items"]
    reference = sides.get("pointnet")
    results: dict = {
        "task": TASK, "metric": METRIC, "held_out": list(HELD_OUT), "trained_on": [d.name for d in train],
        "bev": BEV, "trajectories": len(baselines[METRIC]),
        "zero_motion": float(np.mean(baselines["ate_zero_motion_m"])), "icp": float(np.mean(baselines["ate_icp_m"])),
        "sides": {},
    }  # fmt: skip
    for side, seeds in sides.items():
        results["sides"][side] = {
            "ate_m": float(np.mean(seeds)),
            "per_seed": [float(np.mean(v)) for v in seeds],
            "minus_icp": interval(baselines["ate_icp_m"], seeds),
            "minus_zero_motion": interval(baselines["ate_zero_motion_m"], seeds),
            **({"minus_pointnet": interval(reference, seeds)} if reference and side != "pointnet" else {}),
        }
    written = args.out / "data" / "real_bev.json"
    written.parent.mkdir(parents=True, exist_ok=True)
    written.write_text(json.dumps(results, indent=1) + "\n")
    plot(results, args.png)
    print(json.dumps(results, indent=1))
    print(f"wrote {written} and {args.png}")
    return 0


def plot(results: dict, png: Path) -> None:
    """Each tokenizer's seeds and mean beside ICP and zero motion on the same trajectories."""
    import matplotlib.pyplot as plt

    from model.figures import save_figure

    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for x, r in enumerate(results["sides"].values()):
        ax.scatter([x] * len(r["per_seed"]), r["per_seed"], color=f"C{x}", zorder=3)
        ax.hlines(r["ate_m"], x - 0.25, x + 0.25, color=f"C{x}")
    ax.axhline(results["icp"], color="grey", ls="--", label="ICP")
    ax.axhline(results["zero_motion"], color="grey", ls=":", label="zero motion")
    ax.set_xticks(range(len(results["sides"])), list(results["sides"]))
    ax.set_ylabel("ATE (m)")
    ax.set_title(f"odometry from scratch on real logs: {results['trajectories']} held-out trajectories", fontsize=9)
    ax.legend(fontsize=7)
    save_figure(fig, png)


if __name__ == "__main__":
    raise SystemExit(main())
