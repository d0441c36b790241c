"""Training data: recorded episodes (read through ``sim.dataset``) cut into K-step windows.

Every episode is held in memory as a few contiguous arrays; a window is a start index, so the
windows of all episodes overlap (stride 1) and a multi-process DataLoader forks with the arrays
shared copy-on-write. Batches are chosen by :class:`StepBatchSampler`, a pure function of
``(seed, step)``: a run resumed at step N sees exactly the batches an uninterrupted run would,
and under DDP each rank takes its own slice of the same global batch.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from model.configuration_pact import PactConfig, ScanConfig
from model.observations import tokenizer_inputs
from model.scan_memory import compose
from sim.dataset import foreign_commands
from sim.sensor import BeamLayout, resample_ranges

OBSERVATION_KEYS = {"lidar": "ranges", "rgb": "image"}  # a batch's key for each observation kind


@dataclass
class EpisodeArrays:
    """The parts of one recorded episode that training and evaluation read."""

    name: str
    ranges: np.ndarray | None  # lidar: float32 [T, num_beams], metres (REP 117 inf/NaN kept)
    action: np.ndarray  # float32 [T, A], applied after observation t (discrete: one-hot of the index)
    pose: np.ndarray  # float32 [T, 3], (x, y, theta) in the map frame
    local_map: np.ndarray | None  # uint8 [T, 64, 64], 1 = occupied; None: the dataset has no map labels
    image: np.ndarray | None = None  # rgb: uint8 [T, H, W, 3]
    target: np.ndarray | None = None  # the policy's label when it is not ``action`` (rgb DART: the expert's)
    # False: the robot's commands are not in the model's action space (another robot's, or none
    # recorded; ``sim.dataset.foreign_commands``): ``action`` is NaN, none sent (``ActionTokenizer``),
    # and the episode trains the tokenizer, trunk, odometry and map, not the policy.
    commanded: bool = True

    @property
    def observations(self) -> np.ndarray:
        """What the state tokenizer reads: the images of an rgb episode, else the scans."""
        return self.image if self.image is not None else self.ranges

    def __len__(self) -> int:
        return len(self.action)


def wrap_angle(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def pose_deltas(pose: np.ndarray) -> np.ndarray:
    """[T, 3] poses -> [T, 3] deltas; row t is pose t in the robot frame of pose t-1 (row 0 = 0)."""
    pose = pose.astype(np.float64)
    d = np.zeros_like(pose)
    dx, dy = pose[1:, 0] - pose[:-1, 0], pose[1:, 1] - pose[:-1, 1]
    c, s = np.cos(pose[:-1, 2]), np.sin(pose[:-1, 2])
    d[1:, 0] = c * dx + s * dy
    d[1:, 1] = -s * dx + c * dy
    d[1:, 2] = wrap_angle(pose[1:, 2] - pose[:-1, 2])
    return d.astype(np.float32)


def integrate_deltas(deltas: np.ndarray, start: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pose_deltas`: chain [T, 3] deltas (row 0 ignored) from ``start`` -> [T, 3] poses."""
    poses = np.zeros((len(deltas), 3), dtype=np.float64)
    poses[0] = start
    for t in range(1, len(deltas)):
        poses[t] = compose(poses[t - 1], deltas[t])
    poses[0, 2] = wrap_angle(poses[0, 2])
    return poses


def open_sim_dataset(path: str | Path):
    """Open a recorded dataset with the sim package's reader (the one owner of the format);
    DatasetError if its local maps were drawn with an earlier label convention."""
    from sim.dataset import open_dataset
    from sim.relabel import check_labels

    ds = open_dataset(path)
    check_labels(ds)
    return ds


def commands_not_the_models(data: str | Path, cfg: PactConfig) -> str | None:
    """Why ``data``'s actions are not a model of ``cfg``'s (``sim.dataset.foreign_commands``); None where they are."""
    if cfg.observation != "lidar" or cfg.action != "continuous":
        return None
    return foreign_commands(open_sim_dataset(data).meta, cfg.action_dim)


def episode_reading(cfg: PactConfig) -> dict:
    """:func:`load_episodes`' options for a model of ``cfg``: a LiDAR's scans resampled onto its
    beams, and a robot's commands read only where they are its action space."""
    if cfg.observation != "lidar":
        return {}
    return {"scan": cfg.scan, **({"action_dim": cfg.action_dim} if cfg.action == "continuous" else {})}


