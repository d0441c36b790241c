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
from clients.report import _atomic, _plot_local_maps, map_figure, save_map_figure, write_json


def write_habitat_report(out_dir: str | Path, report: HabitatReport, occupancy_map, extra: dict | None = None) -> Path:
    """Write agent.json, episodes.png and local_maps.png into ``out_dir``; returns it."""
    out = Path(out_dir)
    write_json(out / "agent.json", {**report.metrics(), **(extra or {})})
    _atomic(out / "episodes.png", lambda tmp: _plot_episodes(tmp, report, occupancy_map))
    _atomic(out / "local_maps.png", lambda tmp: _plot_local_maps(tmp, report))
    return out


def _plot_episodes(path: str, report: HabitatReport, occupancy_map) -> None:
    fig, ax = map_figure(occupancy_map)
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
    title = (
        f"{m['episodes']} episodes on served actions: success {m['success_rate']:.2f}, SPL {m['spl']:.2f}, "
        f"mean steps {m['mean_steps']}, no reply {m['no_reply']}; odometry ATE {m['odometry_ate_m']} m"
    )
    save_map_figure(fig, ax, path, title)
