"""Datasets of recorded episodes: the on-disk layout, an atomic writer and a memory-mapped reader.

Layout (one directory per dataset)::

    meta.json               observation, sensor, car/agent, expert, map, seeds, episode list and splits
    map.yaml, map.png       the map the episodes were driven on (map_server format)
    episodes/ep_000000/     one directory per episode, one .npy per array + episode.json
        lidar (the default):
        ranges.npy float32 [T, 720]    action.npy float32 [T, 1]    pose.npy float32 [T, 3]
        speed.npy float32 [T]          time.npy float64 [T]         local_map.npy uint8 [T, 64, 64]
        rgb (meta.json "observation": "rgb", sim/habitat/):
        image.npy uint8 [T, H, W, 3]   action.npy int64 [T] (index)  pose, time, local_map as above

``meta.json`` without ``"observation"`` is a lidar dataset (every dataset written before rgb).
``"map_labels": false`` says its episodes have no ``local_map.npy`` (a robot log imported with
no map to render them from, ``pact data import``): training then skips the mapping loss rather
than learn from invented labels. Without the key every episode has one.

An episode is written into ``episodes/.tmp-<name>-<pid>/`` and renamed into place in one step,
so a killed recorder leaves only a ``.tmp-`` directory, which readers skip and report. Step t
holds the scan taken at pose t and the steering the expert applied after it.
"""

from __future__ import annotations

import json
import os
import shutil
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sim.bev import ranges_to_bev

__all__ = [
    "ARRAYS", "OBSERVATIONS", "Dataset", "DatasetError", "Episode", "open_dataset", "ranges_to_bev", "split_of"
]  # fmt: skip

FORMAT = "pact-sim-dataset"
VERSION = 1
STATUSES = ("goal", "crash", "timeout")
SPLITS = ("train", "val", "test")
# name -> (dtype, shape after the leading T); -1 = any size, the same in every step
ARRAYS: dict[str, tuple[str, tuple[int, ...]]] = {
    "ranges": ("float32", (-1,)),  # the sensor's own beams (meta.json "sensor": its layout)
    "action": ("float32", (-1,)),  # the robot's command: the car's [steering], a diff-drive robot's [v, omega]
    "pose": ("float32", (3,)),
    "speed": ("float32", ()),
    "time": ("float64", ()),
    "local_map": ("uint8", (64, 64)),
}
RGB_ARRAYS: dict[str, tuple[str, tuple[int, ...]]] = {
    "image": ("uint8", (-1, -1, 3)),
    "action": ("int64", ()),
    "pose": ("float32", (3,)),
    "time": ("float64", ()),
    "local_map": ("uint8", (64, 64)),
}
OBSERVATIONS = {"lidar": ARRAYS, "rgb": RGB_ARRAYS}  # meta.json "observation" -> its episode arrays
# Arrays an episode may hold besides those; written only when present, listed in episode.json.
OPTIONAL_ARRAYS: dict[str, dict[str, tuple[str, tuple[int, ...]]]] = {
    "lidar": {"expert_action": ("float32", (-1,))},  # DART or stops (sim/record.py): the expert's command (label)
    "rgb": {"expert_action": ("int64", ())},  # DART: the expert's label when ``action`` is what was executed
}
TMP_PREFIX = ".tmp-"
# meta.json ``action.source`` of a log that recorded no commands: its actions are zeros standing in
NO_ACTIONS = "none recorded"


def records_actions(meta: dict) -> bool:
    """False for a dataset whose actions are placeholders (``NO_ACTIONS``): action metrics on it
    would score a policy against zeros."""
    return meta.get("action", {}).get("source") != NO_ACTIONS


def foreign_commands(meta: dict, action_dim: int) -> str | None:
    """Why a LiDAR dataset's actions cannot be a model's with ``action_dim`` continuous values
    (None: they can): it recorded none, or its robot is commanded with another number of values
    (a diff-drive robot's (v, omega) beside the car's steering). Training, evaluation and
    ``pact robot replay`` then read or send them as none sent."""
    if not records_actions(meta):
        return f"the dataset recorded no actions (meta action source {NO_ACTIONS!r}): they are read as none sent"
    names = meta.get("action", {}).get("names") or ["steering"]
    if len(names) != action_dim:
        return (
            f"its robot is commanded with {len(names)} value(s) ({', '.join(names)}) and the model acts with "
            f"{action_dim}: its actions are read as none sent"
        )
    return None


class DatasetError(ValueError):
    """A dataset directory that cannot be read or written as asked; the message says why."""


