"""Relative pose error (RPE) of an estimated 2D trajectory, as SLAM and odometry benchmarks report it.

ATE says where a trajectory ends up; it grows with the trajectory's length and is dominated by
early heading errors. RPE says how fast an estimate drifts per metre driven, which is what
compares across datasets, speeds and trajectory lengths. The definition is the KITTI odometry
benchmark's (Geiger, Lenz & Urtasun 2012, ``evaluate_odometry.cpp`` of its devkit; the relative
relations of Kümmerle et al. 2009, "On measuring the accuracy of SLAM algorithms"):

- path length d_t: the true xy distance travelled from step 0 to step t;
- pairs: for each segment length L in ``LENGTHS_M`` and every first step i, the pair (i, j) with
  j the first step whose d_j > d_i + L (none if the trajectory ends first);
- error: E = (T̂_i^-1 T̂_j)^-1 (T_i^-1 T_j) between the estimated (T̂) and true (T) relative
  motions; translational error ||t(E)|| / L (reported in %, i.e. m per 100 m), rotational error
  |θ(E)| / L (reported in deg/m);
- the reported value: the mean over all pairs of all trajectories, pooled (KITTI's average), so a
  longer trajectory weighs more; per trajectory, the mean over its own pairs.

Two differences from KITTI, both of scale: KITTI's lengths are 100..800 m on car drives of
kilometres, ours 2..10 m on trajectories of about 20 m (100 steps at 13 Hz and 2.5 m/s); and KITTI
takes every 10th frame as a first step to save time, this takes every step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LENGTHS_M = (2.0, 4.0, 6.0, 8.0, 10.0)


@dataclass(frozen=True)
class RelativeErrors:
    """One trajectory's pairs: translational (m per m) and rotational (rad per m) errors."""

    trans: np.ndarray  # [P]
    rot: np.ndarray  # [P]


def path_lengths(poses: np.ndarray) -> np.ndarray:
    """[T, 3] poses -> [T] xy distance travelled from the first pose."""
    steps = np.hypot(*np.diff(np.asarray(poses, np.float64)[:, :2], axis=0).T)
    return np.concatenate([[0.0], np.cumsum(steps)])


def relative_motion(poses: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """[P, 3]: pose j in the frame of pose i, for each pair (T_i^-1 T_j)."""
    poses = np.asarray(poses, np.float64)
    d = poses[j, :2] - poses[i, :2]
    c, s = np.cos(poses[i, 2]), np.sin(poses[i, 2])
    dtheta = np.angle(np.exp(1j * (poses[j, 2] - poses[i, 2])))
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], dtheta], axis=1)


def relative_errors(estimate: np.ndarray, truth: np.ndarray, lengths: tuple[float, ...] = LENGTHS_M) -> RelativeErrors:
    """Every KITTI pair of one trajectory (module docstring); ``estimate`` and ``truth`` [T, 3]."""
    dist = path_lengths(truth)
    first, last, length = [], [], []
    for seg in lengths:
        j = np.searchsorted(dist, dist + seg, side="right")  # the first step past d_i + L
        i = np.flatnonzero(j < len(dist))
        first.append(i)
        last.append(j[i])
        length.append(np.full(len(i), seg))
    i, j, seg = (np.concatenate(x) for x in (first, last, length))
    est, true = relative_motion(estimate, i, j), relative_motion(truth, i, j)
    # ||t(E)|| is the distance between the two relative translations (rotating both keeps it).
    trans = np.hypot(*(est[:, :2] - true[:, :2]).T)
    rot = np.abs(np.angle(np.exp(1j * (true[:, 2] - est[:, 2]))))
    return RelativeErrors(trans / seg, rot / seg)


def summary(errors: list[RelativeErrors], name: str = "") -> dict[str, float | int]:
    """The pooled means ``rpe_trans{name}_pct`` and ``rpe_rot{name}_deg_per_m`` ({} without pairs)."""
    trans, rot = (np.concatenate([getattr(e, k) for e in errors]) for k in ("trans", "rot"))
    if not len(trans):
        return {}
    return {
        f"rpe_trans{name}_pct": float(100 * trans.mean()),
        f"rpe_rot{name}_deg_per_m": float(np.degrees(rot.mean())),
    }
