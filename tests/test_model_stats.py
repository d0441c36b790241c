"""The paired bootstrap over items and seeds, and the verdict rule that cannot overstate."""

import numpy as np
import pytest

from model.compare import paired
from model.stats import CONTRADICTED, HOLDS, INCONCLUSIVE, paired_bootstrap


def test_a_difference_within_the_noise_is_inconclusive_and_a_clear_one_holds():
    rng = np.random.default_rng(0)
    a = rng.uniform(1, 3, 40)  # per-trajectory ATE of A
    same = paired_bootstrap(a, a + rng.normal(0, 0.3, 40))
    assert same.low < 0 < same.high and same.verdict("lower") == INCONCLUSIVE == same.verdict("higher")
    better = paired_bootstrap(a, a - 0.5 + rng.normal(0, 0.3, 40))  # B 0.5 lower on every trajectory, give or take
    assert better.high < 0 and better.diff == pytest.approx(-0.5, abs=0.15)
    assert better.verdict("lower") == HOLDS and better.verdict("higher") == CONTRADICTED


def test_the_pairing_removes_what_the_items_share():
    rng = np.random.default_rng(1)
    hardness = rng.uniform(0, 10, 30)  # some trajectories are much harder than others, for both
    a, b = hardness, hardness - 0.2 + rng.normal(0, 0.05, 30)
    assert paired_bootstrap(a, b).verdict("lower") == HOLDS  # unpaired, the 0.2 would drown in the spread of 10


def test_seeds_are_resampled_so_a_lucky_seed_does_not_make_a_claim():
    rng = np.random.default_rng(2)
    items = rng.uniform(1, 2, 50)
    a = np.stack([items + offset for offset in (0.0, 0.0, 0.0)])
    b = np.stack([items + offset for offset in (-0.6, 0.1, 0.2)])  # one lucky seed out of three
    averaged = paired_bootstrap(a.mean(0), b.mean(0))  # seeds averaged away: looks certain
    resampled = paired_bootstrap(a, b)
    assert averaged.verdict("lower") == HOLDS and resampled.verdict("lower") == INCONCLUSIVE
    assert resampled.seeds == (3, 3) and resampled.items == 50
    assert resampled.high - resampled.low > 5 * (averaged.high - averaged.low)


def test_bad_shapes_and_directions_are_refused():
    with pytest.raises(ValueError, match="same >= 2 items"):
        paired_bootstrap([1.0, 2.0], [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="same >= 2 items"):
        paired_bootstrap([1.0], [2.0])  # one number per side (a paper's table) has no interval
    with pytest.raises(ValueError, match="lower' or 'higher"):
        paired_bootstrap([1.0, 2.0], [1.0, 2.0]).verdict("smaller")


def test_compare_reports_the_interval_and_its_verdict_in_each_metrics_direction():
    a = [[1.0, 2.0, 3.0, 4.0], [1.2, 2.2, 3.2, 4.2]]  # two seeds of A
    farther = paired("closed_loop_metres", a, [[x + 2.0 for x in a[0]]])  # metres: higher is better
    assert farther["seeds"] == [2, 1] and farther["b_better"] == HOLDS and farther["diff_95_bootstrap"][0] > 0
    worse = paired("ate_m", a, [[x + 2.0 for x in a[0]]])  # ATE: lower is better
    assert worse["b_better"] == CONTRADICTED and worse["b_worse_beyond_sem"]
