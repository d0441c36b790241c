"""The wire protocol: round trips, and every kind of bad input rejected with its reason."""

import math
from dataclasses import replace

import msgpack
import numpy as np
import pytest

from server import protocol as p


def scan(**changes) -> p.Scan:
    fields = dict(
        seq=3,
        stamp_ns=10,
        angle_min=-math.pi,
        angle_increment=2 * math.pi / 720,
        range_min=0.0,
        range_max=10.0,
        ranges=np.linspace(0.5, 9, 720, dtype=np.float32),
        action=np.array([0.1], np.float32),
    )
    return p.Scan(**{**fields, **changes})


def raw_scan(**changes) -> bytes:
    message = msgpack.unpackb(p.encode_scan(scan()))
    message.update(changes)
    return msgpack.packb({k: v for k, v in message.items() if v is not None}, use_bin_type=True)


def test_scan_round_trip_keeps_rep117_values():
    ranges = np.linspace(0.5, 9, 720, dtype=np.float32)
    ranges[:3] = [np.nan, np.inf, -np.inf]
    out = p.decode_scan(p.encode_scan(scan(ranges=ranges)))
    assert out.seq == 3 and out.num_beams == 720 and out.sent_ns > 0
    np.testing.assert_array_equal(out.ranges, ranges)  # NaN/inf are data, not errors
    assert out.ranges.dtype == np.dtype("<f4")
    assert out.reset_pose is None
    assert p.decode_scan(p.encode_scan(scan(reset_pose=(1.0, -2.0, 0.5)))).reset_pose == (1.0, -2.0, 0.5)


@pytest.mark.parametrize(
    "payload, code",
    [
        (b"\xc1\xff garbage", "garbage"),
        (msgpack.packb([1, 2, 3]), "garbage"),
        (raw_scan(v=2), "schema_version"),
        (raw_scan(v=None), "schema_version"),
        (raw_scan(seq="three"), "bad_field"),
        (raw_scan(seq=True), "bad_field"),
        (raw_scan(seq=-1), "bad_field"),
        (raw_scan(ranges=[1.0, 2.0]), "bad_field"),
        (raw_scan(ranges=b"\x00" * 7), "bad_shape"),
        (raw_scan(angle_min=float("nan")), "bad_field"),
        (raw_scan(range_min=5.0, range_max=1.0), "bad_field"),
        (raw_scan(action=p.f32_bytes([float("nan")])), "bad_field"),
        (raw_scan(stamp_ns=None), "bad_field"),
        (raw_scan(ranges=b"\x00" * (p.MAX_SCAN_BYTES + 4)), "too_large"),
        (raw_scan(reset_pose=[1.0, 2.0]), "bad_field"),
        (raw_scan(reset_pose=[1.0, float("inf"), 0.0]), "bad_field"),
    ],
)
def test_bad_scans_are_rejected_with_a_reason(payload, code):
    with pytest.raises(p.ProtocolError) as err:
        p.decode_scan(payload)
    assert err.value.code == code and err.value.reason


def test_any_served_scanner_passes_and_what_is_no_2d_lidar_is_refused_with_the_reason():
    from sim.scanners import SCANNERS

    for preset in SCANNERS.values():  # every preset's own layout is inside the served envelope
        lay = preset.layout()
        s = replace(scan(), angle_min=lay.angle_min, angle_increment=lay.angle_increment, range_max=lay.range_max,
                    ranges=np.ones(lay.num_beams, np.float32))  # fmt: skip
        assert p.check_scan_sensor(p.decode_scan(p.encode_scan(s)), 1) == p.scan_layout(s)
    s = p.decode_scan(p.encode_scan(scan()))
    for change, action_dim, code, why in [
        ({"ranges": np.ones(90, np.float32)}, 1, "beam_count", "90 beams"),
        ({"ranges": np.ones(2400, np.float32), "angle_increment": 2 * math.pi / 2400}, 1, "beam_count", "2400"),
        ({"angle_increment": math.radians(0.1)}, 1, "geometry", "field of view 72.0 deg"),
        ({"range_max": 200.0}, 1, "geometry", "range_max 200 m"),
        ({"angle_increment": 0.0}, 1, "geometry", "angle_increment is 0"),
        ({}, 2, "bad_shape", "action has 1 values"),
    ]:
        with pytest.raises(p.ProtocolError, match=code) as err:
            p.check_scan_sensor(replace(s, **change), action_dim)
        assert why in err.value.reason


