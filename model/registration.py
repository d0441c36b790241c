"""Scan registration inside the graph: the odometry head's geometric half.

A learned odometry head that only sees embeddings learns the motion its training data had at
its rate (docs/model.md): on a real robot at another rate it was worse than standing still. A
scan matcher does not care what drove: it lays one scan on the other. This module is such a
matcher, written in torch ops that ONNX opset 17 has, so the exported odometry head registers
the two scans itself, and it takes the learned head's estimate as a Gaussian prior, so where
the geometry says nothing (a long corridor's axis, an empty field) the learned motion stands:

    minimise  sum_i w_i (n_i . (R p_i + t - q_i))^2  +  (x - x_prior)^T Lambda (x - x_prior)

over x = (dx, dy, dtheta), the pose of scan t in scan t-1's frame (``model.data.pose_deltas``).

- points: each scan's valid returns (finite, within [range_min, cutoff]) at the model layout's
  beam angles; invalid beams never match;
- correspondences (projective, as in KinectFusion's ICP): a point of scan t, moved by the
  current x, is looked up at the beam of scan t-1 nearest its bearing: one gather, no KD-tree;
- start: the prior, its heading replaced by the best of a sweep of ``search_rad`` around it
  (``heading_search``): projective matching converges only from near the answer;
- target surface: scan t-1's point there and the normal of the line through the returns
  ``normal_span`` beams either side, kept when those lie on one surface (``gap_m`` a beam apart);
- robust weights: a pair counts while the moved point lies within a threshold of its target;
  the threshold starts at ``max_match_m`` and shrinks by ``shrink`` per iteration to ``min_match_m``;
- update: one Gauss-Newton step of the point-to-line cost plus the prior, a 3x3 solve written
  out (ONNX has no matrix inverse), ``iterations`` times, unrolled.

Gradients flow through the solve into the prior and its precision (training detaches the prior
there and fits it to the motion directly: model/training.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class RegistrationSettings:
    """One scan-to-scan match's iterations and thresholds (module docstring)."""

    iterations: int = 12
    max_match_m: float = 1.0
    min_match_m: float = 0.1
    shrink: float = 0.8
    gap_m: float = 0.3
    normal_span: int = 1
    cutoff_m: float = 30.0
    search_rad: float = math.radians(30)
    search_step_beams: int = 2
    search_tolerance_m: float = 0.1


def scan_points(ranges: torch.Tensor, angles: torch.Tensor, range_min: float, cutoff: float):
    """[B, N] ranges -> ([B, N, 2] points in the scan's frame, [B, N] bool valid)."""
    valid = torch.isfinite(ranges) & (ranges >= range_min) & (ranges <= cutoff)
    r = torch.where(valid, ranges, torch.zeros_like(ranges))
    return torch.stack([r * torch.cos(angles), r * torch.sin(angles)], -1), valid


