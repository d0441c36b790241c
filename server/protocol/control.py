"""Control: anyone -> backbone and heads on ``pact/<robot>/control``."""

from __future__ import annotations

from dataclasses import dataclass

from server.protocol.codec import MAX_CONTROL_BYTES, ProtocolError, get_field, pack, pose_field, unpack

CONTROL_OPS = ("reset",)


@dataclass
class Control:
    """``reset``: the backbone drops the robot's window (the next scan starts step 0) and the
    odometry head sets the robot's pose to ``pose`` (default 0, 0, 0).

    This is for tools that reset a robot from outside. A robot that publishes scans resets with
    :attr:`Scan.reset_pose` instead, which cannot overtake (or be overtaken by) its scans."""

    op: str
    pose: tuple[float, float, float] = (0.0, 0.0, 0.0)


def encode_control(control: Control) -> bytes:
    return pack({"op": control.op, "pose": [float(p) for p in control.pose]})


def decode_control(payload: bytes) -> Control:
    what = "control"
    m = unpack(payload, MAX_CONTROL_BYTES, what)
    op = get_field(m, "op", str, what)
    if op not in CONTROL_OPS:
        raise ProtocolError("bad_field", f"control op {op!r} is not one of {', '.join(CONTROL_OPS)}")
    return Control(op=op, pose=pose_field(m.get("pose", [0.0, 0.0, 0.0]), "pose", what))
