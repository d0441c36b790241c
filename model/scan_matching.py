"""The classical odometry baseline: point-to-point ICP between consecutive 2D LiDAR scans.

What a robotics engineer compares a learned odometry head with first. Each scan is turned into
points in its robot frame from the dataset's own beam layout (any FOV, any beam count; the
REP 117 non-finite ranges and readings outside [range_min, range_max] are dropped), and scan t
is registered onto scan t-1 (Besl & McKay 1992, with the usual robust basics):

- correspondences: each point of scan t (subsampled evenly to at most ``max_points``) to its
  nearest point of scan t-1 (a ``scipy.spatial.cKDTree`` of all of them), kept only within a
  distance threshold that starts at ``max_match_m`` and shrinks by ``shrink`` every iteration
  down to ``min_match_m`` (far pairs early, tight inliers late);
- the target's surface: scan t-1 also gets ``fill`` - 1 points evenly between each two
  neighbouring returns closer than ``fill_gap_m`` (one wall, not a depth jump). Without them a
  point snaps to the nearest beam's sample, not to the wall, which pulls every match towards
  zero motion along a wall (on the simulator's 0.5 degree scans ICP drifted 1.75 % of the
  distance driven against 0.54 % with ``fill`` = 3, at 1.5x the time);
- update: the closed-form least-squares rigid motion of the kept pairs (Kabsch, by SVD in 2D,
  reflections refused);
- stop: once the threshold is at its floor and an update moves less than ``tolerance_m`` and
  ``tolerance_rad``, or after ``max_iterations``;
- start and fallback: the previous step's motion (a constant-velocity guess, zero at the first
  step); a match with fewer than ``min_matches`` pairs at any iteration returns that guess too,
  so a lost scan (a blocked sensor, an empty field) continues the motion rather than stopping.

Numpy and scipy only: no torch, no simulator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from sim.sensor import BeamLayout


@dataclass(frozen=True)
class IcpSettings:
    """Thresholds and caps of one scan-to-scan match (module docstring)."""

    max_iterations: int = 30
    max_match_m: float = 1.0
    min_match_m: float = 0.1
    shrink: float = 0.7
    min_matches: int = 20
    max_points: int = 240
    fill: int = 3
    fill_gap_m: float = 0.3
    tolerance_m: float = 1e-4
    tolerance_rad: float = 1e-5


def scan_points(ranges: np.ndarray, layout: BeamLayout) -> np.ndarray:
    """One scan -> [N, 2] float64 points (x forward, y left) of its valid returns."""
    r = np.asarray(ranges, np.float64)
    with np.errstate(invalid="ignore"):
        keep = np.isfinite(r) & (r >= layout.range_min) & (r <= layout.range_max)
    a = layout.angles()[keep]
    return np.stack([r[keep] * np.cos(a), r[keep] * np.sin(a)], axis=1)


def surface(points: np.ndarray, settings: IcpSettings) -> cKDTree:
    """A scan's points in beam order with the points filled in between neighbouring returns on
    one surface (module docstring), as the tree that scan t+1 is matched against."""
    a, b = points[:-1], points[1:]
    near = np.hypot(*(b - a).T) < settings.fill_gap_m
    steps = (np.arange(1, settings.fill) / settings.fill)[:, None, None]
    filled = (a[near] + steps * (b[near] - a[near])).reshape(-1, 2)
    return cKDTree(np.concatenate([points, filled]))


def kabsch(p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rotation R (2x2) and translation t minimising sum ||R p_i + t - q_i||^2."""
    pc, qc = p.mean(axis=0), q.mean(axis=0)
    u, _, vt = np.linalg.svd((p - pc).T @ (q - qc))
    d = np.diag([1.0, np.sign(np.linalg.det(vt.T @ u.T))])  # a proper rotation, never a mirror
    r = vt.T @ d @ u.T
    return r, qc - r @ pc


def _rotation(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


DEFAULT = IcpSettings()


def register(
    source: np.ndarray, target: cKDTree, guess: np.ndarray, settings: IcpSettings = DEFAULT
) -> np.ndarray | None:
    """The pose (x, y, theta) of ``source``'s frame in ``target``'s that lays ``source``'s points
    on the tree's, starting from ``guess``; None when too few points match."""
    step = max(1, math.ceil(len(source) / settings.max_points))
    source = source[::step]
    rot, trans = _rotation(float(guess[2])), np.asarray(guess[:2], np.float64)
    threshold = settings.max_match_m
    for _ in range(settings.max_iterations):
        moved = source @ rot.T + trans
        dist, index = target.query(moved, distance_upper_bound=threshold)
        matched = np.isfinite(dist)
        if matched.sum() < settings.min_matches:
            return None
        d_rot, d_trans = kabsch(moved[matched], target.data[index[matched]])
        rot, trans = d_rot @ rot, d_rot @ trans + d_trans
        moved_little = np.hypot(*d_trans) < settings.tolerance_m
        turned_little = abs(math.atan2(d_rot[1, 0], d_rot[0, 0])) < settings.tolerance_rad
        if threshold <= settings.min_match_m and moved_little and turned_little:
            break
        threshold = max(settings.min_match_m, threshold * settings.shrink)
    return np.array([trans[0], trans[1], math.atan2(rot[1, 0], rot[0, 0])])


def scan_to_scan(ranges: np.ndarray, layout: BeamLayout, settings: IcpSettings = DEFAULT) -> tuple[np.ndarray, int]:
    """A trajectory's [T, beams] scans -> ([T, 3] deltas, failed matches): row t is the pose of
    scan t in the robot frame of scan t-1 (row 0 zero), the convention of ``model.data.pose_deltas``;
    a failed match repeats the previous row."""
    deltas = np.zeros((len(ranges), 3))
    failed = 0
    if not len(ranges):
        return deltas, failed
    target = surface(scan_points(ranges[0], layout), settings)
    for t in range(1, len(ranges)):
        points = scan_points(ranges[t], layout)
        found = register(points, target, deltas[t - 1], settings) if target.n >= settings.min_matches else None
        failed += found is None
        deltas[t] = deltas[t - 1] if found is None else found
        target = surface(points, settings)
    return deltas, failed
