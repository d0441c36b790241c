"""The drive report folder: what a closed-loop run did, as PNGs and one JSON file.

    <dir>/drive.json        driving metrics, latencies, monitor budget status, run settings
    <dir>/trajectory.png    the map, the driven path (ground truth) and integrated odometry (goals
                            are not drawn: the PACT policy is not goal-conditioned)
    <dir>/local_maps.png    a few predicted local maps beside their ground truth

Every file is written to a temporary name and renamed, so a killed run leaves no half file.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

from clients.robot import DriveReport
from sim.labels import shown


def _atomic(path: Path, write) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)


def write_json(path: Path, data: dict) -> None:
    def write(tmp: str) -> None:
        with open(tmp, "w") as f:
            json.dump(data, f, indent=2)
            f.write("\n")

    _atomic(path, write)


def write_drive_report(out_dir: str | Path, report: DriveReport, occupancy_map, extra: dict | None = None) -> Path:
    """Write drive.json, trajectory.png and local_maps.png into ``out_dir``; returns it."""
    out = Path(out_dir)
    write_json(out / "drive.json", {**report.metrics(), **(extra or {})})
    _atomic(out / "trajectory.png", lambda tmp: _plot_trajectory(tmp, report, occupancy_map))
    _atomic(out / "local_maps.png", lambda tmp: _plot_local_maps(tmp, report))
    return out


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def map_figure(occupancy_map):
    """A figure with the map drawn in metres: (fig, ax) for paths on top (see :func:`save_map_figure`)."""
    fig, ax = _plt().subplots(figsize=(12.5, 5.5))
    h, w = occupancy_map.blocked.shape
    ox, oy, res = occupancy_map.origin[0], occupancy_map.origin[1], occupancy_map.resolution
    ax.imshow(occupancy_map.blocked, cmap="Greys", origin="lower", extent=(ox, ox + w * res, oy, oy + h * res))
    ax.autoscale(False)  # the map's extent: odometry that drifts off the map is clipped, not zoomed out to
    return fig, ax


def save_map_figure(fig, ax, path: str, title: str) -> None:
    ax.set_title(title)
    ax.set(xlabel="x (m)", ylabel="y (m)")
    ax.set_aspect("equal")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _plt().close(fig)


def _plot_trajectory(path: str, report: DriveReport, occupancy_map) -> None:
    fig, ax = map_figure(occupancy_map)
    for i, e in enumerate(report.episodes):
        seqs = sorted(e.truth)
        truth = np.array([e.truth[s][:2] for s in seqs])
        if len(truth) == 0:
            continue
        ax.plot(truth[:, 0], truth[:, 1], "-", color="tab:blue", lw=1.8, label="ground truth" if i == 0 else None)
        odo = np.array([e.odometry[s][:2] for s in seqs if s in e.odometry])
        if len(odo):
            ax.plot(
                odo[:, 0], odo[:, 1], "--", color="tab:orange", lw=1.2, label="integrated odometry" if i == 0 else None
            )
        ax.plot(*truth[0], "o", color="tab:green", ms=5, label="start" if i == 0 else None)
        if e.end == "crashed":
            ax.plot(*truth[-1], "x", color="k", ms=9, mew=2, label="crash" if i == 0 else None)
    m = report.metrics()
    title = (
        f"{m['metres_driven']} m driven on received actions in {m['seconds']} s; crashes {m['crashes']}, "
        f"goals {m['goals_reached']}, late actions {m['late_actions']}; odometry ATE {m['odometry_ate_m']} m"
    )
    save_map_figure(fig, ax, path, title)


def _plot_local_maps(path: str, report: DriveReport, count: int = 4) -> None:
    plt = _plt()
    pairs = [(s, e.predicted_maps[s], e.maps[s]) for e in report.episodes for s in sorted(e.predicted_maps)]
    picks = [pairs[i] for i in np.linspace(0, len(pairs) - 1, min(count, len(pairs))).astype(int)] if pairs else []
    fig, axes = plt.subplots(2, max(len(picks), 1), figsize=(2.6 * max(len(picks), 1), 5.4), squeeze=False)
    for col, (seq, predicted, truth) in enumerate(picks):
        # Rows run along +x (forward), columns along +y (left): show forward up, left to the left.
        axes[0, col].imshow(np.rot90(predicted.astype(np.float32) / 100.0, 2), cmap="Greys", vmin=0, vmax=1)
        axes[0, col].set_title(f"predicted, scan {seq}", fontsize=9)
        axes[1, col].imshow(np.rot90(shown(truth), 2), cmap="Greys", vmin=0, vmax=1)
        axes[1, col].set_title("ground truth (grey: unknown)", fontsize=9)
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    if not picks:
        axes[0, 0].text(0.5, 0.5, "no map replies", ha="center")
    fig.suptitle(f"Local maps, 15 x 15 m around the robot, forward up (MSE {report.metrics()['map_mse']})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
