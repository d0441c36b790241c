"""`pact sim view`: one episode as a PNG (map + trajectory + goal, a scan, its local-map truth)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sim.dataset import Dataset, ranges_to_bev
from sim.labels import shown
from sim.localmap import LOCAL_MAP_EXTENT_M
from sim.maps import load_map_yaml
from sim.sensor import beam_angles


def render_episode(ds: Dataset, name: str, out: Path, step: int = -1) -> Path:
    """Write a three-panel figure of episode ``name`` at ``step`` (-1 = its middle step)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = ds.load(name)
    steps = len(ep)
    t = steps // 2 if step < 0 else min(step, steps - 1)
    occ = load_map_yaml(ds.root / ds.meta["map"]["file"])
    pose = np.asarray(ep.pose, dtype=np.float64)
    goal = ep.info.get("goal")
    ranges = np.asarray(ep.ranges[t], dtype=np.float64)
    angles = beam_angles(ds.sensor)
    hit = np.isfinite(ranges)
    px, py = ranges[hit] * np.cos(angles[hit]), ranges[hit] * np.sin(angles[hit])

    fig = plt.figure(figsize=(16, 6.5))
    grid = fig.add_gridspec(2, 3, width_ratios=[2.6, 1, 1], height_ratios=[1, 1])
    ax_map = fig.add_subplot(grid[:, 0])
    (w, h), (ox, oy, _) = occ.size_m, occ.origin
    shade = np.where(occ.grid < 0, 0.6, np.where(occ.blocked == 1, 0.0, 1.0))
    ax_map.imshow(shade, origin="lower", cmap="gray", vmin=0, vmax=1, extent=(ox, ox + w, oy, oy + h))
    ax_map.plot(pose[:, 0], pose[:, 1], "-", color="tab:blue", lw=1.5, label="trajectory")
    ax_map.plot(*pose[0, :2], "o", color="tab:green", ms=8, label="start")
    if goal is not None:
        ax_map.plot(goal[0], goal[1], "*", color="tab:red", ms=16, label="goal")
    c, s = np.cos(pose[t, 2]), np.sin(pose[t, 2])
    ax_map.scatter(pose[t, 0] + c * px - s * py, pose[t, 1] + s * px + c * py, s=1, color="tab:orange", label="scan")
    ax_map.arrow(pose[t, 0], pose[t, 1], 0.8 * c, 0.8 * s, width=0.12, color="tab:purple")
    ax_map.set_title(f"{name}: {ep.status}, {steps} steps ({steps * ds.meta['dt']:.1f} s), step {t} shown")
    ax_map.set_xlabel("x (m)")
    ax_map.set_ylabel("y (m)")
    ax_map.legend(loc="upper right", fontsize=8)

    half = LOCAL_MAP_EXTENT_M / 2
    panels = [
        (fig.add_subplot(grid[0, 1]), shown(ep.local_map[t]), "local map truth (15 m, heading up; grey: unknown)"),
        (fig.add_subplot(grid[0, 2]), ranges_to_bev(ep.ranges[t], ds.sensor, size=200, extent_m=15.0), "BEV 200x200"),
    ]
    for ax, img, title in panels:
        # Rows run along +x (forward) and columns along +y (left): draw x up and y to the left.
        ax.imshow(img, origin="lower", cmap="gray_r", vmin=0, vmax=1, extent=(-half, half, -half, half))
        ax.invert_xaxis()
        ax.plot(0, 0, "^", color="tab:purple", ms=8)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("y (m, left)")
        ax.set_ylabel("x (m, forward)")
    panels[0][0].scatter(py, px, s=1, color="tab:orange")
    ax_scan = fig.add_subplot(grid[1, 1:], projection="polar")
    ax_scan.plot(angles, np.where(hit, ranges, np.nan), ".", ms=1.5, color="tab:orange")
    ax_scan.set_theta_zero_location("N")
    ax_scan.set_rmax(ds.sensor["range_max"])
    ax_scan.set_title(f"scan at step {t} (0 = forward, CCW), {hit.sum()}/{len(ranges)} returns", fontsize=9)
    steer = np.degrees(np.asarray(ep.action[:, 0]))
    ax_in = ax_map.inset_axes([0.0, -0.36, 1.0, 0.17])
    ax_in.plot(np.arange(steps) * ds.meta["dt"], steer, lw=1)
    ax_in.set_ylabel("steer (deg)", fontsize=8)
    ax_in.set_xlabel("time (s)", fontsize=8)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return out
