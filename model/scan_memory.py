"""The local map's memory: the robot's earlier scans, placed by its own odometry, added to the
mapping head's logits as log-odds.

The mapping head reads one embedding and the newest scan, so what that scan does not see it can
only guess; behind a 180° scanner that is the corridor the robot just drove through, which its
earlier scans saw. Each of the last ``PactConfig.mapping_memory_scans`` scans is placed where the
odometry head's chained deltas say it was taken, relative to the newest, and every cell it
observes adds the inverse sensor model's log-odds (``sim.sensor.LOG_ODDS_HIT`` where its beam
returns in the cell, ``LOG_ODDS_FREE`` where the beam passes the cell), as a log-odds grid of a
real log is built (``clients.logs.scanmap``). The newest scan is not added: the head has read it.

Each beam is marched from where its scan was taken, as ``sim.localmap.scan_cells`` marches the
newest scan from the centre. numpy only, so a served mapping head runs it: served, the worker
keeps a robot's recent scans and deltas in a :class:`ScanMemory`; evaluated,
``model.evaluation`` takes them from the trajectory.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from sim.sensor import LOG_ODDS_FREE, LOG_ODDS_HIT


def compose(pose, delta) -> np.ndarray:
    """``pose`` (x, y, theta) moved by ``delta`` (dx, dy, dtheta) given in its own frame (an
    odometry step), theta kept in [-pi, pi)."""
    x, y, theta = (float(v) for v in pose)
    dx, dy, dtheta = (float(v) for v in delta)
    c, s = math.cos(theta), math.sin(theta)
    return np.array([x + c * dx - s * dy, y + s * dx + c * dy, (theta + dtheta + math.pi) % (2 * math.pi) - math.pi])


def in_frame_of(origin: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """``pose`` expressed in the frame of ``origin`` (both in one world frame)."""
    dx, dy = float(pose[0] - origin[0]), float(pose[1] - origin[1])
    c, s = math.cos(float(origin[2])), math.sin(float(origin[2]))
    return np.array([c * dx + s * dy, -s * dx + c * dy, float(pose[2] - origin[2])])


@dataclass(frozen=True)
class ScanPoints:
    """One scan in its own frame, marched once: where its beams pass ([2, N] x, y) and return ([2, H])."""

    passed: np.ndarray
    hits: np.ndarray


class CellGeometry:
    """The local map's cells (``sim.localmap``'s convention: rows along +x, columns along +y, the
    robot at the centre) and the beams of the model's scan layout ``scan``, with the distances
    along a beam at which it is sampled."""

    def __init__(self, scan, size: int, extent_m: float):
        self.size, self.cell, self.half = size, extent_m / size, extent_m / 2
        angles = scan.angle_min + scan.angle_increment * np.arange(scan.num_beams)
        self.cos, self.sin = np.cos(angles), np.sin(angles)
        self.range_min, self.range_max = scan.range_min, scan.range_max
        self.samples = np.arange(self.cell / 4, scan.range_max, self.cell / 2)  # half a cell apart: none skipped

    def points(self, ranges: np.ndarray) -> ScanPoints:
        """Scan ``ranges`` as points in its own frame: the samples each beam passes before its
        return (or to range_max where +inf) and the returns; NaN and -inf say nothing."""
        r = np.asarray(ranges, np.float64)
        returned = np.isfinite(r) & (r >= self.range_min) & (r <= self.range_max)
        free_to = np.where(returned, r, np.where(r == math.inf, self.range_max, 0.0))
        beam, step = np.nonzero(self.samples[None, :] < free_to[:, None])
        d = self.samples[step]
        passed = np.stack([d * self.cos[beam], d * self.sin[beam]])
        return ScanPoints(passed, np.stack([r[returned] * self.cos[returned], r[returned] * self.sin[returned]]))

    def log_odds(self, scan: ScanPoints, pose: np.ndarray) -> np.ndarray:
        """float32 [S, S] what ``scan`` taken at ``pose`` (x, y, theta in this map's frame) says of
        each cell: the cells ``sim.localmap.scan_cells`` finds for a scan at the centre, each beam
        marched from ``pose`` (a return's cell is a hit, the cells before it passed)."""
        c, s = math.cos(float(pose[2])), math.sin(float(pose[2]))
        turn, shift = np.array([[c, -s], [s, c]]), np.asarray(pose[:2], np.float64)[:, None]
        passed, hit = self._cells(turn @ scan.passed + shift), self._cells(turn @ scan.hits + shift)
        return np.where(hit, LOG_ODDS_HIT, np.where(passed, LOG_ODDS_FREE, 0.0)).astype(np.float32)

    def _cells(self, xy: np.ndarray) -> np.ndarray:
        """bool [S, S]: the cells any of the points ``xy`` [2, N] lies in."""
        i, j = np.floor((xy + self.half) / self.cell).astype(np.int64)
        on = (i >= 0) & (i < self.size) & (j >= 0) & (j < self.size)
        out = np.zeros(self.size * self.size, bool)
        out[i[on] * self.size + j[on]] = True
        return out.reshape(self.size, self.size)

    def evidence(self, scans: list[ScanPoints], poses: np.ndarray) -> np.ndarray:
        """float32 [S, S]: the log-odds of ``scans`` taken at ``poses`` [M, 3], added up."""
        total = np.zeros((self.size, self.size), np.float32)
        for scan, pose in zip(scans, poses, strict=True):
            total += self.log_odds(scan, pose)
        return total


def trajectory_evidence(
    cells: CellGeometry, scans: np.ndarray, poses: np.ndarray, rows: np.ndarray, memory: int
) -> np.ndarray:
    """float32 [len(rows), S, S]: for each step t in ``rows``, the evidence of scans t-memory..t-1
    of a trajectory's ``scans`` [T, beams], placed by its estimated world ``poses`` [T, 3]."""
    out = np.zeros((len(rows), cells.size, cells.size), np.float32)
    marched: dict[int, ScanPoints] = {}  # each scan marched once, however many rows remember it
    for i, t in enumerate(rows):
        earlier = range(max(0, t - memory), t)
        for u in earlier:
            if u not in marched:
                marched[u] = cells.points(scans[u])
        placed = np.array([in_frame_of(poses[t], poses[u]) for u in earlier]).reshape(-1, 3)
        out[i] = cells.evidence([marched[u] for u in earlier], placed)
    return out


class ScanMemory:
    """One robot's last scans and the odometry steps between them (a served mapping head's state):
    :meth:`add` each step in order, then :meth:`evidence` is the newest step's."""

    def __init__(self, scans: int):
        self.steps: deque[tuple[int, ScanPoints, np.ndarray]] = deque(maxlen=scans + 1)  # (seq, scan, delta to it)

    @property
    def last_seq(self) -> int:
        return self.steps[-1][0] if self.steps else -1

    def add(self, seq: int, scan: ScanPoints, delta: np.ndarray | None) -> None:
        """Scan ``seq`` and the odometry step from the previous one to it; ``delta`` None starts
        again (the first scan, or one after a gap: the scans before it cannot be placed)."""
        if delta is None:
            self.steps.clear()
        self.steps.append((seq, scan, np.zeros(3) if delta is None else np.asarray(delta, np.float64)))

    def evidence(self, cells: CellGeometry) -> np.ndarray:
        """float32 [S, S] log-odds of the scans before the newest, in the newest's frame."""
        return self.read(cells)[0]

    def read(self, cells: CellGeometry) -> tuple[np.ndarray, np.ndarray]:
        """(:meth:`evidence`, bool [S, S] the cells any held scan observed, the newest's included):
        what a served map can call known, where an OccupancyGrid would otherwise say -1."""
        held = list(self.steps)
        if not held:
            return np.zeros((cells.size, cells.size), np.float32), np.zeros((cells.size, cells.size), bool)
        poses = [np.zeros(3)]
        for _, _, delta in held[1:]:
            poses.append(compose(poses[-1], delta))
        each = [cells.log_odds(scan, in_frame_of(poses[-1], q)) for (_, scan, _), q in zip(held, poses, strict=True)]
        evidence = np.sum(each[:-1], axis=0, dtype=np.float32) if len(each) > 1 else np.zeros_like(each[0])
        return evidence, np.any(np.stack(each) != 0, axis=0)
