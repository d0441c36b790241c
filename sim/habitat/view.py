"""`pact sim habitat view`: one rgb episode as a PNG: a strip of first-person frames over the
top-down map with the walked path, the start and the goal."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sim.dataset import Dataset
from sim.habitat.agent import ACTIONS
from sim.maps import load_map_yaml


def render_episode(ds: Dataset, name: str, out: Path, frames: int = 5) -> Path:
    """Write ``frames`` evenly spaced frames of episode ``name`` and its top-down path to ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = ds.load(name)
    occ = load_map_yaml(ds.root / ds.meta["map"]["file"])
    steps = np.linspace(0, len(ep) - 1, frames).round().astype(int)
    fig = plt.figure(figsize=(2.4 * frames, 6.0))
    grid = fig.add_gridspec(2, frames, height_ratios=[1, 1.3])
    for k, t in enumerate(steps):
        ax = fig.add_subplot(grid[0, k])
        ax.imshow(ep.image[t])
        ax.set_title(f"t={t}: {ACTIONS[int(ep.action[t])]}", fontsize=9)
        ax.axis("off")
    ax = fig.add_subplot(grid[1, :])
    (ox, oy, _), (w, h) = occ.origin, occ.size_m
    ax.imshow(occ.blocked[::-1], cmap="Greys", extent=(ox, ox + w, oy, oy + h), vmin=0, vmax=1.5)
    pose = np.asarray(ep.pose, dtype=np.float64)
    ax.plot(pose[:, 0], pose[:, 1], "-", color="tab:blue", lw=1.5, label="path")
    ax.plot(pose[steps, 0], pose[steps, 1], "o", color="tab:blue", ms=4, label="frames above")
    ax.plot(*pose[0, :2], "s", color="tab:green", label="start")
    goal = ep.info.get("goal")
    if goal is not None:
        ax.plot(goal[0], goal[1], "*", color="magenta", ms=14, label="goal (beacon)")
    pad = 3.0
    ax.set_xlim(pose[:, 0].min() - pad, pose[:, 0].max() + pad)
    ax.set_ylim(pose[:, 1].min() - pad, pose[:, 1].max() + pad)
    ax.set_aspect("equal")
    ax.legend(loc="best", fontsize=8)
    info = ep.info
    ax.set_title(f"{name}: {ep.status}, {len(ep)} steps, SPL {info.get('spl', float('nan')):.2f}", fontsize=10)
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out
