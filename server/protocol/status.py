"""Monitor status on ``pact/monitor/status`` and alerts on ``pact/monitor/alert``: plain msgpack maps."""

from __future__ import annotations

from typing import Any

from server.protocol.codec import MAX_PREDICT_BYTES, pack, unpack

# status = {"v", "sent_ns", "budget_ms", "window_s", "robots": {robot: {"rate_hz", "scans",
#           "steps", "drops", "misses", "errors", "stages": {stage: {"p50", "p95", "p99", "n"}}}},
#           "batch": {"mean", "max", "n"}, "alerts": [alert...]}
# alert  = {"v", "robot", "kind": "p99_over_budget"|"rate_low", "value", "limit", "message", "sent_ns"}


def encode_status(status: dict[str, Any]) -> bytes:
    return pack(status)


def decode_status(payload: bytes) -> dict[str, Any]:
    return unpack(payload, MAX_PREDICT_BYTES, "monitor status")
