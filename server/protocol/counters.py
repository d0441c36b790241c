"""Counters: every backbone and head process -> the monitor on ``pact/monitor/counters/<process>``.

A process's running totals (messages rejected by error code, work dropped by reason, ...) and
what it serves (version, bundle), sent every second so the monitor can export them to
Prometheus; the metric names are :mod:`server.metrics`'. Totals, not increments: a lost message
costs nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from server.protocol.codec import MAX_CONTROL_BYTES, ProtocolError, get_field, pack, unpack


@dataclass
class ProcessCounters:
    """``counters``: metric name -> {label value ("" for none) -> total}."""

    role: str  # backbone, head
    process: str  # its liveliness instance id
    version: str
    bundle: str  # the served bundle's manifest sha256
    counters: dict[str, dict[str, int]] = field(default_factory=dict)


def encode_counters(c: ProcessCounters) -> bytes:
    return pack(
        {"role": c.role, "process": c.process, "version": c.version, "bundle": c.bundle, "counters": c.counters}
    )


def decode_counters(payload: bytes) -> ProcessCounters:
    what = "counters"
    m = unpack(payload, MAX_CONTROL_BYTES, what)
    counters = get_field(m, "counters", dict, what)
    for name, values in counters.items():
        if not isinstance(values, dict) or not all(
            isinstance(k, str) and isinstance(v, int) and v >= 0 for k, v in values.items()
        ):
            raise ProtocolError("bad_field", f"{what}: {name!r} must map label values to totals >= 0")
    names = (get_field(m, key, str, what) for key in ("role", "process", "version", "bundle"))
    return ProcessCounters(*names, counters=counters)