@pytest.mark.parametrize("robot", ["r1", "robot_7-b", "A" * 64])
def test_valid_robot_ids(robot):
    assert p.scan_key(robot) == f"pact/{robot}/scan"


@pytest.mark.parametrize("robot", ["", "a/b", "r*", "robot.1", "é", "A" * 65, "r 1", "$r"])
def test_invalid_robot_ids(robot):
    with pytest.raises(p.ProtocolError, match="bad_robot_id"):
        p.scan_key(robot)


def test_robot_from_key():
    assert p.robot_from_key("pact/r9/scan") == "r9"
    with pytest.raises(p.ProtocolError):
        p.robot_from_key("other/r9/scan")


def test_output_round_trips():
    stamps = {"scan_sent": 1, "bb_pub": 2}
    common = dict(robot="r1", seq=4, stamp_ns=9, replica="policy-1", stamps=stamps)
    a = p.decode_action(p.encode_action(p.ActionOut(**common, action=np.array([0.25], np.float32))))
    assert a.action.tolist() == [0.25] and a.stamps == stamps
    pose = p.decode_pose(p.encode_pose(p.PoseOut(**common, x=1.0, y=2.0, theta=0.5, delta=(0.1, 0, 0), steps=1)))
    assert (pose.x, pose.y, pose.theta, pose.steps) == (1.0, 2.0, 0.5, 1)
    grid = np.arange(64 * 64, dtype=np.uint8).reshape(64, 64) % 101
    m = p.decode_map(p.encode_map(p.MapOut(**common, occupancy=grid, extent_m=15.0)))
    np.testing.assert_array_equal(m.occupancy, grid)
    assert m.observed is None  # a head without a memory of scans marks no cell
    seen = np.random.default_rng(0).random((64, 64)) < 0.3
    m = p.decode_map(p.encode_map(p.MapOut(**common, occupancy=grid, extent_m=15.0, observed=seen)))
    np.testing.assert_array_equal(m.observed, seen)
    with pytest.raises(p.ProtocolError, match="observed has 3 bytes"):
        p.decode_map(msgpack.packb({**msgpack.unpackb(p.encode_map(m)), "observed": b"abc"}))
    e = p.Embedding(
        robot="r1",
        seq=4,
        stamp_ns=9,
        session=7,
        first_step=2,
        seqs=[3, 4],
        states=np.ones((2, 8), np.float32),
        actions=np.full((1, 8), 2, np.float32),
        batch_size=3,
    )
    out = p.decode_embedding(p.encode_embedding(e))
    assert out.step == 3 and out.batch_size == 3 and out.actions.shape == (1, 8) and out.seqs == [3, 4]
    err = p.decode_error(p.encode_error(p.ErrorMsg("r1", "beam_count", "why", "backbone", 4)))
    assert (err.code, err.seq) == ("beam_count", 4)


def test_control_and_predict_request():
    assert p.decode_control(p.encode_control(p.Control("reset", (1.0, 2.0, 0.0)))).pose == (1.0, 2.0, 0.0)
    with pytest.raises(p.ProtocolError, match="bad_field"):
        p.decode_control(msgpack.packb({"v": 1, "op": "explode"}))
    r = p.decode_predict_request(p.encode_predict_request(p.PredictRequest(np.ones((3, 5)), np.zeros((3, 1)))))
    assert r.ranges.shape == (3, 5) and r.actions.shape == (3, 1)


def test_counters_round_trip_and_bad_totals_are_rejected():
    c = p.ProcessCounters("backbone", "bb-1", "0.1.0", "ab12", {"pact_rejected_messages_total": {"garbage": 3}})
    assert p.decode_counters(p.encode_counters(c)) == c
    assert p.counters_key("bb-1") == "pact/monitor/counters/bb-1" and p.COUNTERS_SUBSCRIPTION.endswith("/*")
    bad = msgpack.unpackb(p.encode_counters(c))
    bad["counters"] = {"pact_rejected_messages_total": {"garbage": -1}}
    with pytest.raises(p.ProtocolError) as err:
        p.decode_counters(msgpack.packb(bad))
    assert err.value.code == "bad_field"


def test_each_head_kind_is_served_from_the_bundle_graph_of_its_name():
    from export.spec import HEAD_GRAPHS

    assert p.HEAD_KINDS == HEAD_GRAPHS


