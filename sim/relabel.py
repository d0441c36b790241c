"""Redraw a dataset's local-map labels from its own map and poses (``pact data relabel``).

The labels' convention (``sim.localmap``) is part of what a mapping head learns: a head trained
on one convention and scored on another is scored on the wrong thing. meta.json's
``local_map.convention`` names the convention a dataset was drawn with, training and evaluation
refuse one drawn with another, and this redraws it, an episode at a time, each file atomically.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from tqdm import tqdm

from sim.dataset import TMP_PREFIX, Dataset, DatasetError, open_dataset, write_meta
from sim.localmap import local_map_at, local_map_config
from sim.maps import load_map_yaml


def labels_are_current(ds: Dataset) -> bool:
    """Whether ``ds``'s local maps were drawn with this code's convention (or it has none)."""
    drawn = ds.meta.get("local_map", {}).get("convention")
    return not ds.map_labels or drawn == local_map_config()["convention"]


def check_labels(ds: Dataset) -> None:
    """DatasetError, with the command that fixes it, for labels of an earlier convention."""
    if not labels_are_current(ds):
        raise DatasetError(
            f"{ds.root}'s local maps were drawn with an earlier label convention; "
            f"redraw them from its map: pact data relabel {ds.root}"
        )


def relabel(path: str | os.PathLike, progress: bool = True) -> int:
    """Redraw every episode's ``local_map.npy`` of the dataset at ``path`` from its ``map.yaml``
    and poses, then mark meta.json current; returns the number of maps drawn."""
    ds = open_dataset(path)
    if not ds.map_labels:
        raise DatasetError(f"{ds.root} has no local-map labels to redraw")
    if not (ds.root / "map.yaml").is_file():
        raise DatasetError(f"{ds.root} has no map.yaml to draw labels from")
    occ = load_map_yaml(ds.root / "map.yaml")
    drawn = 0
    for name in tqdm(ds.episode_names(), desc=f"relabel {ds.root.name}", disable=not progress):
        episode = ds.root / "episodes" / name
        maps = np.stack([local_map_at(occ, pose) for pose in np.load(episode / "pose.npy")])
        _save_atomic(episode / "local_map.npy", maps)
        drawn += len(maps)
    write_meta(ds.root, ds.meta | {"local_map": local_map_config()})
    return drawn


def _save_atomic(path: Path, array: np.ndarray) -> None:
    tmp = path.with_name(f"{TMP_PREFIX}{path.name}-{os.getpid()}")
    with open(tmp, "wb") as f:
        np.save(f, array)
    os.replace(tmp, path)
