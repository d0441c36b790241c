"""The recording loop both recorders share (lidar ``sim/record.py``, rgb ``sim/habitat/record.py``).

It writes the map and the not-yet-complete ``meta.json`` first, records the episodes in a spawn
pool with a progress bar (each worker writes its episodes atomically), then completes the meta
with the summary, so a killed recording reads as incomplete, never as a finished dataset.
"""

from __future__ import annotations

import multiprocessing as mp
import time
from collections.abc import Callable
from pathlib import Path

from sim.dataset import summarize, write_meta
from sim.maps import OccupancyMap, save_map


def record_episodes(
    out: Path,
    occ: OccupancyMap,
    meta: dict,
    *,
    episodes: int,
    workers: int,
    init_worker: Callable[..., None],
    initargs: tuple,
    record_one: Callable[[int], dict],
    desc: str = "record",
    progress: bool = True,
) -> tuple[dict, list[dict]]:
    """Record episodes ``0 .. episodes-1`` with ``record_one(index) -> episode summary`` (module
    level, so spawn can pickle it) into ``out``; returns the completed meta (written) and the
    summaries. Callers add their own fields to the meta and write it again if they need to."""
    from tqdm import tqdm

    out.mkdir(parents=True, exist_ok=True)
    save_map(occ, out / "map.yaml")
    write_meta(out, meta)
    summaries: list[dict] = []
    steps = goals = 0
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(min(workers, episodes), initializer=init_worker, initargs=initargs) as pool:
        bar = tqdm(total=episodes, unit="ep", disable=not progress, desc=desc)
        for info in pool.imap_unordered(record_one, range(episodes)):
            summaries.append(info)
            steps += info["steps"]
            goals += info["status"] == "goal"
            rate = steps / (time.perf_counter() - t0)
            bar.set_postfix(steps=steps, steps_s=f"{rate:.0f}", goal=f"{goals / len(summaries):.0%}")
            bar.update()
        bar.close()
    meta = {**meta, **summarize(summaries), "wall_time_s": round(time.perf_counter() - t0, 2)}
    write_meta(out, meta)
    return meta, summaries
