"""The report's PNG figures, drawn from the stored result JSONs only (no model, no data), so
``pact reproduce --report-only`` redraws them anywhere."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from pact.reproduce.h1 import VARIANTS  # noqa: E402

STYLE = {"scratch-F": "C0--", "scratch-T": "C0-", "pact-F": "C3--", "pact-T": "C3-"}


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def convergence(curves: dict[str, dict[str, list[dict]]], episodes: int, path: Path) -> Path:
    """H1: held-out metric vs finetuning step, pretrained vs scratch (task -> variant -> points)."""
    labels = {"odometry": ("ate_m", "odometry ATE (m)"), "mapping": ("map_mse", "mapping MSE")}
    baselines = {"odometry": ("ate_zero_motion_m", "zero motion"), "mapping": ("map_mse_mean_map", "mean map")}
    fig, axes = plt.subplots(1, len(curves), figsize=(5.5 * len(curves), 4), squeeze=False)
    for ax, (task, by_variant) in zip(axes[0], curves.items(), strict=True):
        key, label = labels[task]
        for variant in VARIANTS:
            pts = by_variant.get(variant) or []
            if pts:
                ax.plot([p["step"] for p in pts], [p[key] for p in pts], STYLE[variant], marker="o", label=variant)
        first = next((pts[0] for pts in by_variant.values() if pts), None)
        base_key, base_label = baselines[task]
        if first and base_key in first:
            ax.axhline(first[base_key], color="gray", ls=":", label=f"{base_label} (same trajectories)")
        ax.set_xlabel("finetuning step")
        ax.set_ylabel(label)
        ax.set_title(f"{task}, {episodes} training episodes", fontsize=9)
        ax.legend(fontsize=8)
    return _save(fig, path)


def metric_curves(series: dict[str, list[dict]], key: str, ylabel: str, title: str, path: Path) -> Path:
    """One held-out metric vs training step for several runs (model size, sequence length)."""
    fig, ax = plt.subplots(figsize=(6, 4))
    for label, pts in series.items():
        if pts:
            ax.plot([p["step"] for p in pts], [p[key] for p in pts], marker="o", label=label)
    ax.set_xlabel("pretraining step")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    return _save(fig, path)


def model_size(rows: list[dict[str, Any]], straight_m: float | None, path: Path) -> Path:
    """Action MAE and closed-loop metres vs depth, one line per delay condition."""
    layers = [r["layers"] for r in rows]
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    a.plot(layers, [r["action_mae_rad"] for r in rows], "ko-")
    a.set_xscale("log", base=2)
    a.set_xticks(layers, [str(n) for n in layers])
    a.set_xlabel("transformer layers")
    a.set_ylabel("held-out action MAE (rad)")
    for kind in rows[0]["closed_loop"]:
        label = f"{kind} delay" if kind != "none" else "no delay"
        b.plot(layers, [r["closed_loop"][kind]["metres_mean"] for r in rows], marker="o", label=label)
    if straight_m is not None:
        b.axhline(straight_m, color="gray", ls=":", label="driving straight")
    b.set_xscale("log", base=2)
    b.set_xticks(layers, [str(n) for n in layers])
    b.set_xlabel("transformer layers")
    b.set_ylabel("metres until a crash (mean)")
    b.set_ylim(bottom=0)
    for ax in (a, b):
        ax.ticklabel_format(axis="y", useOffset=False)
    b.legend(fontsize=8)
    return _save(fig, path)


def prompting(result: dict[str, Any], path: Path, bins: int = 40) -> Path:
    """State-distribution heatmaps (start-pose frame) of straight vs turning prompts."""
    kinds = [k for k in ("straight", "turning") if k in result]
    xy = {k: np.concatenate([np.asarray(r["xy"]) for r in result[k]["runs"]]) for k in kinds}
    everything = np.concatenate(list(xy.values()))
    lo, hi = everything.min(axis=0) - 0.5, everything.max(axis=0) + 0.5
    side = float(max(hi - lo))
    centre = (lo + hi) / 2
    extent = [centre[1] - side / 2, centre[1] + side / 2, centre[0] - side / 2, centre[0] + side / 2]
    fig, axes = plt.subplots(1, len(kinds), figsize=(5 * len(kinds), 4.6), squeeze=False)
    for ax, k in zip(axes[0], kinds, strict=True):
        # y (left) on the horizontal axis, flipped so left is left; x (forward) up.
        h, _, _ = np.histogram2d(xy[k][:, 0], -xy[k][:, 1], bins=bins,
                                 range=[[extent[2], extent[3]], [-extent[1], -extent[0]]])  # fmt: skip
        ax.imshow(np.log1p(h), origin="lower", extent=[-extent[1], -extent[0], extent[2], extent[3]], cmap="magma")
        n = len(result[k]["runs"])
        steer = result[k]["mean_abs_steer_next15_rad"]
        after = "crashed during the prompt" if steer is None else f"mean |steer| after it {steer:.3f} rad"
        ax.set_title(f"{k} prompt ({n} runs): {after}", fontsize=8)
        ax.set_xlabel("lateral (m): robot's left <-  -> right")
        ax.set_ylabel("x forward from the start (m)")
    return _save(fig, path)


def attention(result: dict[str, Any], path: Path) -> Path:
    """Head-averaged attention of each layer, then each head of the last layer."""
    maps = [(f"layer {i} (mean of heads)", np.asarray(w)) for i, w in enumerate(result["layers_head_mean"])]
    maps += [(f"last layer, head {i}", np.asarray(w)) for i, w in enumerate(result["last_layer_heads"])]
    cols = max(len(result["layers_head_mean"]), len(result["last_layer_heads"]))
    fig, axes = plt.subplots(2, cols, figsize=(3 * cols, 6.2), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    n_layers = len(result["layers_head_mean"])
    for i, (title, w) in enumerate(maps):
        ax = axes[0][i] if i < n_layers else axes[1][i - n_layers]
        ax.axis("on")
        ax.imshow(w, cmap="viridis")
        ticks = range(0, len(w), 2)
        ax.set_xticks(ticks, [f"s{t // 2}" for t in ticks], fontsize=6)
        ax.set_yticks(ticks, [f"s{t // 2}" for t in ticks], fontsize=6)
        ax.set_title(title, fontsize=8)
    return _save(fig, path)
