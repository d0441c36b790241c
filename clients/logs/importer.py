"""``pact data import``: a ROS bag or a CARMEN log into a dataset in the project's format
(sim/dataset.py), its scans in the sensor's own beam layout (meta.json ``sensor``).

Everything is written under ``.tmp-<name>-<pid>/`` beside the output and renamed to it in one
step once complete, so a killed import leaves only that folder (its meta.json says
``"complete": false``), never a directory that reads as a finished dataset; the next import into
the same output deletes such leftovers of processes that are gone. Local-map labels are
rendered at each pose (sim.localmap) from ``--map`` (the poses must then be in that map's frame)
or, with ``--map-from-scans``, from the occupancy grid of the log's own scans at their poses
(clients/logs/scanmap.py), which is saved as the dataset's map; without either the dataset says
``"map_labels": false`` and holds no local maps.
"""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from clients.logs.align import AlignSettings, Piece, align
from clients.logs.bagread import read_bag
from clients.logs.carmen import read_carmen
from clients.logs.scanmap import RESOLUTION_M, check_resolution, map_from_scans
from clients.logs.source import MAX_JUMP_M, log_kind
from clients.logs.splits import assign_splits
from clients.logs.streams import Streams
from sim.car import CarParams
from sim.dataset import (
    SPLITS,
    TMP_PREFIX,
    Episode,
    check_output_dir,
    episode_name,
    summarize,
    write_episode,
    write_meta,
)
from sim.diffdrive import COMMAND_NAMES, DiffDriveParams
from sim.localmap import local_map_at, local_map_config
from sim.maps import OccupancyMap, load_map_yaml, save_map


@dataclass(frozen=True)
class ImportSettings:
    bag: str
    out: str
    scan_topic: str = "/scan"
    cmd_topic: str = "/ackermann_cmd"
    odom_topic: str | None = None
    tf_frame: str | None = None
    map_yaml: str | None = None
    speed_from: str = "cmd"
    max_gap_periods: float = 3.0
    max_jump_m: float | None = None  # None: MAX_JUMP_M of the log's kind
    min_steps: int = 8
    wheelbase: float = CarParams().wheelbase
    episode_seconds: float | None = None  # cut episodes this long (s); None: one per log segment
    holdout: float | None = None  # hold out about this fraction each as val and test (clients/logs/splits.py)
    map_from_scans: bool = False  # labels from the grid of the log's own scans (clients/logs/scanmap.py)
    map_resolution: float | None = None  # m, that grid's cells; None: scanmap.RESOLUTION_M
    scan_rate_hz: float | None = None  # CARMEN: time from the file order at this rate, not the stamps
    robot: str = "car"  # car: actions are steering (a twist's through the wheelbase); diffdrive: (v, omega)

    def __post_init__(self) -> None:
        if self.map_yaml and self.map_from_scans:
            raise ValueError("--map and --map-from-scans both give the labels; choose one")
        if self.map_resolution is not None:
            if not self.map_from_scans:
                raise ValueError("--map-resolution is the cell size of --map-from-scans; give both or neither")
            check_resolution(self.map_resolution)


def robot_meta(robot: str, car: CarParams) -> dict:
    """meta.json's robot entry: the car's parameters under ``car``, a diff-drive log's kind under ``robot``."""
    if robot == "diffdrive":
        return {"robot": {"kind": "diffdrive", "speed": DiffDriveParams().speed, "source": "a robot log"}}
    return {"car": car.meta()}


def action_meta(robot: str, car: CarParams) -> dict:
    """What an action is: the car's steering, or a diff-drive robot's (v, omega) as it was commanded."""
    if robot == "diffdrive":
        return {"names": list(COMMAND_NAMES), "units": ["m/s", "rad/s"], "positive": "forward, left"}
    return {"names": ["steering"], "units": "rad", "positive": "left", "limit": car.max_steer}


def read_log(settings: ImportSettings, kind: str, *, progress: bool) -> Streams:
    """The streams of ``settings.bag``, read as ``kind`` ("bag" or "carmen")."""
    if kind == "carmen":
        return read_carmen(Path(settings.bag), wheelbase=settings.wheelbase, scan_rate_hz=settings.scan_rate_hz)
    if settings.scan_rate_hz is not None:
        raise ValueError("--scan-rate is for CARMEN logs, whose file order is their time order; a bag's "
                         "messages carry their own stamps")  # fmt: skip
    return read_bag(
        Path(settings.bag), scan_topic=settings.scan_topic, cmd_topic=settings.cmd_topic,
        odom_topic=settings.odom_topic, tf_frame=settings.tf_frame, wheelbase=settings.wheelbase, progress=progress,
    )  # fmt: skip


def map_source(settings: ImportSettings) -> str | None:
    """Where the dataset's map comes from, in meta.json ``map.source``."""
    if settings.map_from_scans:
        return "the log's own scans at their poses (every kept scan, all splits; clients/logs/scanmap.py)"
    return settings.map_yaml


def split_seconds(pieces: list[Piece], splits: list[str], period: float) -> dict[str, float]:
    """Seconds of log in each split (each step holds one scan period)."""
    seconds = dict.fromkeys(SPLITS, 0.0)
    for piece, split in zip(pieces, splits, strict=True):
        seconds[split] += float(piece.time[-1]) + period
    return {k: round(v, 3) for k, v in seconds.items()}


