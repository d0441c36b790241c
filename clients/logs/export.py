"""``pact data export``: one dataset episode as an MCAP log (clients/logs/mcaplog.py).

Step t is stamped at the episode's ``time[t]`` after ``start_ns``: its scan, pose, local map
(when the dataset has map labels) and the action applied after that scan (the a_t of sim/record.py).
"""

from __future__ import annotations

from pathlib import Path

from clients.logs.mcaplog import McapLog
from sim.dataset import open_dataset
from sim.labels import occupancy_grid_values
from sim.localmap import LOCAL_MAP_EXTENT_M
from sim.sensor import BeamLayout

START_NS = 1_000_000_000_000_000_000  # where an exported episode's clock starts (2001-09-09)


def export_episode(dataset: str | Path, episode: int | str, out: str | Path, start_ns: int = START_NS) -> dict:
    """Write ``episode`` (an index or a name) of ``dataset`` to ``out``; returns counts per topic."""
    ds = open_dataset(dataset)
    names = ds.episode_names()
    name = names[episode] if isinstance(episode, int) else episode
    ep = ds.load(name)
    layout = BeamLayout.from_config(ds.sensor)
    with McapLog(out) as log:
        for t in range(len(ep)):
            ns = start_ns + int(round(float(ep.time[t]) * 1e9))
            log.scan(ns, ep.ranges[t], layout)
            x, y, yaw = (float(v) for v in ep.pose[t])
            log.pose(ns, x, y, yaw, speed=float(ep.speed[t]))
            if ep.local_map is not None:
                log.local_map(ns, occupancy_grid_values(ep.local_map[t]), LOCAL_MAP_EXTENT_M)
            log.action(ns, float(ep.action[t, 0]), float(ep.speed[t]))
    return {"episode": name, "steps": len(ep), "out": str(out), "messages": dict(log.counts)}
