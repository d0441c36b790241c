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

from sim.dataset import Episode, episode_name, split_of, summarize, write_episode, write_meta
from sim.maps import OccupancyMap, save_map

# What one worker process records with (set once per process by the pool initializer).
_WORKER: dict = {}


def _init_worker(make_episode: Callable, occ: OccupancyMap, cfg: object, root: str) -> None:
    _WORKER.update(make_episode=make_episode, occ=occ, cfg=cfg, root=Path(root))


def _record_one(index: int) -> dict:
    """Record episode ``index`` and write it atomically; returns its summary (episode.json)."""
    w = _WORKER
    episode = w["make_episode"](w["occ"], w["cfg"], index, episode_name(index))
    episode.info.update(index=index, split=split_of(index), seed=[w["cfg"].seed, index])
    info = write_episode(w["root"], episode)
    info.pop("arrays")
    return info


def record_episodes(
    out: Path,
    occ: OccupancyMap,
    cfg: object,
    meta: dict,
    make_episode: Callable[[OccupancyMap, object, int, str], Episode],
    *,
    desc: str = "record",
    progress: bool = True,
) -> tuple[dict, list[dict]]:
    """Record episodes ``0 .. cfg.episodes-1`` into ``out`` in ``cfg.workers`` processes, episode
    i being ``make_episode(occ, cfg, i, name)`` (module level, so spawn can pickle it; it is fully
    determined by (cfg.seed, i), so a dataset does not depend on the worker count). Returns the
    completed meta (written) and the episode summaries; callers may add fields and write again."""
    from tqdm import tqdm

    out.mkdir(parents=True, exist_ok=True)
    save_map(occ, out / "map.yaml")
    write_meta(out, meta)
    summaries: list[dict] = []
    steps = goals = 0
    t0 = time.perf_counter()
    episodes, workers = cfg.episodes, min(cfg.workers, cfg.episodes)
    initargs = (make_episode, occ, cfg, str(out))
    with mp.get_context("spawn").Pool(workers, initializer=_init_worker, initargs=initargs) as pool:
        bar = tqdm(total=episodes, unit="ep", disable=not progress, desc=desc)
        for info in pool.imap_unordered(_record_one, range(episodes)):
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
