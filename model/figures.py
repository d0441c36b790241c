"""Evaluation figures (PNG): integrated odometry and the scan-matching baseline vs ground truth,
predicted vs true local maps, the map error by kind of cell beside its baselines, attention maps
per layer, and training curves."""

from __future__ import annotations

import json
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from model.configuration_pact import current_name  # noqa: E402
from model.evaluation import EpisodeResult, ate, tokenize_all  # noqa: E402
from model.modeling_pact import PactModel  # noqa: E402
from sim.labels import shown  # noqa: E402


def trajectories(results: list[EpisodeResult], path: Path, count: int = 9, columns: int = 3) -> Path:
    """The first ``count`` trajectories, a grid of ``columns``: the true xy path, the model's
    integrated odometry and, where it was run, the scan-matching baseline's, in one frame each
    (metres, equal aspect)."""
    shown = results[:count]
    rows = math.ceil(len(shown) / columns)
    fig, axes = plt.subplots(rows, columns, figsize=(4 * columns, 4 * rows), squeeze=False)
    for ax, r in zip(axes.flat, shown, strict=False):
        ax.plot(r.poses_true[:, 0], r.poses_true[:, 1], "k-", label="ground truth")
        ax.plot(r.poses_pred[:, 0], r.poses_pred[:, 1], "r--", label="PACT odometry")
        title = f"{r.name}: ATE PACT {r.ate_m:.2f} m"
        if (icp := r.baselines.get("icp")) is not None:
            ax.plot(icp[:, 0], icp[:, 1], "b:", label="ICP scan matching")
            title += f", ICP {ate(icp[:, :2], r.poses_true[:, :2]):.2f} m"
        ax.plot(*r.poses_true[0, :2], "go", label="start")
        ax.set_title(f"{title}\n(zero motion {r.ate_zero_motion_m:.2f} m)", fontsize=8)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    for ax in axes.flat[len(shown) :]:
        ax.axis("off")
    axes[0][0].legend(fontsize=7)
    return save_figure(fig, path)


