"""Is a robot's scanner as fast as the model was trained for?

The heads' outputs are per step: odometry predicts the motion between two scans and the policy
reads a window of K of them, so a model trained at 13 Hz that is served a 40 Hz scanner predicts
three times the motion the robot made (docs/journal/model.md: a 40 Hz Hokuyo's
odometry was worse than zero motion). A scan's geometry can be resampled onto the model's beams;
its rate cannot. So the backbone measures each robot's scan period from its sensor stamps and,
once it is known and outside every rate the bundle was trained at (the manifest's
``metrics.data.sensors``), warns the robot once per session with ``untrained_rate`` on
``pact/<robot>/error``: its scans are still served, and it knows what their outputs are worth.
"""

from __future__ import annotations

from server import protocol as p
from server.stages import ScanPeriod

RATE_TOLERANCE = 0.3  # a rate within 30 % of a trained one counts as trained (13 Hz: 9.1-16.9 Hz)
MIN_INTERVALS = 8  # scan intervals measured before a robot's rate is judged


def trained_rates(manifest: dict) -> tuple[float, ...]:
    """The scan rates (Hz) the bundle's backbone learned from; () when its metrics do not say. A
    rate only a frozen finetune's head saw (``backbone`` false) is not one."""
    sensors = manifest.get("metrics", {}).get("data", {}).get("sensors", [])
    learned = [s for s in sensors if s.get("scan_rate_hz") and s.get("backbone", True)]
    return tuple(sorted({float(s["scan_rate_hz"]) for s in learned}))


class RateCheck:
    """Each robot's measured scan rate against the trained ones (no Zenoh, no clock)."""

    def __init__(self, rates: tuple[float, ...]):
        self.rates = rates
        self.periods: dict[str, ScanPeriod] = {}
        self.warned: set[str] = set()

    def observe(self, robot: str, seq: int, stamp_ns: int) -> p.ProtocolError | None:
        """Add one admitted scan; the warning to send, the first time the robot's rate is known
        to be untrained (None otherwise, and always for a bundle that names no rates)."""
        if not self.rates:
            return None
        period = self.periods.setdefault(robot, ScanPeriod())
        before = len(period.intervals)
        period.add(seq, stamp_ns)
        if len(period.intervals) < before:  # the robot restarted counting: judge it afresh
            self.warned.discard(robot)
        if robot in self.warned or len(period.intervals) < MIN_INTERVALS or period.ms is None:
            return None
        rate = 1000.0 / period.ms
        if any(abs(rate - trained) <= RATE_TOLERANCE * trained for trained in self.rates):
            return None
        self.warned.add(robot)
        trained = ", ".join(f"{r:g}" for r in self.rates)
        return p.ProtocolError(
            "untrained_rate",
            f"served, but this robot's scans come at {rate:.1f} Hz and the model was trained at {trained} Hz: "
            "its odometry and policy are out of distribution (resample or retrain at this rate)",
        )

    def forget(self, robot: str) -> None:
        self.periods.pop(robot, None)
        self.warned.discard(robot)
