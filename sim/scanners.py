"""Real 2D LiDARs as presets, and the envelope of scanners the model serves (the one owner of both).

A preset is a scanner's geometry, range, rate and range errors as its datasheet gives them
(docs/sim.md names the sources and says which numbers are assumptions); the recorder raycasts a
preset's beams and applies its errors (``pact sim record --sensor``), the load test drives robots
of a preset (``loadtests/latency.py --sensor``) and the monitor's budget follows each robot's own
scan period. The envelope is what any served scan must
fall inside: beyond it a scan is not a 2D LiDAR the model can read, and the backbone refuses it
with the reason instead of feeding the model garbage. Inside it, a scan of a layout the model was
not trained on is resampled onto the model's beams (``sim.sensor.resample_ranges``).

Needs only numpy (and sim.sensor), so the ROS bridge and the server can import it.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from sim.sensor import NUM_BEAMS, RANGE_MAX, SCAN_RATE_HZ, BeamLayout


@dataclass(frozen=True)
class Envelope:
    """The scanners PACT serves: any FOV, beam count, maximum range and rate inside these."""

    min_fov_deg: float = 180.0
    max_fov_deg: float = 360.0
    min_beams: int = 180
    max_beams: int = 2000
    min_range_max_m: float = 4.0
    max_range_max_m: float = 80.0
    min_rate_hz: float = 4.0
    max_rate_hz: float = 40.0

    def problem(self, layout: BeamLayout, rate_hz: float | None = None) -> tuple[str, str] | None:
        """Why ``layout`` (at ``rate_hz``, when known) is outside the envelope, as (what, reason):
        what is ``beam_count``, ``geometry`` (FOV), ``range`` or ``rate``; None when inside."""
        if not self.min_beams <= layout.num_beams <= self.max_beams:
            return "beam_count", f"{layout.num_beams} beams is outside [{self.min_beams}, {self.max_beams}]"
        fov = math.degrees(layout.span)
        # A layout's span counts one increment per beam, so a 180-degree scanner with 181 beams
        # (both ends included) spans 181 degrees; half an increment of slack on either side.
        slack = math.degrees(abs(layout.angle_increment))
        if not self.min_fov_deg - slack <= fov <= self.max_fov_deg + slack:
            return "geometry", f"field of view {fov:.1f} deg is outside [{self.min_fov_deg:g}, {self.max_fov_deg:g}]"
        if not self.min_range_max_m <= layout.range_max <= self.max_range_max_m:
            limits = f"[{self.min_range_max_m:g}, {self.max_range_max_m:g}] m"
            return "range", f"range_max {layout.range_max:g} m is outside {limits}"
        if rate_hz is not None and not self.min_rate_hz <= rate_hz <= self.max_rate_hz:
            return "rate", f"scan rate {rate_hz:.1f} Hz is outside [{self.min_rate_hz:g}, {self.max_rate_hz:g}] Hz"
        return None


SERVED = Envelope()


@dataclass(frozen=True)
class RangeErrors:
    """How a scanner's readings depart from the true ranges (applied by ``sim.scan_errors.apply_errors``);
    the default is a perfect scanner."""

    # 1-sigma range noise in bands: (up to this range in m, sigma in m), nearest band first; a
    # range beyond the last band takes the last sigma.
    sigma_m: tuple[tuple[float, float], ...] = ()
    sigma_rel: float = 0.0  # more 1-sigma noise, as a fraction of the range (triangulation scanners)
    dropout: float = 0.0  # probability that a beam with a return reads +inf instead
    mixed_prob: float = 0.0  # probability that a depth edge gives a mixed pixel
    edge_m: float = 0.3  # range jump between neighbouring beams that counts as a depth edge

    def __post_init__(self) -> None:
        bounds = [b for b, _ in self.sigma_m]
        if bounds != sorted(bounds) or any(s < 0 for _, s in self.sigma_m) or self.sigma_rel < 0:
            raise ValueError(f"sigma bands must be nearest first with sigmas >= 0, got {self.sigma_m}")
        if not (0 <= self.dropout <= 1 and 0 <= self.mixed_prob <= 1 and self.edge_m > 0):
            raise ValueError(f"need 0 <= dropout, mixed_prob <= 1 and edge_m > 0, got {self}")

    @functools.cached_property
    def _bands(self) -> tuple[np.ndarray, np.ndarray]:
        """``sigma_m`` as arrays (band upper bounds, sigmas), built once per error model."""
        return np.array([b for b, _ in self.sigma_m]), np.array([s for _, s in self.sigma_m])

    def sigma(self, ranges: np.ndarray) -> np.ndarray:
        """The 1-sigma noise (m) of a reading at each of ``ranges`` (finite, m)."""
        sigma = self.sigma_rel * ranges
        if self.sigma_m:
            bounds, sigmas = self._bands
            sigma = sigma + sigmas[np.minimum(np.searchsorted(bounds, ranges), len(bounds) - 1)]
        return sigma


@dataclass(frozen=True)
class Scanner:
    """One scanner model: what its LaserScan looks like, how often it comes and how it errs."""

    name: str
    description: str
    fov_deg: float
    num_beams: int
    range_min: float
    range_max: float
    rate_hz: float
    errors: RangeErrors = RangeErrors()  # the default: exact ranges (the simulated LiDAR)

    def layout(self) -> BeamLayout:
        """REP 103 geometry, centred on the robot's +x: beam i at angle_min + i * increment. A
        full circle has num_beams increments; a partial FOV has both ends as beams."""
        full = self.fov_deg >= 360.0
        fov = math.radians(self.fov_deg)
        increment = fov / (self.num_beams if full else self.num_beams - 1)
        angle_min = -math.pi if full else -fov / 2
        return BeamLayout(self.num_beams, angle_min, increment, self.range_min, self.range_max)

    @property
    def period_ms(self) -> float:
        return 1000.0 / self.rate_hz


# Range errors (docs/sim.md "Scanner error models"): SICK's knowledge base "Measurement Errors
# LMSxxx" (LMS5xx SR statistical error 6 / 8 / 14 mm at 1-10 / 10-20 / 20-30 m), Hokuyo's UTM-30LX
# specification (accuracy +-30 mm to 10 m, +-50 mm to 30 m, taken as 1 sigma), Slamtec's A1M8
# datasheet (resolution < 1 % of the distance, taken as 1 sigma); dropout and mixed-pixel rates
# are assumptions (no datasheet gives them).
SICK = RangeErrors(sigma_m=((10.0, 0.006), (20.0, 0.008), (30.0, 0.014)), dropout=0.001, mixed_prob=0.3)
HOKUYO = RangeErrors(sigma_m=((10.0, 0.03), (30.0, 0.05)), dropout=0.005, mixed_prob=0.5)
RPLIDAR = RangeErrors(sigma_rel=0.01, dropout=0.02, mixed_prob=0.5)

SCANNERS: dict[str, Scanner] = {
    s.name: s
    for s in (
        Scanner("sim", "the simulated MuSHR LiDAR", 360.0, NUM_BEAMS, 0.0, RANGE_MAX, SCAN_RATE_HZ),
        Scanner("sick-lms5xx", "SICK LMS5xx-class, 180 deg at 0.5 deg, 25 Hz", 180.0, 361, 0.05, 80.0, 25.0, SICK),
        Scanner("hokuyo-utm30lx", "Hokuyo UTM-30LX, 270 deg at 0.25 deg, 40 Hz", 270.0, 1081, 0.1, 30.0, 40.0, HOKUYO),
        Scanner("rplidar-a1", "Slamtec RPLIDAR A1, 360 deg at 1 deg, 5.5 Hz", 360.0, 360, 0.15, 12.0, 5.5, RPLIDAR),
    )
}


def scanner(name: str) -> Scanner:
    """The preset called ``name``; a ValueError naming the presets otherwise."""
    if name not in SCANNERS:
        raise ValueError(f"unknown sensor preset {name!r}; presets: {', '.join(SCANNERS)}")
    return SCANNERS[name]