def load_episodes(
    path: str | Path,
    split: str | None,
    limit: int | None = None,
    scan: ScanConfig | None = None,
    action_dim: int | None = None,
) -> list[EpisodeArrays]:
    """Read the episodes of ``split`` ("train", "val", "test" or None for all) into memory.

    With ``scan`` (a model's beam layout), LiDAR scans recorded with another scanner are
    resampled onto that model's beams (nearest beam, ``sim.sensor.resample_ranges``: the
    backbone does the same to a served scan), so one model trains on and reads any 2D LiDAR.
    With ``action_dim`` (a continuous model's), a LiDAR dataset whose commands are not the
    model's (``sim.dataset.foreign_commands``) gives NaN actions, none sent (``ActionTokenizer``), marked
    ``commanded=False``: its scans and poses still teach everything but the policy, so another
    robot's log joins a model's data."""
    ds = open_sim_dataset(path)
    onto = None if scan is None or ds.observation == "rgb" else _resampling(ds.sensor, scan)
    foreign = None if action_dim is None or ds.observation == "rgb" else foreign_commands(ds.meta, action_dim)
    names = list(ds.episode_names(split))
    if limit is not None:
        names = names[:limit]
    if not names:
        raise ValueError(f"dataset {path} has no episodes in split {split!r}")
    rgb = ds.observation == "rgb"
    one_hot = np.eye(len(ds.meta["action"]["names"]), dtype=np.float32) if rgb else None
    episodes = []
    for name in names:
        ep = ds.load(name)
        if rgb:
            action = one_hot[np.asarray(ep.action)]
        elif foreign:
            action = np.full((len(ep), action_dim), np.nan, np.float32)  # none sent (ActionTokenizer)
        else:
            action = np.array(ep.action, np.float32).reshape(len(ep), -1)
        episodes.append(
            EpisodeArrays(
                name=name,
                ranges=None if rgb else _ranges(np.array(ep.ranges, dtype=np.float32), onto),
                action=action,
                pose=np.array(ep.pose, dtype=np.float32),
                local_map=None if ep.local_map is None else np.array(ep.local_map, dtype=np.uint8),
                image=np.array(ep.image, dtype=np.uint8) if rgb else None,
                target=None if ep.expert_action is None or foreign else _labels(ep.expert_action, one_hot),
                commanded=not foreign,
            )
        )
    return episodes


def _resampling(sensor: dict, scan: ScanConfig) -> tuple[BeamLayout, BeamLayout] | None:
    """(the dataset's layout, the model's) when they point different beams, else None."""
    recorded, model = BeamLayout.from_config(sensor), scan.layout()
    return None if recorded.same_beams(model) else (recorded, model)


def _ranges(ranges: np.ndarray, onto: tuple[BeamLayout, BeamLayout] | None) -> np.ndarray:
    return ranges if onto is None else resample_ranges(ranges, *onto)


def _labels(expert_action: np.ndarray, one_hot: np.ndarray | None) -> np.ndarray:
    """A DART episode's expert actions as policy targets: one-hot (rgb) or float32 [T, A] (lidar)."""
    if one_hot is not None:
        return one_hot[np.asarray(expert_action)]
    return np.array(expert_action, np.float32).reshape(len(expert_action), -1)


def dataset_sensor(path: str | Path) -> dict:
    """The dataset's sensor: LiDAR geometry (num_beams, angle_min, angle_increment, range_min,
    range_max), or for rgb datasets the camera (height, width, fov_deg, ...)."""
    return dict(open_sim_dataset(path).sensor)


def dataset_observation(path: str | Path) -> tuple[str, dict, list[str]]:
    """(observation kind "lidar" | "rgb", sensor dict, action names) of a recorded dataset."""
    ds = open_sim_dataset(path)
    return ds.observation, dict(ds.sensor), list(ds.meta.get("action", {}).get("names", []))


def mapped_steps(k: int) -> int:
    """How many of a window's newest steps carry a mapping target during training."""
    return k - k // 2


