"""PACT's H1 on real robots' logs: does the simulator-pretrained default model, finetuned on real
LiDAR, beat the same architecture trained from random weights on the same real data?

    python experiments/real_h1.py --logs DIR --work runs/real_h1 --out docs/results

DIR holds CARMEN logs (``*.log.gz``: the classic public indoor datasets with SLAM-corrected
poses, first published through Radish). Each is imported with ``pact data import``'s settings
below (map labels from the log's own scans); the buildings named in ``HELD_OUT`` are never
trained on and every one of their trajectories is scored. For each task (odometry ATE, local-map
MSE) and seed: PACT = ``model/default`` finetuned end to end (trainable) on the other buildings'
training episodes; Scratch = ``model/default``'s architecture with random weights, trained the
same way (same data, steps, learning rate, batches). Beside them on the same trajectories: the
zero-shot default, zero motion and ICP (odometry), the mean map and the scan lookup (mapping).
The verdicts use ``model.stats``' paired bootstrap (trajectories paired, seeds resampled per side).

Writes ``data/real_h1.json`` under --out (docs/results/real_h1.md reads it) and the figure
--png. Resumable: a finished run directory is not trained again.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "model" / "default"
HELD_OUT = ("intel", "csail", "freiburg-101", "aces")  # four buildings, three scanners (180, 361, 360 beams)
IMPORT = {"episode_seconds": 120.0, "holdout": 0.1, "map_from_scans": True}
STATED_RATE_HZ = 0.5  # for logs whose stamps carry no time: near the others' measured 0.19-0.66 Hz
TASKS = {"odometry": "ate_m", "mapping": "map_mse"}
# (PACT's metric, the baseline's) paired per trajectory
VERSUS = {
    "odometry": (("ate_m", "ate_zero_motion_m"), ("ate_m", "ate_icp_m")),
    "mapping": (("map_mse", "map_mse_mean_map"), ("map_mse", "map_mse_scan_lookup")),
}
TRAJECTORY_STEPS = 30  # ~30 m of these sparse logs (one scan per 0.5-1 m)
SEEDS = (0, 1, 2)
STEPS, LR = 1000, 6e-4  # the CLI finetune's steps, at the joint rate: the paper's 6e-5 leaves scratch untrained


def import_logs(logs: Path, out: Path) -> dict[str, Path]:
    """Every CARMEN log in ``logs`` as a dataset under ``out`` (kept when already there)."""
    from clients.logs.carmen import CarmenError
    from clients.logs.importer import ImportSettings, import_bag

    datasets = {}
    for log in sorted(logs.glob("*.log.gz")):
        name = log.name.removesuffix(".log.gz").removesuffix("-corrected")
        target = out / name
        if not (target / "meta.json").is_file():
            settings = ImportSettings(bag=str(log), out=str(target), **IMPORT)
            try:
                import_bag(settings, progress=False)
            except CarmenError as err:  # stamps that carry no time: the file order at a stated rate
                print(f"{name}: {err}; importing at {STATED_RATE_HZ} Hz", file=sys.stderr)
                import_bag(dataclasses.replace(settings, scan_rate_hz=STATED_RATE_HZ), progress=False)
        datasets[name] = target
    return datasets


def random_like_default(out: Path, seed: int, **changes) -> Path:
    """``model/default``'s architecture (with the config ``changes``) and random weights (its own
    init), as a run directory."""
    import torch

    from model.checkpoint import load_checkpoint, save_checkpoint
    from model.modeling_pact import PactModel

    if not (out / "model.safetensors").is_file():
        cfg = load_checkpoint(DEFAULT_MODEL)[0].cfg.replace(**changes)
        torch.manual_seed(seed)
        note = f"random weights, seed {seed}, model/default's config" + (f" with {changes}" if changes else "")
        save_checkpoint(out, PactModel(cfg), {"note": note})
    return out


def finetune(init: Path, train: list[Path], task: str, seed: int, out: Path) -> Path:
    """``init`` finetuned end to end on ``task`` over ``train``'s training episodes (a finished
    run is kept)."""
    from model.training import TrainSettings
    from model.training import train as run

    done = out / "metrics.json"
    if done.is_file() and json.loads(done.read_text()).get("train", {}).get("step") == STEPS:
        return out
    settings = TrainSettings("finetune", str(train[0]), str(out), add_data=tuple(map(str, train[1:])), task=task,
                             freeze=False, init=str(init), steps=STEPS, lr=LR, seed=seed, workers=0)  # fmt: skip
    return run(settings, None)


def score(run: Path, heldout: dict[str, Path], icp: bool) -> dict:
    """Every held-out building's trajectories through ``run``: per-trajectory metrics (in one
    fixed order across buildings) and the baselines' pooled means."""
    from model.checkpoint import load_checkpoint
    from model.evaluation import heldout_open_loop, per_trajectory

    model = load_checkpoint(run)[0]
    items: dict[str, list[float]] = {}
    baselines: dict[str, list[float]] = {}
    for data in heldout.values():
        metrics, _, results = heldout_open_loop(model, str(data), ("train", "val", "test"), TRAJECTORY_STEPS, None, icp)
        for key, values in per_trajectory(results).items():
            items.setdefault(key, []).extend(values)
        weight = metrics["trajectories"]
        for key in ("ate_zero_motion_m", "ate_icp_m", "map_mse_mean_map", "map_mse_scan_lookup"):
            if key in metrics:
                baselines.setdefault(key, []).extend([metrics[key]] * weight)
    return {"items": items, "baselines": {k: float(np.mean(v)) for k, v in baselines.items()}}


