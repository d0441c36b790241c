"""Latency statistics shared by the robot clients, the demo and the load test."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

PERCENTILES = (50, 95, 99)


def summarize_ms(values_ms: Iterable[float]) -> dict[str, float | int | None]:
    """p50/p95/p99/max/mean (ms) and the count; all None (count 0) for an empty series.

    Percentiles use numpy's default linear interpolation, so p99 of fewer than 100 samples sits
    between the two largest: quote ``n`` beside a p99.
    """
    a = np.asarray(list(values_ms), dtype=np.float64)
    if a.size == 0:
        return {"p50": None, "p95": None, "p99": None, "max": None, "mean": None, "n": 0}
    p50, p95, p99 = np.percentile(a, PERCENTILES)
    return {
        "p50": round(float(p50), 3),
        "p95": round(float(p95), 3),
        "p99": round(float(p99), 3),
        "max": round(float(a.max()), 3),
        "mean": round(float(a.mean()), 3),
        "n": int(a.size),
    }
