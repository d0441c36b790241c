"""Resampling any LaserScan geometry onto the model's beam layout (the ROS bridge's and the bag
importer's one function): exact on the native layout, nearest-beam elsewhere, NaN where the
sensor does not look."""

import math

import numpy as np
import pytest

from sim.sensor import BeamLayout, nearest_beams, resample_ranges

MODEL = BeamLayout.default()


def test_the_native_layout_passes_through_bit_exact_with_rep117_values():
    rng = np.random.default_rng(0)
    ranges = rng.uniform(0.1, 9.9, MODEL.num_beams).astype(np.float32)
    ranges[[3, 10, 500]] = [np.inf, -np.inf, np.nan]
    out = resample_ranges(ranges, MODEL, MODEL)
    assert out.dtype == np.float32
    assert np.array_equal(out, ranges, equal_nan=True)
    assert out is not ranges  # the caller's buffer is not aliased


def test_a_full_circle_starting_at_zero_is_the_same_circle():
    # 720 beams from 0 to 2 pi: the model's beam i (angle -pi + i*inc) is the sensor's beam i+360.
    sensor = BeamLayout(720, 0.0, MODEL.angle_increment, 0.0, 10.0)
    ranges = np.arange(720, dtype=np.float32) / 100
    out = resample_ranges(ranges, sensor, MODEL)
    assert np.array_equal(out, np.roll(ranges, -360))


def test_a_270_degree_sensor_leaves_the_back_nan_and_takes_the_nearest_beam_in_front():
    inc = math.radians(0.25)
    sensor = BeamLayout(1081, -math.radians(135), inc, 0.02, 30.0)
    angles = sensor.angles()
    ranges = (2.0 + np.cos(3 * angles)).astype(np.float32)  # a smooth function of the angle
    out = resample_ranges(ranges, sensor, MODEL)
    model_angles = MODEL.angles()
    covered = np.abs(model_angles) <= math.radians(135) + inc / 2
    assert np.isnan(out[~covered]).all()
    assert not np.isnan(out[covered]).any()
    # Each covered beam is a real sensor reading, from a sensor beam within half an increment.
    index = nearest_beams(sensor, MODEL)[covered]
    assert np.array_equal(out[covered], ranges[index])
    assert np.abs(angles[index] - model_angles[covered]).max() <= inc / 2 + 1e-9
    assert covered.sum() == 541  # -135..135 degrees at 0.5 degrees


def test_a_clockwise_scanner_is_read_in_the_right_order():
    ccw = BeamLayout(720, MODEL.angle_min, MODEL.angle_increment, 0.0, 10.0)
    cw = BeamLayout(720, -MODEL.angle_min - MODEL.angle_increment, -MODEL.angle_increment, 0.0, 10.0)
    ranges = np.linspace(1.0, 8.0, 720, dtype=np.float32)
    assert np.array_equal(resample_ranges(ranges[::-1].copy(), cw, MODEL), resample_ranges(ranges, ccw, MODEL))


def test_readings_outside_the_sensors_own_range_are_invalid():
    sensor = BeamLayout(720, MODEL.angle_min, MODEL.angle_increment, 0.5, 8.0)
    ranges = np.full(720, 4.0, dtype=np.float32)
    ranges[[0, 1, 2, 3]] = [0.1, 9.0, np.inf, -np.inf]
    out = resample_ranges(ranges, sensor, MODEL)
    assert np.isnan(out[:2]).all() and out[2] == np.inf and out[3] == -np.inf and (out[4:] == 4.0).all()


@pytest.mark.parametrize(
    "sensor, ranges, match",
    [
        (BeamLayout(720, 0.0, 0.0, 0.0, 10.0), np.ones(720), "angle_increment"),
        (BeamLayout(10, 0.0, 0.1, 0.0, 10.0), np.ones(9), "9 ranges for 10 beams"),
    ],
)
def test_a_scan_that_cannot_be_placed_is_refused(sensor, ranges, match):
    with pytest.raises(ValueError, match=match):
        resample_ranges(ranges, sensor, MODEL)
