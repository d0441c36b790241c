"""Head outputs: ``pact/<robot>/action``, ``.../pose`` and ``.../map``."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from server.protocol.codec import (
    MAX_PREDICT_BYTES,
    ProtocolError,
    f32_array,
    f32_bytes,
    get_field,
    pack,
    stamps_field,
    unpack,
)


@dataclass
class HeadOutput:
    """What every head output carries: which scan it answers and the stage stamps so far, and
    what computed it: the head ``replica``, the ``backbone`` instance and the ``trunk`` of the
    embedding it read (instance ids name their model version, server/protocol/models.py)."""

    robot: str
    seq: int
    stamp_ns: int
    replica: str
    stamps: dict[str, int]
    trunk: str = field(default="", kw_only=True)
    backbone: str = field(default="", kw_only=True)


@dataclass
class ActionOut(HeadOutput):
    action: np.ndarray  # [action_dim] float32 (continuous: steering rad; discrete: logits)
    index: int | None = None  # discrete bundles: the chosen action (argmax of the logits)


@dataclass
class PoseOut(HeadOutput):
    """Integrated pose of the robot (x, y, theta in the odometry frame) and the last step's delta."""

    x: float
    y: float
    theta: float
    delta: tuple[float, float, float]
    steps: int  # how many deltas this message integrated (0 after a window restart)


@dataclass
class MapOut(HeadOutput):
    """Local occupancy, row-major like the mapping head's output; values 0..100 (percent, like
    nav_msgs/OccupancyGrid). ``observed`` (from a head that remembers the robot's scans) marks the
    cells one of them observed: the others are the head's guess, which a robot may call unknown."""

    occupancy: np.ndarray  # [size, size] uint8
    extent_m: float
    observed: np.ndarray | None = None  # [size, size] bool


def _head_fields(o: HeadOutput) -> dict[str, Any]:
    scan = {"robot": o.robot, "seq": int(o.seq), "stamp_ns": int(o.stamp_ns), "stamps": o.stamps}
    return {**scan, "replica": o.replica, "trunk": o.trunk, "backbone": o.backbone}


def _decode_head_fields(m: dict[str, Any], what: str) -> dict[str, Any]:
    return {
        "robot": get_field(m, "robot", str, what),
        "seq": get_field(m, "seq", int, what),
        "stamp_ns": get_field(m, "stamp_ns", int, what),
        "replica": get_field(m, "replica", str, what),
        "stamps": stamps_field(m, what),
        "trunk": str(m.get("trunk", "")),
        "backbone": str(m.get("backbone", "")),
    }


def check_finite(o: HeadOutput) -> HeadOutput:
    """``o``, or ProtocolError ``non_finite`` if a number in it is NaN or infinite: decoders and
    the heads refuse such an output, so no motor, odometry or map consumer ever gets one."""
    if isinstance(o, ActionOut):
        values = {"action": o.action}
    elif isinstance(o, PoseOut):
        values = {"x": o.x, "y": o.y, "theta": o.theta, "delta": o.delta}
    else:
        values = {"extent_m": o.extent_m}
    for name, value in values.items():
        if not np.isfinite(np.asarray(value, dtype=np.float64)).all():
            raise ProtocolError("non_finite", f"{type(o).__name__} field {name!r} is not finite: {value}")
    return o


def encode_action(o: ActionOut) -> bytes:
    index = {} if o.index is None else {"index": int(o.index)}
    return pack({**_head_fields(o), "dim": int(o.action.shape[0]), "action": f32_bytes(o.action), **index})


def decode_action(payload: bytes) -> ActionOut:
    m = unpack(payload, MAX_PREDICT_BYTES, "action")
    dim = get_field(m, "dim", int, "action")
    index = get_field(m, "index", int, "action") if m.get("index") is not None else None
    action = f32_array(m, "action", (dim,), "action")
    return check_finite(ActionOut(**_decode_head_fields(m, "action"), action=action, index=index))


def encode_pose(o: PoseOut) -> bytes:
    return pack(
        {
            **_head_fields(o),
            "x": float(o.x),
            "y": float(o.y),
            "theta": float(o.theta),
            "delta": [float(d) for d in o.delta],
            "steps": int(o.steps),
        }
    )


def decode_pose(payload: bytes) -> PoseOut:
    what = "pose"
    m = unpack(payload, MAX_PREDICT_BYTES, what)
    return check_finite(
        PoseOut(
            **_decode_head_fields(m, what),
            x=float(get_field(m, "x", (int, float), what)),
            y=float(get_field(m, "y", (int, float), what)),
            theta=float(get_field(m, "theta", (int, float), what)),
            delta=tuple(float(d) for d in get_field(m, "delta", list, what)),
            steps=get_field(m, "steps", int, what),
        )
    )


def encode_map(o: MapOut) -> bytes:
    occupancy = np.ascontiguousarray(o.occupancy, dtype=np.uint8)
    return pack(
        {
            **_head_fields(o),
            "size": int(occupancy.shape[0]),
            "extent_m": float(o.extent_m),
            "occupancy": occupancy.tobytes(),
            **({} if o.observed is None else {"observed": np.packbits(o.observed.astype(bool)).tobytes()}),
        }
    )


def decode_map(payload: bytes) -> MapOut:
    what = "map"
    m = unpack(payload, MAX_PREDICT_BYTES, what)
    size = get_field(m, "size", int, what)
    raw = get_field(m, "occupancy", bytes, what)
    if len(raw) != size * size:
        raise ProtocolError("bad_shape", f"map occupancy has {len(raw)} bytes; size {size} needs {size * size}")
    observed = None
    if "observed" in m:
        bits = get_field(m, "observed", bytes, what)
        if len(bits) != (size * size + 7) // 8:
            raise ProtocolError(
                "bad_shape", f"map observed has {len(bits)} bytes; size {size} needs {(size * size + 7) // 8}"
            )
        observed = np.unpackbits(np.frombuffer(bits, np.uint8), count=size * size).astype(bool).reshape(size, size)
    return check_finite(
        MapOut(
            **_decode_head_fields(m, what),
            occupancy=np.frombuffer(raw, dtype=np.uint8).reshape(size, size),
            extent_m=float(get_field(m, "extent_m", (int, float), what)),
            observed=observed,
        )
    )


DECODERS = {"policy": decode_action, "odometry": decode_pose, "mapping": decode_map}
