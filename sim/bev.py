"""Bird's-eye-view LiDAR image, computed on demand from ranges (never stored in datasets).

Same convention as the local map (``sim/localmap.py``): pixel (r, c) of a ``size`` x ``size``
image covering ``extent_m`` metres has its centre at robot-frame x = (r + 0.5) * px - extent/2,
y = (c + 0.5) * px - extent/2, rows along +x forward, columns along +y left. A pixel is 1.0
where at least one return lands in it, else 0.0.
"""

from __future__ import annotations

import numpy as np


def ranges_to_bev(ranges: np.ndarray, sensor: dict, size: int = 200, extent_m: float = 15.0) -> np.ndarray:
    """float32 [size, size] hit image of one scan (non-finite and out-of-range beams are skipped)."""
    ranges = np.asarray(ranges, dtype=np.float64)
    if ranges.shape != (sensor["num_beams"],):
        raise ValueError(f"ranges must have shape ({sensor['num_beams']},), got {ranges.shape}")
    angles = sensor["angle_min"] + sensor["angle_increment"] * np.arange(ranges.shape[0])
    ok = np.isfinite(ranges) & (ranges >= sensor["range_min"]) & (ranges <= sensor["range_max"])
    px = extent_m / size
    r = np.floor((ranges[ok] * np.cos(angles[ok]) + extent_m / 2) / px).astype(np.int64)
    c = np.floor((ranges[ok] * np.sin(angles[ok]) + extent_m / 2) / px).astype(np.int64)
    inside = (r >= 0) & (r < size) & (c >= 0) & (c < size)
    bev = np.zeros((size, size), dtype=np.float32)
    bev[r[inside], c[inside]] = 1.0
    return bev
