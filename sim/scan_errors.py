"""A real scanner's range errors, applied to an exact raycast scan (one vectorized pass).

The raycaster (``sim/lidar.py``) returns the true range of every beam; a real 2D LiDAR does not.
A preset's ``RangeErrors`` (``sim/scanners.py``) holds what its datasheet says about that
(docs/sim.md "Scanner error models" gives each preset's numbers and sources) and ``apply_errors``
turns a true scan into a plausible reading of it, in this order:

1. mixed pixels: where two neighbouring beams' true ranges differ by more than ``edge_m`` (a
   depth edge), with probability ``mixed_prob`` one of the two, picked at random, reads a range
   uniformly between them, as a spot straddling a foreground and a background edge does;
2. Gaussian range noise with a range-dependent std (``sigma_m`` bands plus ``sigma_rel`` times
   the range);
3. REP 117 limits: a reading beyond ``range_max`` is ``+inf`` (no return: a SICK's max-range
   code, a Hokuyo's error code 1, an RPLIDAR's 0 all mean that), one below ``range_min`` ``-inf``;
4. dropouts: a return is lost (``+inf``) with probability ``dropout``.

Needs only numpy. The presets (sim/scanners.py) do not import it: the server, which imports them,
never applies errors.
"""

from __future__ import annotations

import numpy as np

from sim.scanners import RangeErrors
from sim.sensor import TWO_PI, BeamLayout


def depth_edges(ranges: np.ndarray, layout: BeamLayout, edge_m: float) -> np.ndarray:
    """Indices i of neighbouring beam pairs (i, i + 1) whose finite ranges differ by more than
    ``edge_m``; on a full circle the last beam's neighbour is the first (pair (n - 1, 0))."""
    finite = np.where(np.isfinite(ranges), ranges, np.nan)  # a NaN jump is no edge, and warns of nothing
    if layout.span >= TWO_PI - 1e-6:
        finite = np.append(finite, finite[0])
    return np.flatnonzero(np.abs(np.diff(finite)) > edge_m)


def apply_errors(ranges: np.ndarray, errors: RangeErrors, layout: BeamLayout, rng: np.random.Generator) -> np.ndarray:
    """A reading of the true scan ``ranges`` (float32, ``layout``'s beams) by a scanner with
    ``errors``: a new float32 array. Draws from ``rng`` only for the errors it has, so a perfect
    scanner's scan leaves the stream (and every later draw, such as the next goal) untouched."""
    out = ranges.astype(np.float64)
    if errors.mixed_prob > 0:
        edges = depth_edges(out, layout, errors.edge_m)
        fire, side, frac = rng.random((3, edges.size))  # one draw: does it mix, which beam, how far
        fire = fire < errors.mixed_prob
        edges, side, frac = edges[fire], side[fire] < 0.5, frac[fire]
        if edges.size:
            first, second = out[edges], out[(edges + 1) % layout.num_beams]
            beam = np.where(side, edges, (edges + 1) % layout.num_beams)
            out[beam] = np.minimum(first, second) + frac * np.abs(second - first)
    hit = np.isfinite(out)
    if errors.sigma_m or errors.sigma_rel > 0:
        out[hit] += errors.sigma(out[hit]) * rng.standard_normal(int(hit.sum()))
    out[hit & (out > layout.range_max)] = np.inf
    out[hit & (out < layout.range_min)] = -np.inf
    if errors.dropout > 0:
        out[np.isfinite(out) & (rng.random(out.size) < errors.dropout)] = np.inf
    return out.astype(np.float32)