def observed_cells(sides: dict[str, list[dict[str, list[float]]]], zero_shot: dict) -> dict:
    """The mapping error on the known cells the newest scan observes: PACT T, Scratch T and the
    zero-shot default beside the scan lookup and the mean map there, with PACT T's paired
    intervals against each baseline."""
    from model.stats import paired_bootstrap

    key, out = "map_mse_observed", {}
    for side, seeds in sides.items():
        out[side] = float(np.mean([items[key] for items in seeds]))
    out["zero_shot_default"] = float(np.mean(zero_shot["items"][key]))
    for baseline in (f"{key}_scan_lookup", f"{key}_mean_map"):
        out[baseline] = float(np.mean(zero_shot["items"][baseline]))
        against = paired_bootstrap(zero_shot["items"][baseline], [items[key] for items in sides["pact"]])
        out[f"pact_minus_{baseline}"] = [against.diff, against.low, against.high, against.verdict("lower")]
    return out


def main(argv: list[str] | None = None) -> int:
    from model.stats import paired_bootstrap

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--logs", type=Path, required=True, help="folder of CARMEN *.log.gz logs")
    p.add_argument("--work", type=Path, default=Path("runs/real_h1"), help="datasets and runs (resumable)")
    p.add_argument("--out", type=Path, default=Path("docs/results"), help="where data/real_h1.json goes")
    p.add_argument("--png", type=Path, default=Path("docs/images/real_h1.png"), help="the figure")
    p.add_argument("--tasks", nargs="+", choices=list(TASKS), default=list(TASKS),
                   help="the tasks to (re)run; the others keep their numbers from --out's real_h1.json")  # fmt: skip
    args = p.parse_args(argv)
    datasets = import_logs(args.logs, args.work / "data")
    missing = [b for b in HELD_OUT if b not in datasets]
    if missing:
        p.error(f"{args.logs} lacks the held-out logs {', '.join(missing)}")
    heldout = {b: datasets[b] for b in HELD_OUT}
    train = [d for name, d in datasets.items() if name not in HELD_OUT]
    written = args.out / "data" / "real_h1.json"
    earlier = json.loads(written.read_text()).get("tasks", {}) if written.is_file() else {}
    kept = {task: r for task, r in earlier.items() if task not in args.tasks}  # a task not rerun keeps its numbers
    results: dict = {"held_out": list(HELD_OUT), "trained_on": [d.name for d in train], "tasks": kept}
    zero_shot = score(DEFAULT_MODEL, heldout, icp=True)
    still = paired_bootstrap(zero_shot["items"]["ate_zero_motion_m"], zero_shot["items"]["ate_m"])
    results["zero_shot_default_minus_zero_motion_ate"] = [still.diff, still.low, still.high, still.verdict("lower")]
    flat = paired_bootstrap(zero_shot["items"]["map_mse_mean_map"], zero_shot["items"]["map_mse"])
    results["zero_shot_default_minus_mean_map_mse"] = [flat.diff, flat.low, flat.high, flat.verdict("lower")]
    for task in args.tasks:
        metric = TASKS[task]
        sides: dict[str, list[dict[str, list[float]]]] = {"pact": [], "scratch": []}  # per seed: per-trajectory metrics
        for seed in SEEDS:
            scratch_init = random_like_default(args.work / f"random_s{seed}", seed)
            for side, init in (("pact", DEFAULT_MODEL), ("scratch", scratch_init)):
                run = finetune(init, train, task, seed, args.work / f"{task}_{side}_s{seed}")
                sides[side].append(score(run, heldout, icp=False)["items"])
        pact, scratch = ([items[metric] for items in sides[side]] for side in ("pact", "scratch"))
        interval = paired_bootstrap(scratch, pact)
        versus = {}  # PACT against the per-trajectory baselines, on the same trajectories
        for own, baseline in VERSUS[task]:
            against = paired_bootstrap(zero_shot["items"][baseline], [items[own] for items in sides["pact"]])
            versus[baseline] = [against.diff, against.low, against.high, against.verdict("lower")]
        results["tasks"][task] = {
            "metric": metric,
            "pact": float(np.mean(pact)),
            "scratch": float(np.mean(scratch)),
            "zero_shot_default": float(np.mean(zero_shot["items"][metric])),
            "baselines": zero_shot["baselines"],
            "diff_pact_minus_scratch": [interval.diff, interval.low, interval.high],
            "verdict_pact_beats_scratch": interval.verdict("lower"),
            "trajectories": interval.items,
            "per_seed": {"pact": [float(np.mean(v)) for v in pact], "scratch": [float(np.mean(v)) for v in scratch]},
            "pact_minus_baseline": versus,
            **({"observed": observed_cells(sides, zero_shot)} if task == "mapping" else {}),
        }
        print(json.dumps({task: results["tasks"][task]}, indent=1), flush=True)
    results["tasks"] = {task: results["tasks"][task] for task in TASKS if task in results["tasks"]}
    written.parent.mkdir(parents=True, exist_ok=True)
    written.write_text(json.dumps(results, indent=1) + "\n")
    plot(results, args.png)
    print(f"wrote {written} and {args.png}")
    return 0