@dataclass(kw_only=True)
class Episode:
    """One episode; lidar episodes have ranges + speed, rgb episodes an image instead."""

    action: np.ndarray  # lidar: float32 [T, 1] steering (rad, + = left) applied after scan t; rgb: int64 [T] index
    pose: np.ndarray  # float32 [T, 3] (x, y, theta) in the map frame when observation t was taken
    time: np.ndarray  # float64 [T] s since the episode started (rgb: the step index)
    status: str  # "goal" | "crash" | "timeout"
    ranges: np.ndarray | None = None  # lidar: float32 [T, num_beams] in the sensor's layout
    speed: np.ndarray | None = None  # lidar: float32 [T] m/s
    image: np.ndarray | None = None  # rgb: uint8 [T, H, W, 3]
    local_map: np.ndarray | None = None  # uint8 [T, 64, 64] (see sim/localmap.py); None: no map labels
    expert_action: np.ndarray | None = None  # DART: the expert's action (label); rgb int64 [T], lidar float32 [T, 1]
    name: str = ""
    info: dict = field(default_factory=dict)  # episode.json: seed, start, goal, split, ...

    @property
    def observation(self) -> str:
        return "rgb" if self.image is not None else "lidar"

    def __len__(self) -> int:
        first = next(a for a in (self.image, self.ranges, self.action) if a is not None)
        return int(first.shape[0])


def episode_arrays(observation: str, map_labels: bool = True) -> dict[str, tuple[str, tuple[int, ...]]]:
    """The arrays every episode of a dataset holds (``local_map`` only with map labels)."""
    return {k: v for k, v in OBSERVATIONS[observation].items() if map_labels or k != "local_map"}


def split_of(index: int) -> str:
    """Split by episode index: 90% train, 5% val (index % 20 == 18), 5% test (index % 20 == 19)."""
    return {18: "val", 19: "test"}.get(index % 20, "train")


def episode_name(index: int) -> str:
    return f"ep_{index:06d}"


def _write_json_atomic(path: Path, doc: dict) -> None:
    tmp = path.with_name(f"{TMP_PREFIX}{path.name}-{os.getpid()}")
    tmp.write_text(json.dumps(doc, indent=1))
    os.replace(tmp, path)


def summarize(summaries: list[dict]) -> dict:
    """The meta.json fields a finished recording adds, from its episodes' summaries (any order)."""
    summaries = sorted(summaries, key=lambda s: s["name"])
    steps = sum(s["steps"] for s in summaries)
    counts = {s: sum(e["status"] == s for e in summaries) for s in STATUSES}
    return {
        "complete": True,
        "episodes": [{k: e[k] for k in ("name", "steps", "status", "split")} for e in summaries],
        "splits": {sp: [e["name"] for e in summaries if e["split"] == sp] for sp in SPLITS},
        "total_steps": steps,
        "status_counts": counts,
        "goal_rate": counts["goal"] / len(summaries),
        "mean_episode_steps": steps / len(summaries),
    }


def check_output_dir(path: Path) -> None:
    """Refuse to record into a directory that exists and is not empty (nothing gets overwritten)."""
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise DatasetError(f"output directory {path} exists and is not empty; choose a new one")


def write_meta(root: Path, meta: dict) -> None:
    _write_json_atomic(root / "meta.json", {"format": FORMAT, "version": VERSION, **meta})


def write_episode(root: Path, episode: Episode, *, map_labels: bool = True) -> dict:
    """Write ``episode`` under ``root/episodes`` atomically; returns its summary (episode.json).
    ``map_labels=False``: the dataset has no local maps (meta.json ``"map_labels": false``)."""
    if episode.status not in STATUSES:
        raise DatasetError(f"episode status must be one of {STATUSES}, got {episode.status!r}")
    steps = len(episode)
    arrays = {}
    optional = {k: v for k, v in OPTIONAL_ARRAYS[episode.observation].items() if getattr(episode, k) is not None}
    for name, (dtype, shape) in {**episode_arrays(episode.observation, map_labels), **optional}.items():
        if getattr(episode, name) is None:
            raise DatasetError(f"episode {episode.name}: a {episode.observation} episode needs {name}")
        value = np.ascontiguousarray(getattr(episode, name), dtype=dtype)
        if not _shape_ok(value.shape, steps, shape):
            raise DatasetError(f"episode {episode.name}: {name} has shape {value.shape}, expected {(steps, *shape)}")
        arrays[name] = value
    final = root / "episodes" / episode.name
    tmp = root / "episodes" / f"{TMP_PREFIX}{episode.name}-{os.getpid()}"
    tmp.mkdir(parents=True)
    try:
        for name, value in arrays.items():
            with open(tmp / f"{name}.npy", "wb") as f:
                np.save(f, value)
                f.flush()
                os.fsync(f.fileno())
        info = {**episode.info, "name": episode.name, "steps": steps, "status": episode.status}
        info["arrays"] = {name: {"dtype": str(v.dtype), "shape": list(v.shape)} for name, v in arrays.items()}
        (tmp / "episode.json").write_text(json.dumps(info, indent=1))
        os.rename(tmp, final)  # atomic: the episode appears complete or not at all
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return info