def test_an_embedding_batch_round_trips_each_robots_fields_and_arrays_and_rejects_bad_shapes():
    def one(robot: str, steps: int) -> p.Embedding:
        states = np.arange(steps * 4, dtype=np.float32).reshape(steps, 4) + ord(robot[-1])
        return p.Embedding(
            robot, 7, 9, 1, 0, list(range(steps)), states, states[:-1] * 2, stamps={"bb_pub": 5}, trunk="ab12"
        )

    sent = [one("r1", 2), one("r2", 1), one("r3", 4)]  # a robot that caught up carries more steps
    got = p.decode_embedding_batch(p.encode_embedding_batch(sent))
    assert [e.robot for e in got] == ["r1", "r2", "r3"] and [e.seqs for e in got] == [e.seqs for e in sent]
    for e, g in zip(sent, got, strict=True):
        np.testing.assert_array_equal(e.states, g.states)
        np.testing.assert_array_equal(e.actions, g.actions)
        assert g.stamps == {"bb_pub": 5} and g.trunk == "ab12"
    assert p.embedding_batch_key("bb-1") == "pact/service/embeddings/bb-1"
    assert p.EMBEDDING_BATCH_SUBSCRIPTION.count("/") == 3  # never a pact/<robot>/<topic> key
    bad = msgpack.unpackb(p.encode_embedding_batch(sent))
    bad["robots"][1]["num_states"] = 2  # the blocks no longer add up
    with pytest.raises(p.ProtocolError) as err:
        p.decode_embedding_batch(msgpack.packb(bad))
    assert err.value.code == "bad_shape"


def test_a_stage_report_round_trips_and_rejects_a_bad_robot_id_or_array():
    sent = p.StageReport(
        "backbone",
        "bb-1",
        123,
        {"r1": p.RobotStages({"trunk": np.array([1.5, 2.5])}, np.array([10, 20]), 3), "r2": p.RobotStages()},
        np.array([2, 2]),
    )
    got = p.decode_stage_report(p.encode_stage_report(sent))
    assert (got.role, got.process, got.sent_ns, got.batch_sizes.tolist()) == ("backbone", "bb-1", 123, [2, 2])
    assert got.robots["r1"].stages["trunk"].tolist() == [1.5, 2.5] and got.robots["r1"].steps_ns.tolist() == [10, 20]
    assert got.robots["r1"].dropped == 3 and got.robots["r2"].dropped is None and got.robots["r2"].steps_ns.size == 0
    assert p.stages_key("bb-1") == "pact/monitor/stages/bb-1"
    for robot, entry, code in (
        ("bad/id", {"stages": {}}, "bad_robot_id"),
        ("r1", {"stages": {"trunk": b"abc"}}, "bad_shape"),  # not whole float32 values
        ("r1", {"stages": {}, "dropped": -1}, "bad_field"),
    ):
        bad = msgpack.unpackb(p.encode_stage_report(sent))
        bad["robots"] = {robot: entry}
        with pytest.raises(p.ProtocolError) as err:
            p.decode_stage_report(msgpack.packb(bad))
        assert err.value.code == code


def test_non_finite_outputs_are_refused_where_they_are_decoded():
    stamps = {}
    nan_action = p.ActionOut("r1", 3, 1, "x", stamps, np.array([np.nan], np.float32))
    with pytest.raises(p.ProtocolError) as err:
        p.decode_action(p.encode_action(nan_action))
    assert err.value.code == "non_finite" and "action" in err.value.reason
    inf_pose = p.PoseOut("r1", 3, 1, "x", stamps, 0.0, np.inf, 0.0, (0.0, 0.0, 0.0), 1)
    with pytest.raises(p.ProtocolError, match="non_finite|not finite"):
        p.decode_pose(p.encode_pose(inf_pose))
    fine = p.ActionOut("r1", 3, 1, "x", stamps, np.array([0.1], np.float32))
    assert p.decode_action(p.encode_action(fine)).action[0] == pytest.approx(0.1)


def test_a_wildcard_robot_chunk_gets_no_error_reply_and_names_no_head_output():
    """An error for ``pact/*/scan`` would reach every robot; an embedding for robot ``*`` would
    have a head declare a publisher on every robot's key."""
    assert p.error_reply_key("r1") == "pact/r1/error"
    assert all(p.error_reply_key(chunk) is None for chunk in ("*", "**", "a$*"))
    e = p.Embedding("r1", 0, 1, 1, 0, [0], np.zeros((1, 4), np.float32), np.zeros((0, 4), np.float32))
    wild = msgpack.unpackb(p.encode_embedding_batch([e]))
    wild["robots"][0]["robot"] = "*"
    with pytest.raises(p.ProtocolError) as err:
        p.decode_embedding_batch(msgpack.packb(wild))
    assert err.value.code == "bad_robot_id"