def measured_rate(scans: int, span_s: float, period: float, stated_hz: float | None) -> dict:
    """The scanner's rate as the log's stamps measure it (or the file order at the stated rate):
    from the median interval (what the dataset's ``dt`` is) and on average over the log's span
    (pauses and gaps included)."""
    return {
        "median_hz": round(1 / period, 4),
        "mean_hz": round((scans - 1) / span_s, 4) if span_s > 0 else None,
        "from": "the stamps of the scans read" if stated_hz is None
        else f"the file order at the stated --scan-rate {stated_hz:g} Hz",
    }  # fmt: skip


def _episode(piece: Piece, index: int, split: str, occ: OccupancyMap | None) -> Episode:
    local_map = None if occ is None else np.stack([local_map_at(occ, p) for p in piece.pose])
    return Episode(
        ranges=piece.ranges, action=piece.action, pose=piece.pose, speed=piece.speed, time=piece.time,
        local_map=local_map, status="timeout", name=episode_name(index),
        info={"index": index, "split": split, "bag_stamp_ns": piece.start_ns, "end": piece.end},
    )  # fmt: skip


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def remove_stale_temps(out: Path) -> list[Path]:
    """Delete the half-written imports into ``out`` left by killed processes (their pid in the
    name is gone): everything in them comes from the bag again, so they would only pile up.
    Those of imports still running are kept. Returns what was deleted."""
    prefix = f"{TMP_PREFIX}{out.name}-"
    stale = [p for p in out.parent.glob(f"{prefix}*")
             if p.name[len(prefix):].isdigit() and not _alive(int(p.name[len(prefix):]))]  # fmt: skip
    for path in stale:
        shutil.rmtree(path, ignore_errors=True)
    return stale


def import_bag(settings: ImportSettings, *, progress: bool = True) -> dict:
    """Import ``settings.bag`` into the new directory ``settings.out``; returns the summary."""
    t0 = time.perf_counter()
    out = Path(settings.out)
    check_output_dir(out)
    occ = load_map_yaml(settings.map_yaml) if settings.map_yaml else None
    car = CarParams()
    kind = log_kind(Path(settings.bag))
    max_jump = MAX_JUMP_M[kind] if settings.max_jump_m is None else settings.max_jump_m
    align_settings = AlignSettings(car.max_steer, settings.max_gap_periods, max_jump, settings.min_steps,
                                   settings.speed_from, settings.episode_seconds, settings.robot)  # fmt: skip
    assign_splits(0, settings.holdout)  # a bad fraction fails before the log is read
    streams = read_log(settings, kind, progress=progress)
    pieces, dropped, period = align(streams, align_settings)
    if not pieces:
        raise ValueError(f"no episode of >= {settings.min_steps} steps in {settings.bag}: dropped {dict(dropped)}"
                         + (f"; {streams.stopped}" if streams.stopped else ""))  # fmt: skip
    splits, splits_rule = assign_splits(len(pieces), settings.holdout)
    seconds = split_seconds(pieces, splits, period)
    span_s = float(streams.scan_ns[-1] - streams.scan_ns[0]) / 1e9
    rate = measured_rate(len(streams.scan_ns), span_s, period, settings.scan_rate_hz)
    if settings.map_from_scans:
        occ = map_from_scans(np.concatenate([p.ranges for p in pieces]), np.concatenate([p.pose for p in pieces]),
                             streams.layout, resolution=settings.map_resolution or RESOLUTION_M)  # fmt: skip
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(out)
    tmp = out.parent / f"{TMP_PREFIX}{out.name}-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    source = {
        "bag": str(settings.bag), "kind": kind, "topics": streams.topics, "scan_geometries": streams.scan_geometries,
        "settings": asdict(settings), "max_jump_m": max_jump, "dropped": dict(dropped), "stopped": streams.stopped,
    }  # fmt: skip
    try:
        if occ is not None:
            save_map(occ, tmp / "map.yaml")
        meta = {
            "complete": False, "sensor": asdict(streams.layout), "scan_rate_hz": 1 / period, "scan_rate": rate,
            "dt": period,
            "local_map": local_map_config(), "map_labels": occ is not None, **robot_meta(settings.robot, car),
            "map": {**occ.meta(), "source": map_source(settings), "file": "map.yaml"} if occ is not None else None,
            "action": {**action_meta(settings.robot, car), "source": streams.topics["command"]},
            "splits_rule": splits_rule, "split_seconds": seconds, "import": source,
        }  # fmt: skip
        write_meta(tmp, meta)
        summaries = []
        for i, (piece, split) in enumerate(zip(pieces, splits, strict=True)):
            info = write_episode(tmp, _episode(piece, i, split, occ), map_labels=occ is not None)
            summaries.append({k: v for k, v in info.items() if k != "arrays"})
        meta |= summarize(summaries)
        meta["wall_time_s"] = round(time.perf_counter() - t0, 2)
        write_meta(tmp, meta)
        os.rename(tmp, out)  # the dataset appears complete or not at all
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    steps = meta["total_steps"]
    return {
        "out": str(out), "episodes": len(pieces), "steps": steps, "duration_s": round(steps * period, 2),
        "log_span_s": round(span_s, 2), "kind": kind, "sensor": asdict(streams.layout),
        "scans_read": int(len(streams.scan_ns)), "scan_rate_hz": round(1 / period, 3), "scan_rate": rate,
        "topics": streams.topics, "action_source": streams.topics["command"],
        "map_labels": occ is not None, "map": meta["map"], "dropped": dict(dropped), "stopped": streams.stopped,
        "splits": {k: len(v) for k, v in meta["splits"].items()}, "split_seconds": seconds,
        "splits_rule": splits_rule, "seconds": meta["wall_time_s"],
        "scans_per_s": round(len(streams.scan_ns) / max(meta["wall_time_s"], 1e-9), 1),
    }  # fmt: skip
