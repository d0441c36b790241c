"""Odometry checkpoints side by side against ICP, where the training data is not: real buildings
and other scanners at their own rates; and their local maps, where the data has map labels.

    python -m experiments.odometry_transfer --runs plain=runs/aug/B aug=runs/aug/C \\
        [--real runs/real_h1/data] [--sim office0=data/office_200 hokuyo40=data/scan/hokuyo40 ...] \\
        [--json docs/results/data/odometry_transfer.json] [--png docs/images/odometry_transfer.png]

Each ``--runs`` entry is LABEL=DIR, or LABEL=DIR,DIR,... for one setting trained with several
seeds; the first is the reference the others are compared with. Every run is scored zero-shot on
the same held-out trajectories (``pact eval``'s ``heldout_open_loop``):

- the real buildings ``experiments/real_h1.py`` holds out, imported under ``--real``, every split,
  30-scan trajectories;
- each ``--sim`` dataset (recorded by ``pact sim record``): office 0's val and test splits, the
  others every split, 100-step trajectories (80 for a dataset at under 5 Hz), the first 60.

Printed and written per group: each setting's mean ATE, ICP's and zero motion's on the same
trajectories, and the paired 95 % intervals (``model.stats``) of each setting against ICP and
against the reference; the same for the map's MSE on the known cells and on those the newest
scan observes, against the scan lookup and the mean map.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from experiments.real_h1 import HELD_OUT, TRAJECTORY_STEPS
from model.checkpoint import load_checkpoint
from model.evaluation import heldout_open_loop, per_trajectory
from model.stats import paired_bootstrap
from sim.sensor import SCAN_RATE_HZ

SIM_GROUPS = {
    "office0": "data/office_200",
    "hokuyo40": "data/scan/hokuyo40",
    "sick43": "data/scan/sick43",
    "rplidar55": "data/scan/rplidar55",
}
SIM_STEPS, SLOW_SIM_STEPS, SLOW_HZ, SIM_TRAJECTORIES = 100, 80, 5.0, 60


def groups(real: Path | None, sim: dict[str, str]) -> dict[str, list[tuple[str, tuple[str, ...], int, int | None]]]:
    """Group name -> its datasets as (path, splits, trajectory steps, most trajectories)."""
    out = {}
    if real is not None:
        out["real"] = [(str(real / b), ("train", "val", "test"), TRAJECTORY_STEPS, None) for b in HELD_OUT]
    for name, data in sim.items():
        rate = json.loads((Path(data) / "meta.json").read_text()).get("scan_rate_hz", SCAN_RATE_HZ)
        splits = ("val", "test") if name == "office0" else ("train", "val", "test")
        out[name] = [(data, splits, SLOW_SIM_STEPS if rate < SLOW_HZ else SIM_STEPS, SIM_TRAJECTORIES)]
    return out


MAP_METRICS = ("map_mse", "map_mse_observed")  # known cells, and those the newest scan observes
MAP_BASELINES = ("scan_lookup", "mean_map")


def score(run: str, datasets: list, baselines: bool) -> dict[str, list[float]]:
    """Per-trajectory ATE and map errors of ``run`` over ``datasets`` (and ICP's, zero motion's,
    the scan lookup's and the mean map's with ``baselines``)."""
    model = load_checkpoint(run)[0]
    items: dict[str, list[float]] = {}
    for data, splits, steps, most in datasets:
        _, _, results = heldout_open_loop(model, data, splits, steps, most, icp=baselines)
        for key, values in per_trajectory(results).items():
            if key.startswith("ate") or key.startswith(MAP_METRICS):
                items.setdefault(key, []).extend(values)
    return items


def interval(a, b) -> list:
    """[diff, low, high, verdict] of "b is lower than a", paired per trajectory."""
    i = paired_bootstrap(a, b)
    return [round(i.diff, 4), round(i.low, 4), round(i.high, 4), i.verdict("lower")]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--runs", nargs="+", required=True, help="LABEL=DIR or LABEL=DIR,DIR,... (seeds); first: reference")
    p.add_argument("--real", default="runs/real_h1/data", help="imported real logs ('' to skip)")
    p.add_argument("--sim", nargs="*", default=[f"{k}={v}" for k, v in SIM_GROUPS.items()], help="NAME=DATASET")
    p.add_argument("--json", type=Path, default=Path("docs/results/data/odometry_transfer.json"))
    p.add_argument("--png", type=Path, default=Path("docs/images/odometry_transfer.png"))
    args = p.parse_args(argv)
    runs = {label: dirs.split(",") for label, dirs in (r.split("=", 1) for r in args.runs)}
    real = Path(args.real) if args.real else None  # Path("") would read as "."
    sim = dict(s.split("=", 1) for s in args.sim)
    reference = next(iter(runs))
    results: dict = {"runs": runs, "groups": {}}
    for group, datasets in groups(real, sim).items():
        base = score(runs[reference][0], datasets, baselines=True)
        scored = {label: [score(d, datasets, False) if (label, i) != (reference, 0) else base
                          for i, d in enumerate(dirs)] for label, dirs in runs.items()}  # fmt: skip
        ate = {label: [s["ate_m"] for s in seeds] for label, seeds in scored.items()}
        r = {
            "trajectories": len(base["ate_m"]),
            "icp": float(np.mean(base["ate_icp_m"])),
            "zero_motion": float(np.mean(base["ate_zero_motion_m"])),
            "ate": {label: float(np.mean(seeds)) for label, seeds in ate.items()},
            "minus_icp": {label: interval(base["ate_icp_m"], seeds) for label, seeds in ate.items()},
            "minus_reference": {k: interval(ate[reference], v) for k, v in ate.items() if k != reference},
        }  # fmt: skip
        if all(m in base for m in MAP_METRICS):
            r["map"] = map_comparison(scored, base, reference)
        results["groups"][group] = r
        print(json.dumps({group: r}), flush=True)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=1) + "\n")
    plot(results, args.png)
    print(f"wrote {args.json} and {args.png}")
    return 0


def map_comparison(scored: dict[str, list[dict]], base: dict, reference: str) -> dict:
    """Each map metric: every setting's mean (over its seeds' ``scored``) and the baselines', each
    setting against the baselines and against the reference, paired per trajectory."""
    out = {}
    for metric in MAP_METRICS:
        mine = {label: [s[metric] for s in seeds] for label, seeds in scored.items()}
        out[metric] = {
            "mean": {label: float(np.mean(v)) for label, v in mine.items()},
            **{b: float(np.mean(base[f"{metric}_{b}"])) for b in MAP_BASELINES},
            **{
                f"minus_{b}": {label: interval(base[f"{metric}_{b}"], v) for label, v in mine.items()}
                for b in MAP_BASELINES
            },  # fmt: skip
            "minus_reference": {k: interval(mine[reference], v) for k, v in mine.items() if k != reference},
        }
    return out


def plot(results: dict, png: Path) -> None:
    """Per group: each setting's ATE as a multiple of ICP's on the same trajectories (log scale)."""
    import matplotlib.pyplot as plt

    from model.figures import save_figure

    names, labels = list(results["groups"]), list(results["runs"])
    fig, ax = plt.subplots(figsize=(2 + 1.6 * len(names), 3.6))
    width = 0.8 / (len(labels) + 1)
    for j, label in enumerate([*labels, "zero motion"]):
        ratio = [
            (g["zero_motion"] if label == "zero motion" else g["ate"][label]) / g["icp"]
            for g in results["groups"].values()
        ]
        ax.bar(
            np.arange(len(names)) + j * width,
            ratio,
            width,
            label=label,
            color="grey" if label == "zero motion" else f"C{j}",
        )
    ax.axhline(1, color="k", lw=0.8, ls="--", label="ICP")
    ax.axhline(2, color="k", lw=0.8, ls=":", label="2 x ICP")
    ax.set_yscale("log")
    ax.set_xticks(np.arange(len(names)) + width * len(labels) / 2, names)
    ax.set_ylabel("ATE / ICP's ATE (same trajectories)")
    ax.legend(fontsize=7)
    save_figure(fig, png)


if __name__ == "__main__":
    raise SystemExit(main())
