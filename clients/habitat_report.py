"""The Habitat-style agent's report folder: its metrics and what its episodes looked like.

    <dir>/agent.json         success rate, SPL, steps, latency, ATE, map MSE, per-episode rows, settings
    <dir>/episodes.png       the map, each episode's path (green: success, red: not), start, goal
                             and integrated odometry
    <dir>/local_maps.png     a few predicted local maps beside their ground truth

Files are written to a temporary name and renamed (``clients.report``), so a killed run leaves
no half file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from clients.habitat import HabitatReport
from clients.report import _atomic, _plot_local_maps, _plt, write_json


def write_habitat_report(out_dir: str | Path, report: HabitatReport, occupancy_map, extra: dict | None = None) -> Path:
    """Write agent.json, episodes.png and local_maps.png into ``out_dir``; returns it."""
    out = Path(out_dir)
    write_json(out / "agent.json", {**report.metrics(), **(extra or {})})
    _atomic(out / "episodes.png", lambda tmp: _plot_episodes(tmp, report, occupancy_map))
    _atomic(out / "local_maps.png", lambda tmp: _plot_local_maps(tmp, report))
    return out


def _plot_episodes(path: str, report: HabitatReport, occupancy_map) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(12.5, 5.5))
    h, w = occupancy_map.blocked.shape
    ox, oy, res = occupancy_map.origin[0], occupancy_map.origin[1], occupancy_map.resolution
    ax.imshow(occupancy_map.blocked, cmap="Greys", origin="lower", extent=(ox, ox + w * res, oy, oy + h * res))
    labelled: set[str] = set()

    def label(name: str) -> str | None:
        if name in labelled:
            return None
        labelled.add(name)
        return name

    for e, row in zip(report.episodes, report.results, strict=True):
        seqs = sorted(e.truth)
        truth = np.array([e.truth[s][:2] for s in seqs])
        if not len(truth):
            continue
        outcome = "success" if row["success"] else "no success"
        ax.plot(truth[:, 0], truth[:, 1], "-", color="tab:green" if row["success"] else "tab:red", lw=1.6,
                label=label(outcome))  # fmt: skip
        odo = np.array([e.odometry[s][:2] for s in seqs if s in e.odometry])
        if len(odo):
            ax.plot(odo[:, 0], odo[:, 1], "--", color="tab:orange", lw=1.0, label=label("integrated odometry"))
        ax.plot(*truth[0], "o", color="tab:blue", ms=5, label=label("start"))
        ax.plot(*e.goal, "*", color="magenta", ms=11, label=label("goal (the beacon)"))
    m = report.metrics()
    ax.set_title(
        f"{m['episodes']} episodes on served actions: success {m['success_rate']:.2f}, SPL {m['spl']:.2f}, "
        f"mean steps {m['mean_steps']}, no reply {m['no_reply']}; odometry ATE {m['odometry_ate_m']} m"
    )
    ax.set(xlabel="x (m)", ylabel="y (m)")
    ax.set_aspect("equal")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