class WindowDataset(Dataset):
    """All K-step windows of a list of episodes; item i is a dict of tensors:

    ``ranges`` [K, beams] (rgb: ``image`` uint8 [K, H, W, 3]), ``action`` [K, A], ``delta`` [K, 3]
    (pose of step t in the frame of step t-1; row 0 is zero and never used as a target),
    ``local_map`` [M, 64, 64] uint8 labels (sim.localmap: free, occupied, unknown) of the
    window's last M = :func:`mapped_steps` steps (the mapping head reads state embeddings with at
    least half a window of history; evaluation reads the newest one of a full window). Episodes
    without map labels (an imported robot log with no map) give no ``local_map``, so the mapping
    loss is skipped instead of fitting invented maps; mixing them with labelled episodes is
    refused (a batch would have labels for some rows only).

    With ``prefix_steps`` P > 0 (a streaming trunk's training) an item also holds the P steps
    before its window, ``prefix_<observation key>``, ``prefix_action`` and ``prefix_valid`` [P]
    (False for steps before the episode's start, whose arrays are zeros): the trunk runs them
    without gradients into the cache the window then attends to, as a served robot's window
    attends to everything it sent before.

    With ``scan_pairs`` the observations are the scan-pair tokenizer's [K, 2, beams] pairs
    (:func:`model.observations.tokenizer_inputs`), each step's scan with its episode's previous one.

    Where some episodes' commands are not the model's (``EpisodeArrays.commanded``), an item
    also holds ``commanded``, whether its window's are: the policy loss leaves the others out.
    """

    def __init__(
        self, episodes: list[EpisodeArrays], context_steps: int, prefix_steps: int = 0, scan_pairs: bool = False
    ):
        self.k, self.prefix = context_steps, prefix_steps
        usable = [e for e in episodes if len(e) >= context_steps]
        if not usable:
            raise ValueError(f"no episode has at least K={context_steps} steps")
        self.obs_key = OBSERVATION_KEYS["rgb" if usable[0].image is not None else "lidar"]
        self.observations = np.concatenate([tokenizer_inputs(e.observations, scan_pairs) for e in usable])
        self.action = np.concatenate([e.action for e in usable])
        labelled = any(e.target is not None for e in usable)  # then "action_target" is the policy's label
        self.target = np.concatenate([e.action if e.target is None else e.target for e in usable]) if labelled else None
        self.delta = np.concatenate([pose_deltas(e.pose) for e in usable])
        # "commanded" [B] in a batch only where some episode's commands are not the model's
        commanded = [np.full(len(e), e.commanded) for e in usable]
        self.commanded = None if all(e.commanded for e in usable) else np.concatenate(commanded)
        labelled_maps = {e.local_map is not None for e in usable}
        if len(labelled_maps) > 1:
            raise ValueError("some episodes have map labels and some do not: train them in separate runs")
        self.local_map = np.concatenate([e.local_map for e in usable]) if labelled_maps == {True} else None
        starts, firsts, offset = [], [], 0
        for e in usable:
            starts.append(np.arange(offset, offset + len(e) - context_steps + 1))
            firsts.append(np.full(len(starts[-1]), offset))
            offset += len(e)
        self.starts, self.episode_firsts = np.concatenate(starts), np.concatenate(firsts)

    def __len__(self) -> int:
        return len(self.starts)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        s = int(self.starts[i])
        w = slice(s, s + self.k)
        return {
            self.obs_key: torch.from_numpy(self.observations[w]),
            "action": torch.from_numpy(self.action[w]),
            **({} if self.target is None else {"action_target": torch.from_numpy(self.target[w])}),
            **({} if self.commanded is None else {"commanded": torch.tensor(bool(self.commanded[s]))}),
            "delta": torch.from_numpy(self.delta[w]),
            **({} if self.local_map is None else {"local_map": self._maps(s)}),
            **(self._prefix(s, int(self.episode_firsts[i])) if self.prefix else {}),
        }

    def _prefix(self, s: int, first: int) -> dict[str, torch.Tensor]:
        """The P steps before the window starting at ``s``, front-padded with zeros (invalid)
        where they would reach before its episode's first step ``first``."""
        p, held = self.prefix, min(self.prefix, s - first)
        obs = np.zeros((p, *self.observations.shape[1:]), self.observations.dtype)
        action = np.zeros((p, *self.action.shape[1:]), self.action.dtype)
        valid = np.zeros(p, bool)
        if held:
            obs[p - held :], action[p - held :], valid[p - held :] = (
                self.observations[s - held : s],
                self.action[s - held : s],
                True,
            )
        return {
            f"prefix_{self.obs_key}": torch.from_numpy(obs),
            "prefix_action": torch.from_numpy(action),
            "prefix_valid": torch.from_numpy(valid),
        }

    def _maps(self, s: int) -> torch.Tensor:
        return torch.from_numpy(self.local_map[s + self.k - mapped_steps(self.k) : s + self.k])


class StepBatchSampler(Sampler[list[int]]):
    """Yields, for steps ``start_step .. steps-1``, this rank's share of the global batch.

    The global batch of step s is a slice of a permutation of all windows seeded by
    ``(seed, s // batches_per_epoch)``; rank r of world w takes every w-th index from r.
    """

    def __init__(
        self, n: int, batch_size: int, steps: int, seed: int, start_step: int = 0, rank: int = 0, world: int = 1
    ):
        if batch_size % world:
            raise ValueError(f"batch size {batch_size} must divide evenly over {world} processes")
        if n < batch_size:
            raise ValueError(f"only {n} windows for a batch of {batch_size}")
        self.n, self.batch_size, self.steps, self.seed = n, batch_size, steps, seed
        self.start_step, self.rank, self.world = start_step, rank, world
        self.per_epoch = n // batch_size
        self._epoch, self._perm = -1, np.arange(0)

    def global_batch(self, step: int) -> np.ndarray:
        epoch, i = divmod(step, self.per_epoch)
        if epoch != self._epoch:
            self._epoch, self._perm = epoch, np.random.default_rng([self.seed, epoch]).permutation(self.n)
        return self._perm[i * self.batch_size : (i + 1) * self.batch_size]

    def __iter__(self) -> Iterator[list[int]]:
        for step in range(self.start_step, self.steps):
            yield self.global_batch(step)[self.rank :: self.world].tolist()

    def __len__(self) -> int:
        return max(0, self.steps - self.start_step)
