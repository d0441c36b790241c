"""Scan: robot -> backbone on ``pact/<robot>/scan`` (ROS LaserScan fields)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from server.protocol.codec import (
    MAX_SCAN_BYTES,
    ProtocolError,
    f32_bytes,
    finite_float,
    get_field,
    pack,
    pose_field,
    unpack,
)
from server.protocol.keys import now_ns
from sim.scanners import SERVED
from sim.sensor import BeamLayout


@dataclass
class Scan:
    """One LiDAR scan (ROS LaserScan fields) and the action applied after the previous scan.

    ``action`` is a_{t-1} for this scan s_t (zeros for a robot's first scan), or empty: none sent
    (a robot commanded otherwise than the model acts, or driven by something else, that uses
    the odometry and the map only; ``PactConfig.action_none_token`` says how the model reads
    it). ``stamp_ns`` is the sensor time (LaserScan header.stamp, the robot's clock); ``sent_ns``
    is when the robot published it (its clock too) and is what end-to-end latency is measured from.

    ``reset_pose`` makes this scan the first of a new trajectory: the backbone starts a new
    window with it and odometry restarts at that pose. Carrying the reset inside the scan keeps
    it in order with the scans (a separate control message travels on another publisher, and
    Zenoh orders messages per publisher only).
    """

    seq: int
    stamp_ns: int
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    ranges: np.ndarray  # [num_beams] float32, REP 117: +inf no return, -inf too close, NaN invalid
    action: np.ndarray  # [action_dim] float32, or [0]: none sent
    sent_ns: int = 0
    reset_pose: tuple[float, float, float] | None = None

    @property
    def num_beams(self) -> int:
        return int(self.ranges.shape[0])


def full_circle_scan(seq: int, ranges: np.ndarray, action: np.ndarray, range_max: float = 10.0) -> Scan:
    """A scan over [-pi, pi) with ``len(ranges)`` beams (the presets' geometry), stamped now."""
    ranges = np.asarray(ranges, np.float32)
    return Scan(
        seq=seq,
        stamp_ns=now_ns(),
        angle_min=-math.pi,
        angle_increment=2 * math.pi / ranges.shape[0],
        range_min=0.0,
        range_max=range_max,
        ranges=ranges,
        action=np.asarray(action, np.float32),
    )


def encode_scan(scan: Scan) -> bytes:
    return pack(
        {
            "seq": int(scan.seq),
            "stamp_ns": int(scan.stamp_ns),
            "sent_ns": int(scan.sent_ns or now_ns()),
            "angle_min": float(scan.angle_min),
            "angle_increment": float(scan.angle_increment),
            "range_min": float(scan.range_min),
            "range_max": float(scan.range_max),
            "ranges": f32_bytes(scan.ranges),
            "action": f32_bytes(scan.action),
            **({"reset_pose": [float(v) for v in scan.reset_pose]} if scan.reset_pose is not None else {}),
        }
    )


def decode_scan(payload: bytes) -> Scan:
    """Schema-level checks only; :func:`check_scan_sensor` checks what it measures."""
    what = "scan"
    m = unpack(payload, MAX_SCAN_BYTES, what)
    seq = get_field(m, "seq", int, what)
    if seq < 0:
        raise ProtocolError("bad_field", f"scan field 'seq' must be >= 0, got {seq}")
    ranges_raw = get_field(m, "ranges", bytes, what)
    action_raw = get_field(m, "action", bytes, what)
    if len(ranges_raw) % 4 or not ranges_raw:
        raise ProtocolError(
            "bad_shape", f"scan field 'ranges' must be non-empty float32 bytes, got {len(ranges_raw)} bytes"
        )
    if len(action_raw) % 4:
        raise ProtocolError(
            "bad_shape", f"scan field 'action' must be float32 bytes (none: empty), got {len(action_raw)} bytes"
        )
    action = np.frombuffer(action_raw, dtype="<f4")
    if not np.all(np.isfinite(action)):
        raise ProtocolError(
            "bad_field", f"scan field 'action' must be finite (it feeds the model), got {action.tolist()}"
        )
    range_min = finite_float(m, "range_min", what)
    range_max = finite_float(m, "range_max", what)
    if not 0 <= range_min < range_max:
        raise ProtocolError("bad_field", f"scan needs 0 <= range_min < range_max, got {range_min}, {range_max}")
    return Scan(
        seq=seq,
        stamp_ns=get_field(m, "stamp_ns", int, what),
        sent_ns=m.get("sent_ns", 0) if isinstance(m.get("sent_ns", 0), int) else 0,
        angle_min=finite_float(m, "angle_min", what),
        angle_increment=finite_float(m, "angle_increment", what),
        range_min=range_min,
        range_max=range_max,
        ranges=np.frombuffer(ranges_raw, dtype="<f4"),
        action=action,
        reset_pose=pose_field(m["reset_pose"], "field 'reset_pose'", what) if m.get("reset_pose") is not None else None,
    )


def scan_layout(scan: Scan) -> BeamLayout:
    """The geometry the scan declares (REP 103 angles, its own range limits)."""
    return BeamLayout(scan.num_beams, scan.angle_min, scan.angle_increment, scan.range_min, scan.range_max)


def check_scan_sensor(scan: Scan, action_dim: int) -> BeamLayout:
    """The scan's layout, once it is a 2D LiDAR the server reads (``sim.scanners.SERVED``: FOV,
    beam count, maximum range) and carries the model's action width; a ProtocolError with the
    reason otherwise. A layout the model was not trained on is then resampled onto its beams.

    NaN and +-inf ranges are data (REP 117) and pass; the tokenizer masks them.
    """
    if scan.action.shape[0] not in (0, action_dim):
        raise ProtocolError(
            "bad_shape",
            f"scan action has {scan.action.shape[0]} values; the model expects {action_dim} (or none: empty)",
        )
    layout = scan_layout(scan)
    if scan.angle_increment == 0:
        raise ProtocolError("geometry", "scan angle_increment is 0")
    problem = SERVED.problem(layout)
    if problem is not None:
        code, reason = problem
        raise ProtocolError("beam_count" if code == "beam_count" else "geometry", f"scan's {reason}")
    return layout
