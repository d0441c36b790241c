"""The 2D LiDAR's beam layout (the one owner of these facts) and resampling any scan onto it.

Beam i points at ``angle_min + i * angle_increment`` in the robot frame, counter-clockwise,
0 = +x forward (ROS LaserScan, REP 103). Ranges follow REP 117: ``+inf`` no return within
``range_max``, ``-inf`` closer than ``range_min``, ``NaN`` an invalid reading.

This module needs only numpy, so a robot's computer (the ROS bridge, ``pact data import``)
can use it without the simulator's compiled raycaster (``sim/lidar.py``).
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass

import numpy as np

NUM_BEAMS = 720
ANGLE_MIN = -math.pi
ANGLE_INCREMENT = 2 * math.pi / NUM_BEAMS
RANGE_MIN = 0.0
RANGE_MAX = 10.0
SCAN_RATE_HZ = 13.0

TWO_PI = 2 * math.pi

# What one return says of a cell, as log-odds (the inverse sensor model): a real log's labels add
# them up over its scans (clients.logs.scanmap), a served map over the robot's earlier scans
# (model.scan_memory).
LOG_ODDS_HIT = 0.85  # log(0.7 / 0.3), OctoMap's hit probability
LOG_ODDS_FREE = -0.4  # log(0.4 / 0.6), OctoMap's miss probability


def sensor_config() -> dict:
    """The LaserScan geometry as a plain dict; datasets store a copy and the model reads it."""
    return asdict(BeamLayout.default())


def beam_angles(sensor: dict | None = None) -> np.ndarray:
    """Robot-frame angle of every beam (float64[num_beams])."""
    return BeamLayout.from_config(sensor or sensor_config()).angles()


@dataclass(frozen=True)
class BeamLayout:
    """A scan's geometry: how many beams, where they point, what range they measure."""

    num_beams: int
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float

    @classmethod
    def default(cls) -> BeamLayout:
        """The simulated MuSHR LiDAR: 720 beams at 0.5 degrees over the full circle, 10 m."""
        return cls(NUM_BEAMS, ANGLE_MIN, ANGLE_INCREMENT, RANGE_MIN, RANGE_MAX)

    @classmethod
    def from_config(cls, config: dict) -> BeamLayout:
        """From a dataset's or a bundle manifest's ``scan`` map (extra keys are ignored)."""
        return cls(
            int(config["num_beams"]),
            float(config["angle_min"]),
            float(config["angle_increment"]),
            float(config["range_min"]),
            float(config["range_max"]),
        )

    def angles(self) -> np.ndarray:
        return self.angle_min + self.angle_increment * np.arange(self.num_beams, dtype=np.float64)

    @property
    def span(self) -> float:
        """The angle the beams cover (radians), each beam owning one increment."""
        return self.num_beams * abs(self.angle_increment)

    def same_beams(self, other: BeamLayout) -> bool:
        """True when both point the same beams the same way (ranges may differ)."""
        return (
            self.num_beams == other.num_beams
            and abs(self.angle_min - other.angle_min) <= 1e-6
            and abs(self.angle_increment - other.angle_increment) <= 1e-9
        )


@functools.lru_cache(maxsize=16)
def nearest_beams(sensor: BeamLayout, target: BeamLayout) -> np.ndarray:
    """For every target beam, the index of the sensor beam pointing nearest to it, or -1 when
    the sensor has no beam within half an increment of it (the angle the sensor does not see).

    Nearest-beam, not interpolation: a range interpolated across an edge (a wall 2 m away beside
    a doorway 8 m deep) is a return from where nothing is. Angles wrap, so a sensor whose
    ``angle_min`` is 0 covers the same circle as one starting at -pi; a negative
    ``angle_increment`` (a clockwise scanner) works the same way. A robot's sensor keeps its
    layout, so the map is computed once per layout pair (cached, read-only).
    """
    if sensor.num_beams < 1 or sensor.angle_increment == 0 or not math.isfinite(sensor.angle_increment):
        raise ValueError(f"a scan needs beams and a non-zero angle_increment, got {sensor}")
    step = abs(sensor.angle_increment)
    first = (
        sensor.angle_min
        if sensor.angle_increment > 0
        else sensor.angle_min + sensor.angle_increment * (sensor.num_beams - 1)
    )
    # Offset of each target beam past the sensor's first beam (counter-clockwise), in [0, 2 pi).
    offset = np.mod(target.angles() - first, TWO_PI)
    k = np.rint(offset / step).astype(np.int64)
    if sensor.span >= TWO_PI - 1e-6:  # a full circle: the beam after the last is the first
        k %= sensor.num_beams
    else:
        k[k >= sensor.num_beams] = -1
        k[TWO_PI - offset <= step / 2 + 1e-9] = 0  # up to half an increment before the first beam
    if sensor.angle_increment < 0:
        k = np.where(k >= 0, sensor.num_beams - 1 - k, -1)
    k.flags.writeable = False
    return k


def resample_ranges(ranges: np.ndarray, sensor: BeamLayout, target: BeamLayout) -> np.ndarray:
    """A scan (or scans [..., beams]) of any geometry as ``target``'s float32 ranges: the one
    resampling the ROS bridge, the backbone and the training data share.

    Each target beam takes the nearest sensor beam's range; target beams the sensor does not
    cover are NaN (REP 117: no valid reading), never an invented range. Finite readings outside
    the sensor's own [range_min, range_max] are NaN too (LaserScan says to discard them); the
    infinities keep their REP 117 meaning. A scan already in ``target``'s layout comes back
    bit-exact.
    """
    values = np.asarray(ranges, dtype=np.float32)
    if values.ndim < 1 or values.shape[-1] != sensor.num_beams:
        raise ValueError(f"{values.shape[0] if values.ndim == 1 else values.shape} ranges for {sensor.num_beams} beams")
    with np.errstate(invalid="ignore"):
        out_of_range = np.isfinite(values) & ((values < sensor.range_min) | (values > sensor.range_max))
    if out_of_range.any():
        values = np.where(out_of_range, np.float32(np.nan), values)
    if sensor.same_beams(target):
        return values.copy() if values is ranges else values
    index = nearest_beams(sensor, target)
    return np.where(index >= 0, values[..., np.maximum(index, 0)], np.float32(np.nan)).astype(np.float32)
