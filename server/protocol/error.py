"""Error: ``pact/<robot>/error``, a rejected message sent back with its reason."""

from __future__ import annotations

from dataclasses import dataclass

from server.protocol.codec import MAX_CONTROL_BYTES, get_field, pack, unpack
from server.protocol.keys import now_ns

# A reason is for a person and may quote the input (a field's value): cut here, so every error
# fits the error message's own limit and its robot can always read why.
MAX_REASON_CHARS = 512


@dataclass
class ErrorMsg:
    robot: str
    code: str
    reason: str
    source: str  # which process rejected it: backbone, head/policy, ...
    seq: int | None = None
    stamp_ns: int = 0


def encode_error(e: ErrorMsg) -> bytes:
    return pack(
        {
            "robot": e.robot,
            "code": e.code,
            "reason": e.reason if len(e.reason) <= MAX_REASON_CHARS else e.reason[: MAX_REASON_CHARS - 1] + "…",
            "source": e.source,
            "seq": e.seq,
            "stamp_ns": int(e.stamp_ns or now_ns()),
        }
    )


def decode_error(payload: bytes) -> ErrorMsg:
    what = "error"
    m = unpack(payload, MAX_CONTROL_BYTES, what)
    seq = m.get("seq")
    return ErrorMsg(
        robot=get_field(m, "robot", str, what),
        code=get_field(m, "code", str, what),
        reason=get_field(m, "reason", str, what),
        source=get_field(m, "source", str, what),
        seq=seq if isinstance(seq, int) else None,
        stamp_ns=get_field(m, "stamp_ns", int, what),
    )
