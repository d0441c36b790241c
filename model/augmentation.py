"""SE(2) augmentation of scan windows for odometry training: every scan seen again from a pose
moved a little from where it was taken.

Why: the odometry head's prior reads embeddings and actions, and on one robot's recordings it
learns that robot's motion at that rate (the simulator's car: about 0.19 m straight ahead per
scan). A real robot drives otherwise (slower or faster, turning on the spot, at 4 Hz or 40 Hz),
and there the prior is confidently wrong. Moving each scan's pose by a random ``delta`` and
re-projecting its returns gives motions no recording had (sideways, backwards, turning), with
labels exact by construction: the pose of scan t in scan t-1's frame becomes

    delta_{t-1}^-1 * (pose t in t-1's frame) * delta_t.

Re-projection: every valid return (a finite range) becomes a point, moves into the new frame and
lands on the beam nearest its new bearing, the nearest return winning a beam (a z-buffer). A beam
no return lands on is filled from its two neighbours when they lie on one surface (a moved scan
spreads its points, and a scan resampled from a coarser scanner repeats each one); otherwise it
keeps what the same bearing read before when that was no return (REP 117 ``+inf`` or ``-inf``),
and is ``NaN`` (no valid reading) where a return was: what a move uncovers was never seen. The
field of view stays the scanner's: a beam that read ``NaN`` (a 180-degree scanner's back half, a
dropout) reads ``NaN`` again. Nothing occluded is invented, which is why the moves stay small
(``Se2Jitter``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from sim.sensor import BeamLayout

SURFACE_GAP_M = 0.3  # two neighbouring returns this close lie on one surface (the registration's gap)


@dataclass(frozen=True)
class Se2Jitter:
    """How far each scan's pose may move: uniform in [-shift_m, shift_m] along x and along y,
    and in [-turn_rad, turn_rad] of heading, independently per scan."""

    shift_m: float = 0.0
    turn_rad: float = 0.0

    @property
    def active(self) -> bool:
        return self.shift_m > 0 or self.turn_rad > 0

    def sample(self, shape: tuple[int, ...], device: torch.device | None = None) -> torch.Tensor:
        """[*shape, 3] pose offsets (x, y, theta) from the global torch RNG (seeded per training step)."""
        u = torch.rand(*shape, 3, device=device) * 2 - 1
        return u * torch.tensor([self.shift_m, self.shift_m, self.turn_rad], device=device)


def compose(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """[..., 3] SE(2) poses: a * b (b expressed in a's frame)."""
    c, s = torch.cos(a[..., 2]), torch.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    theta = torch.remainder(a[..., 2] + b[..., 2] + math.pi, 2 * math.pi) - math.pi
    return torch.stack([x, y, theta], -1)


def inverse(a: torch.Tensor) -> torch.Tensor:
    """[..., 3] SE(2) poses -> their inverses."""
    c, s = torch.cos(a[..., 2]), torch.sin(a[..., 2])
    return torch.stack([-(c * a[..., 0] + s * a[..., 1]), s * a[..., 0] - c * a[..., 1], -a[..., 2]], -1)


def moved_deltas(delta: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """[B, K, 3] pose deltas (row t: pose t in t-1's frame) and [B, K + 1, 3] offsets (offset 0
    moves the scan before the window) -> the deltas between the moved poses."""
    return compose(compose(inverse(offsets[:, :-1]), delta), offsets[:, 1:])


def reproject(ranges: torch.Tensor, offsets: torch.Tensor, layout: BeamLayout) -> torch.Tensor:
    """[S, N] scans in ``layout`` and [S, 3] offsets -> [S, N] the scans seen from each scan's
    pose moved by its offset (module docstring)."""
    n, inc, angle_min = layout.num_beams, layout.angle_increment, layout.angle_min
    full_circle = abs(layout.span - 2 * math.pi) < 1e-6
    angles = angle_min + inc * torch.arange(n, device=ranges.device, dtype=ranges.dtype)
    hit = torch.isfinite(ranges)
    r = torch.where(hit, ranges, torch.zeros_like(ranges))
    px, py = r * torch.cos(angles) - offsets[:, :1], r * torch.sin(angles) - offsets[:, 1:2]
    c, s = torch.cos(offsets[:, 2:]), torch.sin(offsets[:, 2:])
    qx, qy = c * px + s * py, -s * px + c * py  # R(-theta) (p - t)
    beam = torch.round((torch.atan2(qy, qx) - angle_min) / inc).long()
    if full_circle:
        beam = torch.remainder(beam, n)
    landed = hit & (beam >= 0) & (beam < n)
    index = torch.where(landed, beam, torch.full_like(beam, n))  # column n collects what falls outside
    zbuffer = torch.full((len(ranges), n + 1), math.inf, dtype=ranges.dtype, device=ranges.device)
    zbuffer.scatter_reduce_(1, index, torch.sqrt(qx * qx + qy * qy), reduce="amin")
    moved = zbuffer[:, :n]
    filled = torch.isfinite(moved)
    if full_circle:
        left, right = moved.roll(1, 1), moved.roll(-1, 1)
    else:
        edge = torch.full_like(moved[:, :1], math.inf)
        left, right = torch.cat([edge, moved[:, :-1]], 1), torch.cat([moved[:, 1:], edge], 1)
    closable = ~filled & torch.isfinite(left) & torch.isfinite(right) & ((left - right).abs() < SURFACE_GAP_M)
    moved = torch.where(closable, (left + right) / 2, moved)
    # Otherwise the bearing's old reading when it had no return: the beam a rotation brings there.
    before = torch.round((angles + offsets[:, 2:] - angle_min) / inc).long()
    if full_circle:
        before = torch.remainder(before, n)
    seen = (before >= 0) & (before < n)
    old = ranges.gather(1, before.clamp(0, n - 1))
    nan = torch.full_like(old, math.nan)
    fallback = torch.where(seen & ~torch.isfinite(old), old, nan)
    # The field of view is the scanner's, fixed on the robot: a beam that read NaN (not looked at)
    # reads NaN from the moved pose too.
    return torch.where(torch.isnan(ranges), nan, torch.where(filled | closable, moved, fallback))


def jitter_window(batch: dict[str, torch.Tensor], jitter: Se2Jitter, layout: BeamLayout, pairs: bool) -> dict:
    """A training batch with every scan of every window moved (``ranges`` [B, K, N], or the
    scan-pair tokenizer's [B, K, 2, N]) and its ``delta`` [B, K, 3] moved with them; the actions,
    maps and everything else are left as they were (this is for the odometry loss alone)."""
    ranges, delta = batch["ranges"], batch["delta"]
    b, k = delta.shape[:2]
    offsets = jitter.sample((b, k + 1), ranges.device)
    # Window row t's scan takes offset t + 1; a pair's earlier scan (t - 1) takes offset t.
    moves = torch.stack([offsets[:, :-1], offsets[:, 1:]], 2) if pairs else offsets[:, 1:]
    moved = reproject(ranges.reshape(-1, ranges.shape[-1]), moves.reshape(-1, 3), layout).view_as(ranges)
    return batch | {"ranges": moved, "delta": moved_deltas(delta, offsets)}
