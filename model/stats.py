"""How sure "B beats A" is: a paired bootstrap over held-out items and seeds, and the verdict
rule that reads its interval.

A claim compares two settings evaluated on the same held-out items (trajectories, or closed-loop
deployments from the same starts), each setting trained with one or more seeds. The bootstrap
resamples the items once for both sides (the pairing: a hard corridor is hard for both) and each
side's seeds on their own (a lucky seed is the setting's luck, not the item's), so the interval
carries both sources of noise. One seed per side leaves the seed noise out; the interval is then
narrower than the truth, which is why the claims in the docs use three or more.

The rule cannot overstate: a claim *holds* only when the 95 % interval of the difference
excludes zero in the claimed direction, is *contradicted* only when it excludes zero the other
way, and is otherwise *inconclusive*. A single number per side (the paper's tables) has no
interval, so it is inconclusive by this rule whatever the two numbers are.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

HOLDS, CONTRADICTED, INCONCLUSIVE = "holds", "contradicted", "inconclusive"
RESAMPLES = 10_000
LEVEL = 0.95


@dataclass(frozen=True)
class Interval:
    """The mean difference b - a over items and seeds, and its bootstrap interval."""

    diff: float
    low: float
    high: float
    seeds: tuple[int, int]  # seeds on each side
    items: int

    def verdict(self, b_better_when: str) -> str:
        """The rule for the claim "b beats a", where beating means a ``lower`` or ``higher`` value."""
        if b_better_when not in ("lower", "higher"):
            raise ValueError(f"b_better_when must be 'lower' or 'higher', got {b_better_when!r}")
        better, worse = (self.high < 0, self.low > 0) if b_better_when == "lower" else (self.low > 0, self.high < 0)
        return HOLDS if better else CONTRADICTED if worse else INCONCLUSIVE


def paired_bootstrap(a, b, resamples: int = RESAMPLES, level: float = LEVEL, seed: int = 0) -> Interval:
    """``a`` [seeds_a, items] and ``b`` [seeds_b, items] (a 1-D list: one seed): the interval of
    mean(b) - mean(a), the items resampled jointly for both sides, the seeds per side."""
    a, b = np.atleast_2d(np.asarray(a, np.float64)), np.atleast_2d(np.asarray(b, np.float64))
    if a.shape[1] != b.shape[1] or a.shape[1] < 2:
        raise ValueError(f"both sides need the same >= 2 items, got {a.shape[1]} and {b.shape[1]}")
    rng = np.random.default_rng(seed)
    n = a.shape[1]
    items = rng.integers(0, n, (resamples, n))

    def resampled_means(x: np.ndarray) -> np.ndarray:
        seeds = rng.integers(0, len(x), (resamples, len(x)))
        per_item = x[seeds].mean(axis=1)  # [resamples, items]: this resample's seeds, averaged
        return np.take_along_axis(per_item, items, axis=1).mean(axis=1)

    diffs = resampled_means(b) - resampled_means(a)
    tail = (1 - level) / 2 * 100
    low, high = np.percentile(diffs, [tail, 100 - tail])
    return Interval(float(b.mean() - a.mean()), float(low), float(high), (len(a), len(b)), n)