def plot(results: dict, png: Path) -> None:
    """Each task's seeds for PACT and Scratch beside the zero-shot default and the baselines."""
    import matplotlib.pyplot as plt

    from model.figures import save_figure

    lines = {"odometry": ("ate_zero_motion_m", "ate_icp_m"), "mapping": ("map_mse_mean_map", "map_mse_scan_lookup")}
    fig, axes = plt.subplots(1, len(results["tasks"]), figsize=(10, 3.6))
    for ax, (task, r) in zip(np.atleast_1d(axes), results["tasks"].items(), strict=True):
        for x, side in enumerate(("pact", "scratch")):
            ax.scatter([x] * len(r["per_seed"][side]), r["per_seed"][side], color=f"C{x}", zorder=3)
            ax.hlines(r[side], x - 0.25, x + 0.25, color=f"C{x}")
        ax.scatter([2], [r["zero_shot_default"]], color="C2", marker="s", zorder=3)
        for key, style in zip(lines[task], (":", "--"), strict=True):
            ax.axhline(r["baselines"][key], color="grey", ls=style, label=key.replace("_", " "))
        low, high = r["diff_pact_minus_scratch"][1:]
        ax.set_xticks([0, 1, 2], ["PACT T", "Scratch T", "zero-shot\ndefault"])
        ax.set_title(f"{task}: {r['metric']} (PACT - Scratch [{low:+.3g}, {high:+.3g}])", fontsize=9)
        ax.legend(fontsize=7)
    fig.suptitle(f"held-out buildings {', '.join(results['held_out'])}: {r['trajectories']} trajectories", fontsize=9)
    save_figure(fig, png)


if __name__ == "__main__":
    raise SystemExit(main())