def solve3(h: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """[B, 3, 3] symmetric positive definite h, [B, 3] g -> h^-1 g by the adjugate."""
    a, b, c = h[:, 0, 0], h[:, 0, 1], h[:, 0, 2]
    d, e, f = h[:, 1, 1], h[:, 1, 2], h[:, 2, 2]
    c00, c01, c02 = d * f - e * e, c * e - b * f, b * e - c * d
    c11, c12, c22 = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * c00 + b * c01 + c * c02
    g0, g1, g2 = g[:, 0], g[:, 1], g[:, 2]
    x = torch.stack(
        [c00 * g0 + c01 * g1 + c02 * g2, c01 * g0 + c11 * g1 + c12 * g2, c02 * g0 + c12 * g1 + c22 * g2], -1
    )
    return x / det.unsqueeze(-1)


class ScanRegistration(torch.nn.Module):
    """(scan t-1, scan t, prior pose, prior precision) -> the registered pose of scan t in t-1's
    frame, for scans in one beam layout: ``num_beams`` beams from ``angle_min`` every
    ``angle_increment`` (the model's, so every robot's scans arrive resampled onto it)."""

    def __init__(
        self,
        num_beams: int,
        angle_min: float,
        angle_increment: float,
        range_min: float,
        settings: RegistrationSettings = RegistrationSettings(),
    ):
        super().__init__()
        self.settings, self.range_min = settings, range_min
        self.num_beams, self.angle_min, self.angle_increment = num_beams, angle_min, angle_increment
        self.full_circle = abs(num_beams * angle_increment - 2 * math.pi) < 1e-6
        angles = angle_min + angle_increment * torch.arange(num_beams, dtype=torch.float64)
        self.register_buffer("angles", angles.float(), persistent=False)
        reach = int(settings.search_rad / angle_increment) // settings.search_step_beams * settings.search_step_beams
        shifts = torch.arange(-reach, reach + 1, settings.search_step_beams)
        self.register_buffer("shifts", shifts, persistent=False)

    def heading_search(self, previous: torch.Tensor, current: torch.Tensor, prior: torch.Tensor) -> torch.Tensor:
        """The prior with its heading replaced by the best of a sweep around it: the rotation
        whose beam shift lays most of scan t's ranges within ``search_tolerance_m`` of scan t-1's
        (translation ignored). Projective matching converges only from near the answer, and a
        robot turning in place at another rate than the prior learned starts far from it."""
        n = self.num_beams
        centre = torch.round(prior[:, 2:3] / self.angle_increment)  # [B, 1] beams
        shift = centre + self.shifts.to(prior.dtype)  # [B, K]
        index = torch.remainder(torch.arange(n, device=prior.device).to(prior.dtype)[None, None] + shift[..., None], n)
        b = previous.shape[0]
        shifted = previous.gather(1, index.long().reshape(b, -1)).reshape(b, -1, n)  # [B, K, N]
        close = (shifted - current.unsqueeze(1)).abs() < self.settings.search_tolerance_m  # NaN, inf: False
        best = close.float().sum(-1).argmax(-1, keepdim=True)  # [B, 1]
        heading = shift.gather(1, best) * self.angle_increment
        return torch.cat([prior[:, :2], heading], -1)

    def surface(self, ranges: torch.Tensor):
        """Scan t-1 -> its points [B, N, 2], unit normals [B, N, 2] and [B, N] usable."""
        points, valid = scan_points(ranges, self.angles, self.range_min, self.settings.cutoff_m)
        k = self.settings.normal_span
        if self.full_circle:
            after, before = points.roll(-k, 1), points.roll(k, 1)
            valid_after, valid_before = valid.roll(-k, 1), valid.roll(k, 1)
        else:  # the edge beams lack a neighbour on one side: never usable
            after = torch.cat([points[:, k:], points[:, -k:]], 1)
            before = torch.cat([points[:, :k], points[:, :-k]], 1)
            edge = torch.zeros_like(valid[:, :k])
            valid_after = torch.cat([valid[:, k:], edge], 1)
            valid_before = torch.cat([edge, valid[:, :-k]], 1)
        tangent = after - before
        length = torch.sqrt((tangent * tangent).sum(-1))
        usable = valid & valid_after & valid_before & (length < 2 * k * self.settings.gap_m) & (length > 1e-6)
        normal = torch.stack([-tangent[..., 1], tangent[..., 0]], -1) / length.clamp(min=1e-6).unsqueeze(-1)
        return points, normal, usable

    def forward(
        self, previous: torch.Tensor, current: torch.Tensor, prior: torch.Tensor, precision: torch.Tensor
    ) -> torch.Tensor:
        """[B, N] scans t-1 and t, [B, 3] prior pose, [3] prior precision (1/m^2, 1/m^2, 1/rad^2)
        -> [B, 3] pose (dx, dy, dtheta) of scan t in scan t-1's frame."""
        s = self.settings
        target, normal, usable = self.surface(previous)
        source, valid = scan_points(current, self.angles, self.range_min, s.cutoff_m)
        lam = torch.eye(3, dtype=prior.dtype, device=prior.device) * precision  # diag_embed has no ONNX op
        pose = self.heading_search(previous, current, prior) if self.full_circle else prior
        threshold = s.max_match_m
        n = self.num_beams
        for _ in range(s.iterations):
            cos, sin = torch.cos(pose[:, 2:3]), torch.sin(pose[:, 2:3])
            rx = cos * source[..., 0] - sin * source[..., 1]
            ry = sin * source[..., 0] + cos * source[..., 1]
            qx, qy = rx + pose[:, 0:1], ry + pose[:, 1:2]
            beam = torch.round((torch.atan2(qy, qx) - self.angle_min) / self.angle_increment)
            if self.full_circle:
                beam = torch.remainder(beam, n)
                inside = valid
            else:
                inside = valid & (beam >= 0) & (beam <= n - 1)
                beam = beam.clamp(0, n - 1)
            index = beam.long()
            tx, ty = target[..., 0].gather(1, index), target[..., 1].gather(1, index)
            nx, ny = normal[..., 0].gather(1, index), normal[..., 1].gather(1, index)
            dx, dy = qx - tx, qy - ty
            near = (dx * dx + dy * dy) < threshold * threshold
            w = (inside & usable.gather(1, index) & near).to(pose.dtype)
            e = nx * dx + ny * dy
            jacobian = torch.stack([nx, ny, nx * -ry + ny * rx], -1)  # d e / d (tx, ty, theta)
            wj = jacobian * w.unsqueeze(-1)
            h = wj.transpose(1, 2) @ jacobian + lam
            g = (wj * e.unsqueeze(-1)).sum(1) + precision * (pose - prior)
            pose = pose - solve3(h, g)
            threshold = max(s.min_match_m, threshold * s.shrink)
        return pose
