"""Each preset's range errors on real raycast scans: noise statistics on a flat wall, the dropout
rate, mixed pixels only at depth edges, REP 117 limits, a perfect scanner untouched, the cost."""

import dataclasses
import math
import timeit

import numpy as np
import pytest
from sim_fixtures import box_room

from sim.fields import clearance_field
from sim.lidar import scan_at
from sim.maps import OCCUPIED
from sim.scan_errors import RangeErrors, apply_errors, depth_edges
from sim.scanners import SCANNERS
from sim.simulator import Simulator

REAL = [s for s in SCANNERS.values() if s.name != "sim"]
SCANS = 200  # readings of one true scan per check


def raycast(occ, pose, layout):
    """The true scan of ``layout`` from ``pose`` on ``occ``."""
    clearance = clearance_field(occ.blocked, occ.resolution)
    return scan_at(occ.blocked, clearance, occ.origin, occ.resolution, pose, layout.angles(), layout.range_max)


def readings(true, preset, seed=0, errors=None):
    """``SCANS`` readings of the true scan by ``preset`` (its own errors unless ``errors``)."""
    rng = np.random.default_rng(seed)
    layout = preset.layout()
    return np.stack([apply_errors(true, errors or preset.errors, layout, rng) for _ in range(SCANS)])


@pytest.mark.parametrize(
    ("preset", "distance"),
    [(s, d) for s in REAL for d in (3.0, 9.0, 15.0, 25.0) if d < 0.9 * s.range_max],  # every sigma band
    ids=lambda v: getattr(v, "name", f"{v}m"),
)
def test_noise_on_a_flat_wall_has_zero_mean_and_the_stated_sigma(preset, distance):
    occ = box_room(60.0, 20.0)
    pose = (60.0 - 0.05 - distance, 10.01, 0.0)  # facing the east wall's inner face
    layout = preset.layout()
    ahead = np.abs(layout.angles()) < math.radians(5)  # beams that all hit that wall
    true = raycast(occ, pose, layout)
    assert np.allclose(true[ahead], distance / np.cos(layout.angles()[ahead]), atol=1e-3)
    got = readings(true, preset)[:, ahead]
    sigma = preset.errors.sigma(true[ahead].astype(np.float64))
    z = ((got - true[ahead]) / sigma)[np.isfinite(got)]  # dropouts read +inf and are left out
    assert abs(z.mean()) < 4 / math.sqrt(z.size)  # mean 0 (a 4-sigma bound on the sample mean)
    assert 0.8 < z.std() < 1.2  # the stated sigma, within 20 %
    edges = depth_edges(true, layout, preset.errors.edge_m)  # the side walls, seen at a grazing angle
    assert not (ahead[edges] | ahead[(edges + 1) % layout.num_beams]).any()  # a wall seen face-on has none


@pytest.mark.parametrize("preset", REAL, ids=lambda s: s.name)
def test_dropouts_come_at_the_stated_rate(preset):
    occ = box_room(8.0, 6.0)  # every beam has a return within any preset's range
    true = raycast(occ, (4.01, 3.01, 0.3), preset.layout())
    assert np.isfinite(true).all()
    got = readings(true, preset)
    lost, n, p = int(np.isposinf(got).sum()), got.size, preset.errors.dropout
    assert abs(lost - n * p) <= 4 * math.sqrt(n * p * (1 - p))  # a 4-sigma binomial interval
    assert not np.isneginf(got).any()


def room_with_block(width_m, height_m, rows, cols):
    """A box room with an occupied block of cells (rows are y, columns x; 0.05 m cells)."""
    occ = box_room(width_m, height_m)
    grid = occ.grid.copy()
    grid[rows, cols] = OCCUPIED
    return dataclasses.replace(occ, grid=grid)