def _shape_ok(actual: tuple[int, ...], steps: int, shape: tuple[int, ...]) -> bool:
    """``actual`` is (steps, *shape), a -1 in ``shape`` matching any size."""
    expected = (steps, *shape)
    return len(actual) == len(expected) and all(e in (-1, a) for a, e in zip(actual, expected, strict=True))


def _check_episode(path: Path, observation: str, map_labels: bool) -> dict:
    """episode.json of a finished episode, after checking every array's header against it."""
    try:
        info = json.loads((path / "episode.json").read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DatasetError(f"episode {path.name}: unreadable episode.json ({e})") from e
    if info.get("status") not in STATUSES or not isinstance(info.get("steps"), int):
        raise DatasetError(f"episode {path.name}: episode.json lacks a valid status/steps")
    arrays = {**episode_arrays(observation, map_labels), **_optional_in(info, observation)}
    for name, (dtype, shape) in arrays.items():
        try:
            arr = np.load(path / f"{name}.npy", mmap_mode="r")
        except (OSError, ValueError) as e:
            raise DatasetError(f"episode {path.name}: {name}.npy is missing or corrupt ({e})") from e
        if arr.dtype != np.dtype(dtype) or not _shape_ok(arr.shape, info["steps"], shape):
            raise DatasetError(
                f"episode {path.name}: {name}.npy is {arr.dtype}{list(arr.shape)}, "
                f"expected {dtype}{[info['steps'], *shape]}"
            )
    return info


def _optional_in(info: dict, observation: str) -> dict[str, tuple[str, tuple[int, ...]]]:
    """The optional arrays an episode's episode.json lists."""
    return {k: v for k, v in OPTIONAL_ARRAYS[observation].items() if k in info.get("arrays", {})}


class Dataset:
    """A recorded dataset; episodes load as memory-mapped arrays."""

    def __init__(self, root: Path, meta: dict, episodes: dict[str, dict], skipped: list[tuple[str, str]]):
        self.root = root
        self.meta = meta
        self.sensor: dict = meta["sensor"]
        self.observation: str = meta.get("observation", "lidar")  # "lidar" | "rgb"
        self.map_labels: bool = bool(meta.get("map_labels", True))  # False: episodes have no local_map
        self.episodes = episodes  # name -> episode.json, sorted by name
        self.skipped = skipped  # (directory name, reason) of what was not loaded

    def __len__(self) -> int:
        return len(self.episodes)

    def episode_names(self, split: str | None = None) -> list[str]:
        if split is not None and split not in SPLITS:
            raise DatasetError(f"split must be one of {SPLITS} or None, got {split!r}")
        return [n for n, info in self.episodes.items() if split is None or info.get("split") == split]

    def load(self, name: str) -> Episode:
        if name not in self.episodes:
            raise DatasetError(f"no episode {name!r} in {self.root}")
        info = self.episodes[name]
        path = self.root / "episodes" / name
        names = [*episode_arrays(self.observation, self.map_labels), *_optional_in(info, self.observation)]
        arrays = {k: np.load(path / f"{k}.npy", mmap_mode="r") for k in names}
        return Episode(**arrays, status=info["status"], name=name, info=info)

    def total_steps(self, split: str | None = None) -> int:
        return sum(self.episodes[n]["steps"] for n in self.episode_names(split))


def open_dataset(path: str | os.PathLike, *, skip_corrupt: bool = False) -> Dataset:
    """Open a dataset directory. Half-written (``.tmp-``) episodes are skipped with a warning;
    a corrupt finished episode raises DatasetError, or is skipped too when ``skip_corrupt``."""
    root = Path(path)
    try:
        meta = json.loads((root / "meta.json").read_text())
    except FileNotFoundError:
        raise DatasetError(f"{root} is not a dataset: no meta.json") from None
    except (OSError, json.JSONDecodeError) as e:
        raise DatasetError(f"{root}/meta.json is unreadable: {e}") from e
    if meta.get("format") != FORMAT or "sensor" not in meta:
        raise DatasetError(f"{root}/meta.json is not a {FORMAT} meta file")
    observation = meta.get("observation", "lidar")
    if observation not in OBSERVATIONS:
        raise DatasetError(
            f"{root}/meta.json: unknown observation {observation!r}, expected one of {list(OBSERVATIONS)}"
        )
    episodes: dict[str, dict] = {}
    skipped: list[tuple[str, str]] = []
    ep_dir = root / "episodes"
    for entry in sorted(ep_dir.iterdir()) if ep_dir.is_dir() else []:
        if entry.name.startswith(TMP_PREFIX):
            skipped.append((entry.name, "half-written episode (recorder stopped while writing it)"))
            continue
        try:
            episodes[entry.name] = _check_episode(entry, observation, bool(meta.get("map_labels", True)))
        except DatasetError as e:
            if not skip_corrupt:
                raise
            skipped.append((entry.name, str(e)))
    if skipped:
        warnings.warn(f"{root}: skipped {len(skipped)} episode(s): {skipped[:3]}", stacklevel=2)
    return Dataset(root, meta, episodes, skipped)