def local_maps(results: list[EpisodeResult], path: Path, count: int = 5) -> Path:
    """True (top; unknown cells grey) vs predicted (bottom) 64x64 local maps; robot at the
    centre, +x (forward) up."""
    picks = [(r, i) for r in results for i in (0, len(r.map_true) // 2) if len(r.map_true)][:count]
    fig, axes = plt.subplots(2, len(picks), figsize=(2.4 * len(picks), 5), squeeze=False)
    for col, (r, i) in enumerate(picks):
        for row, (img, label) in enumerate(((r.map_true[i], "true"), (r.map_probs[i], "predicted"))):
            ax = axes[row][col]
            # rows run along +x, columns along +y: flip both so forward is up and left is left
            drawn = shown(img) if label == "true" else np.asarray(img, dtype=np.float32)
            ax.imshow(drawn[::-1, ::-1], cmap="gray_r", vmin=0, vmax=1)
            ax.set_title(f"{r.name} {label}", fontsize=7)
            ax.axis("off")
    return save_figure(fig, path)


MAP_CELLS = (("all", "known cells"), ("observed", "observed"), ("free", "a beam passes"), ("hit", "a return"))


def map_errors(metrics: dict, path: Path) -> Path:
    """Map MSE of the model, the mean map and the scan lookup on all cells and on each kind the
    newest scan observes (``pact eval``'s ``map_mse*`` keys; LiDAR models)."""
    kinds = [(key, label) for key, label in MAP_CELLS if key == "all" or f"map_mse_{key}" in metrics]
    fig, axes = plt.subplots(1, len(kinds), figsize=(3 * len(kinds), 3.2), squeeze=False)
    for ax, (key, label) in zip(axes[0], kinds, strict=True):
        stem = "map_mse" if key == "all" else f"map_mse_{key}"
        lookup = "map_mse_scan_lookup" if key == "all" else f"{stem}_scan_lookup"
        values = [metrics[stem], metrics[f"{stem}_mean_map"], metrics[lookup]]
        ax.bar(["model", "mean map", "scan lookup"], values, color=["tab:red", "tab:gray", "tab:blue"])
        for x, v in enumerate(values):
            ax.text(x, v, f"{v:.4f}" if v < 0.1 else f"{v:.3f}", ha="center", va="bottom", fontsize=7)
        share = metrics.get("map_known_fraction", 1.0) if key == "all" else metrics.get(f"map_{key}_fraction", 1.0)
        ax.set_title(f"{label} ({share:.0%} of {'all' if key == 'all' else 'known'})", fontsize=8)
        ax.tick_params(labelsize=7)
    axes[0][0].set_ylabel("local-map MSE")
    fig.suptitle(f"Local-map error by cell, {metrics['data']} ({metrics['trajectories']} trajectories)", fontsize=9)
    return save_figure(fig, path)


def open_loop(results: list[EpisodeResult], out: Path) -> list[Path]:
    """The figures of an open-loop evaluation, into ``out``: model_trajectories.png and model_local_maps.png."""
    return [trajectories(results, out / "model_trajectories.png"), local_maps(results, out / "model_local_maps.png")]


@torch.no_grad()
def attention(model: PactModel, ranges: np.ndarray, actions: np.ndarray, path: Path) -> Path:
    """Head-averaged causal attention of each layer over one K-step window (s_t, a_t interleaved)."""
    model.eval()
    k = model.cfg.context_steps
    tokens = tokenize_all(model, ranges[:k])
    _, maps = model.trunk(tokens[None], torch.from_numpy(np.ascontiguousarray(actions[:k]))[None], need_weights=True)
    fig, axes = plt.subplots(1, len(maps), figsize=(3.2 * len(maps), 3.4), squeeze=False)
    for layer, (ax, w) in enumerate(zip(axes[0], maps, strict=True)):
        ax.imshow(w[0].mean(0).numpy(), cmap="viridis")
        ax.set_title(f"layer {layer}", fontsize=8)
        ax.set_xlabel("key token (s0 a0 s1 a1 ...)", fontsize=7)
        ax.set_ylabel("query token", fontsize=7)
    return save_figure(fig, path)


def training_curves(run: Path, path: Path) -> Path:
    """Every logged loss term against the step, log scale: training (RUN/metrics.jsonl) as lines,
    validation at the checkpoints (RUN/validation.jsonl, where the data has a val split) dashed
    with markers in the same colour, so a plateau, or overfitting, shows."""
    train_rows, val_rows = (_log_rows(Path(run) / name) for name in ("metrics.jsonl", "validation.jsonl"))
    names = ("loss", "action", "state", "state_copy", "odometry", "mapping", "mapping_range")
    terms = [k for k in names if train_rows and k in train_rows[0]]
    fig, ax = plt.subplots(figsize=(6, 4))
    for k in terms:
        steps, values = np.array([r["step"] for r in train_rows]), np.array([r[k] for r in train_rows])
        (line,) = ax.plot(steps, values, lw=0.6, alpha=0.25)
        window = max(1, min(25, len(values) // 10))  # a running mean: one batch's loss is noisy
        smooth = np.convolve(values, np.ones(window) / window, mode="valid")
        ax.plot(steps[window - 1 :], smooth, color=line.get_color(), lw=1.2, label=f"{k} (training, running mean)")
        if val_rows and k in val_rows[0]:
            ax.plot([r["step"] for r in val_rows], [r[k] for r in val_rows], "o--", color=line.get_color(),
                    markeredgecolor="black", zorder=3, label=f"{k} (validation)")  # fmt: skip
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    if terms:  # before the first logged step there is nothing to name
        ax.legend(fontsize=7)
    return save_figure(fig, path)


def _log_rows(path: Path) -> list[dict]:
    """A run's JSON-lines log (none: no rows), its terms under their current names (old runs too)."""
    if not path.is_file():
        return []
    return [{current_name(k): v for k, v in json.loads(line).items()} for line in path.read_text().splitlines() if line]


def validation_curves(groups: dict[str, list[Path]], term: str, path: Path) -> dict[str, dict]:
    """One validation ``term`` of several settings against the step, log scale: each setting
    (label -> its runs, e.g. seeds) as the mean over its runs with a band from their lowest to
    highest, on the checkpoints every run has. Returns label -> {"steps", "runs": run -> values}.
    ValueError when a run has no validation log or no such term."""
    curves = {}
    for label, runs in groups.items():
        per_run = {}
        for run in runs:
            rows = [r for r in _log_rows(Path(run) / "validation.jsonl") if term in r]
            if not rows:
                raise ValueError(f"{run}: no validation {term!r} (validation.jsonl has none; terms are per objective)")
            per_run[str(run)] = {r["step"]: r[term] for r in rows}
        steps = sorted(set.intersection(*(set(values) for values in per_run.values())))
        if not steps:
            raise ValueError(f"{label}: its runs share no checkpoint step")
        curves[label] = {"steps": steps, "runs": {run: [v[s] for s in steps] for run, v in per_run.items()}}
    fig, ax = plt.subplots(figsize=(6, 4))
    for label, curve in curves.items():
        values = np.array(list(curve["runs"].values()))
        runs = f"{len(values)} run" + "s" * (len(values) > 1)
        (line,) = ax.plot(curve["steps"], values.mean(0), "o-", ms=3, label=f"{label} ({runs})")
        if len(values) > 1:
            ax.fill_between(curve["steps"], values.min(0), values.max(0), color=line.get_color(), alpha=0.2)
    ax.set_yscale("log")
    ax.set(xlabel="step", ylabel=f"validation {term} loss")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    save_figure(fig, path)
    return curves


def save_figure(fig, path: Path) -> Path:
    """Write ``fig`` to ``path`` (its folder made), laid out, at the docs' resolution, and close it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