@pytest.mark.parametrize("preset", REAL, ids=lambda s: s.name)
def test_mixed_pixels_only_at_depth_edges_between_the_two_ranges(preset):
    occ = room_with_block(12.0, 12.0, slice(115, 125), slice(85, 95))  # a pillar at x 4.25-4.75, y 5.75-6.25
    layout = preset.layout()
    true = raycast(occ, (1.51, 6.01, 0.0), layout)  # 2.7 m from the pillar, 10.4 m from the wall behind
    edges = depth_edges(true, layout, preset.errors.edge_m)
    following = (edges + 1) % layout.num_beams
    at_edge = np.zeros(layout.num_beams, bool)
    at_edge[edges] = at_edge[following] = True
    geometry_only = dataclasses.replace(preset.errors, sigma_m=(), sigma_rel=0.0, dropout=0.0)
    got = readings(true, preset, errors=geometry_only)
    mixed = got != true
    assert not mixed[:, ~at_edge].any()
    low, high = np.minimum(true[edges], true[following]), np.maximum(true[edges], true[following])
    for i, (a, b) in enumerate(zip(edges, following, strict=True)):  # a mixed beam reads between its pair
        for beam in (a, b):
            values = got[mixed[:, beam], beam]
            if not (at_edge[beam - 1] and at_edge[(beam + 1) % layout.num_beams]):  # one edge only
                assert ((values >= low[i]) & (values <= high[i])).all()
    # The pillar's two sides (the side walls seen at a grazing angle make edges too): each mixes at
    # the stated rate, one of its two beams taking the mixed range.
    pillar = np.abs(true[following] - true[edges]) > 5.0
    assert pillar.sum() == 2
    mixes = int((mixed[:, edges[pillar]] | mixed[:, following[pillar]]).sum())
    n, p = SCANS * 2, preset.errors.mixed_prob
    assert abs(mixes - n * p) <= 4 * math.sqrt(n * p * (1 - p))
    # With the whole model, a reading far (8 sigma) from the truth is a dropout or an edge beam.
    full = readings(true, preset, seed=1)
    far = np.isfinite(full) & (np.abs(full - true) > 8 * preset.errors.sigma(true.astype(np.float64)))
    assert far.any() and not far[:, ~at_edge].any()


@pytest.mark.parametrize("preset", REAL, ids=lambda s: s.name)
def test_readings_outside_the_range_limits_follow_rep117(preset):
    layout = preset.layout()
    true = np.full(layout.num_beams, preset.range_max, np.float32)  # noise pushes half of them beyond
    true[::7] = preset.range_min / 2  # closer than the scanner measures
    got = readings(true, preset, errors=dataclasses.replace(preset.errors, dropout=0.0, mixed_prob=0.0))
    finite = got[np.isfinite(got)]
    assert ((finite >= layout.range_min) & (finite <= layout.range_max)).all()
    assert np.isneginf(got[:, ::7]).mean() > 0.5 and np.isposinf(got).mean() > 0.3  # noise moves some inside


def test_a_perfect_scanner_changes_nothing_and_draws_nothing():
    """The simulated MuSHR LiDAR has no errors of its own: its scans and the simulator's random
    stream (the next goal, the noise of --range-noise) stay those of recordings made before."""
    preset = SCANNERS["sim"]
    assert preset.errors == RangeErrors()
    true = raycast(box_room(16.0, 16.0), (8.01, 8.01, 0.0), preset.layout())
    assert np.isinf(true).any()  # the far corners are beyond 10 m
    rng = np.random.default_rng(0)
    state = rng.bit_generator.state
    np.testing.assert_array_equal(apply_errors(true, preset.errors, preset.layout(), rng), true)
    assert rng.bit_generator.state == state


def test_the_simulator_scans_in_the_presets_layout_with_its_errors(small_office):
    preset = SCANNERS["hokuyo-utm30lx"]
    sim = Simulator(small_office, seed=0, scanner=preset)
    sim.reset(min_distance=8.0)
    scans = np.stack([sim.scan() for _ in range(20)])
    true = sim.scan_of(sim.layout)  # the noise-free raycast of the same beams
    assert scans.shape == (20, 1081) and sim.layout == preset.layout()
    assert not np.array_equal(scans[0], scans[1])  # a new reading every scan
    hit = np.isfinite(scans) & np.isfinite(true)
    close = np.abs(scans - true) < 5 * preset.errors.sigma(np.where(np.isfinite(true), true, 0.0))
    assert close[hit].mean() > 0.98


@pytest.mark.parametrize("bad", [{"sigma_m": ((10.0, 0.03), (5.0, 0.05))}, {"dropout": 1.5}, {"edge_m": 0.0}])
def test_bad_error_models_are_refused(bad):
    with pytest.raises(ValueError):
        RangeErrors(**bad)


def test_errors_on_a_1081_beam_scan_cost_well_under_a_millisecond():
    preset = SCANNERS["hokuyo-utm30lx"]
    occ = room_with_block(20.0, 12.0, slice(100, 140), slice(150, 160))  # something to make depth edges
    true = raycast(occ, (3.01, 6.01, 0.2), preset.layout())
    rng, layout = np.random.default_rng(0), preset.layout()
    best = min(timeit.repeat(lambda: apply_errors(true, preset.errors, layout, rng), number=100, repeat=5)) / 100
    assert best < 0.5e-3, f"{best * 1e6:.0f} us per scan"
