"""Backbone windows, micro-batching, catch-up, the fair intake and /predict, on a real exported
bundle (no Zenoh)."""

import queue

import numpy as np
import pytest
from server_fixtures import make_scan, small_bundle  # noqa: F401 - pytest fixture

from server import protocol as p
from server.backbone import BackboneConfig, BackboneCore, BackboneIntake, batch_waits_for, input_flow
from server.heads import HeadCore, integrate_pose
from server.ownership import Members, rendezvous_owner
from server.process import FairQueue
from server.window import RobotWindow


@pytest.fixture(scope="module")
def bundle(small_bundle):  # noqa: F811
    from export.bundle import load_bundle

    return load_bundle(small_bundle)


def test_window_layout_rolls_and_keeps_the_newest_action_slot_zero():
    w = RobotWindow(context_steps=3, n_embd=2, action_dim=1)
    for seq in range(5):
        w.admit(seq)
        w.push(seq, np.full(2, seq, np.float32), np.array([seq * 10], np.float32))
    assert w.seqs == [2, 3, 4] and w.tokens[:, 0].tolist() == [2, 3, 4]
    # a_t arrives with scan t+1: step 2's action is 30 (sent with scan 3), newest slot zero.
    assert w.actions[:, 0].tolist() == [30, 40, 0]


def test_sequence_rules():
    w = RobotWindow(context_steps=4, n_embd=2, action_dim=1, max_gap=2)
    assert not w.admit(5)
    with pytest.raises(p.ProtocolError, match="stale_seq"):
        w.admit(5)
    assert not w.admit(8) and w.gaps == 1  # 2 missing: tolerated
    assert w.admit(12) and w.restarts == 1  # 3 missing: the window restarts
    assert w.admit(0) and w.restarts == 2  # the robot restarted counting


def test_stepwise_embeddings_match_the_whole_window_and_roll(bundle):
    core = BackboneCore(bundle, BackboneConfig())
    rng = np.random.default_rng(1)
    K = core.K
    scans = [make_scan(i, rng, action=0.01 * i) for i in range(K + 3)]
    for s in scans:
        core.add_scan("r1", p.encode_scan(s), 0)
        (e,) = core.step(0)
    assert e.step == K - 1 and e.states.shape == (2, core.D) and e.seqs == [K + 1, K + 2]
    window = scans[-K:]
    request = p.encode_predict_request(
        p.PredictRequest(np.stack([s.ranges for s in window]), np.stack([s.action for s in window]))
    )
    whole = core.predict(request)
    np.testing.assert_allclose(e.states, whole.states[-2:], atol=1e-4)
    np.testing.assert_allclose(e.actions, whole.actions[-1:], atol=1e-4)


def test_robots_share_one_trunk_call_and_stay_isolated(bundle):
    core = BackboneCore(bundle, BackboneConfig())
    alone = BackboneCore(bundle, BackboneConfig())
    rng = np.random.default_rng(2)
    for seq in range(3):
        a, b = make_scan(seq, rng), make_scan(seq, rng)
        core.add_scan("a", p.encode_scan(a), 0)
        core.add_scan("b", p.encode_scan(b), 0)
        alone.add_scan("a", p.encode_scan(a), 0)
        out = {e.robot: e for e in core.step(0)}
        (solo,) = alone.step(0)
    assert out["a"].batch_size == 2 and core.batches == 3 and core.batched_robots == 6
    np.testing.assert_allclose(out["a"].states, solo.states, atol=1e-4)
    assert not np.allclose(out["a"].states, out["b"].states)


def test_a_robot_that_fell_behind_catches_up_in_one_trunk_call(bundle):
    core = BackboneCore(bundle, BackboneConfig())
    rng = np.random.default_rng(3)
    for seq in range(4):
        core.add_scan("r", p.encode_scan(make_scan(seq, rng)), 0)
    (e,) = core.step(0)
    assert core.batches == 1 and e.skipped == 3 and e.seqs == [0, 1, 2, 3] and e.actions.shape[0] == 3
    odometry = HeadCore("odometry", bundle.heads["odometry"], "me")
    (pose,) = odometry.run([e], [0])
    assert pose.steps == 3  # every caught-up step is integrated
    (again,) = odometry.run([e], [0])
    assert again.steps == 0 and (again.x, again.y) == (pose.x, pose.y)  # a duplicate adds nothing


@pytest.mark.parametrize(
    "robot, payload, code",
    [
        ("r.1", None, "bad_robot_id"),
        ("r", p.encode_scan(make_scan(0, np.random.default_rng(0), beams=90)), "beam_count"),
        ("r", b"junk", "garbage"),
    ],
)
def test_bad_scans_leave_other_robots_alone(bundle, robot, payload, code):
    core = BackboneCore(bundle, BackboneConfig())
    good = p.encode_scan(make_scan(0, np.random.default_rng(0)))
    with pytest.raises(p.ProtocolError, match=code):
        core.add_scan(robot, payload or good, 0)
    core.add_scan("good", good, 0)
    assert [e.robot for e in core.step(0)] == ["good"]


def test_reset_and_expiry_start_a_new_window(bundle):
    core = BackboneCore(bundle, BackboneConfig(session_ttl_s=1.0))
    rng = np.random.default_rng(4)
    core.add_scan("r", p.encode_scan(make_scan(0, rng)), 0)
    core.add_scan("r", p.encode_scan(make_scan(1, rng)), 0)
    first = core.step(0)[0]
    core.control("r", p.encode_control(p.Control("reset")))
    core.add_scan("r", p.encode_scan(make_scan(2, rng)), 0)
    after = core.step(0)[0]
    assert after.step == 0 and after.session != first.session
    assert core.expire(p.now_ns() + int(2e9)) == ["r"] and "r" not in core.windows


def test_a_reset_scan_restarts_the_window_and_odometry_starts_at_its_pose(bundle):
    """The reset travels inside the scan, so it is ordered with the scans by construction."""
    core = BackboneCore(bundle, BackboneConfig())
    odometry = HeadCore("odometry", bundle.heads["odometry"], "test")
    rng = np.random.default_rng(5)
    for seq in range(3):
        core.add_scan("r", p.encode_scan(make_scan(seq, rng)), 0)
        (before,) = core.step(0)
        odometry.run([before], [p.now_ns()])
    moved = odometry.tracks["r"].pose
    reset = make_scan(3, rng)  # seq keeps counting up: the reset, not the seq, restarts the window
    reset.reset_pose = (5.0, -2.0, 1.0)
    core.add_scan("r", p.encode_scan(reset), 0)
    (first,) = core.step(0)
    assert first.step == 0 and first.session != before.session and first.origin_pose == (5.0, -2.0, 1.0)
    (pose,) = odometry.run([first], [p.now_ns()])
    assert (pose.x, pose.y, pose.theta) == (5.0, -2.0, 1.0) and pose.steps == 0 and moved != (5.0, -2.0, 1.0)
    core.add_scan("r", p.encode_scan(make_scan(4, rng)), 0)
    (second,) = core.step(0)
    assert second.session == first.session and second.origin_pose == (5.0, -2.0, 1.0)
    (pose,) = odometry.run([second], [p.now_ns()])
    assert pose.steps == 1 and (pose.x, pose.y) != (5.0, -2.0)  # integrates on from the reset pose


def test_heads_forget_silent_robots(bundle):
    odometry = HeadCore("odometry", bundle.heads["odometry"], "test")
    core = BackboneCore(bundle, BackboneConfig())
    rng = np.random.default_rng(9)
    now = p.now_ns()
    for robot in ("quiet", "busy"):
        core.add_scan(robot, p.encode_scan(make_scan(0, rng)), 0)
    embeddings = core.step(0)
    odometry.run(embeddings, [now - int(120e9) if e.robot == "quiet" else now for e in embeddings])
    assert odometry.expire(now, ttl_s=60.0) == ["quiet"] and set(odometry.tracks) == {"busy"}


def test_rendezvous_ownership_is_spread_and_stable():
    replicas = {"a", "b", "c"}
    robots = [f"r{i}" for i in range(300)]
    owners = {r: rendezvous_owner(r, replicas) for r in robots}
    assert all(80 < sum(o == x for o in owners.values()) < 120 for x in replicas)
    # When "c" dies only its robots move.
    after = {r: rendezvous_owner(r, {"a", "b"}) for r in robots}
    assert all(after[r] == owners[r] for r in robots if owners[r] != "c")
    assert rendezvous_owner("r1", set()) is None


def test_pose_integration_is_in_the_robot_frame():
    x, y, theta = integrate_pose((1.0, 0.0, np.pi / 2), np.array([1.0, 0.0, 0.0]))
    assert np.allclose([x, y, theta], [1.0, 1.0, np.pi / 2])


def test_tokenizer_calls_are_chunked_and_each_chunk_makes_robots_ready(bundle):
    core = BackboneCore(bundle, BackboneConfig(max_tokenize=4))
    rng = np.random.default_rng(6)
    for robot in ("a", "b", "c"):
        for seq in range(3):
            core.add_scan(robot, p.encode_scan(make_scan(seq, rng)), 0)
    ready_after_each_call = []
    assert core.tokenize(0, on_ready=lambda: ready_after_each_call.append(sorted(core.ready))) == 9
    assert ready_after_each_call == [["a"], ["a", "b"], ["a", "b", "c"]]  # 3 scans each, 4 per call
    assert sorted(e.robot for e in core.run_trunk()) == ["a", "b", "c"] and core.batches == 1


def test_a_reset_during_a_tokenizer_call_voids_its_tokens(bundle):
    """Either thread may tokenize; a reset that lands while a robot's call is in flight wins."""

    class ResetWhileTokenizing:  # the real bundle, with robot "a" reset in the middle of the call
        config = bundle.config
        trunk = bundle.trunk
        trunk_id = bundle.trunk_id

        def tokenizer(self, observations):
            tokens = bundle.tokenizer(observations)
            core.control("a", p.encode_control(p.Control("reset")))
            return tokens

    core = BackboneCore(ResetWhileTokenizing(), BackboneConfig())
    rng = np.random.default_rng(8)
    for seq in range(3):
        core.add_scan("a", p.encode_scan(make_scan(seq, rng)), 0)
    assert core.tokenize_chunk(0) == 3
    assert core.windows["a"].length == 0 and not core.ready and not core.tokenizing
    assert core.tokenize_chunk(0) == 0  # nothing left to take


def test_a_disowned_robot_loses_its_window_and_starts_afresh_when_it_comes_back(bundle):
    core = BackboneCore(bundle, BackboneConfig())
    rng = np.random.default_rng(5)
    for seq in range(3):
        core.add_scan("r", p.encode_scan(make_scan(seq, rng)), p.now_ns())
        (first,) = core.step(p.now_ns())
    core.disown("r")  # another backbone owns it now
    assert "r" not in core.windows and core.not_mine == 1
    core.add_scan("r", p.encode_scan(make_scan(3, rng)), p.now_ns())  # it came back
    (again,) = core.step(p.now_ns())
    assert again.step == 0 and again.session != first.session and core.rejected == {}


def test_extra_backbones_connect_to_the_hub_and_listen_on_their_own_port(tmp_path):
    from server.launch import StackPlan
    from server.transport import EPHEMERAL_ENDPOINT

    plan = StackPlan(tmp_path, "tcp/127.0.0.1:7000", backbones=3)
    assert plan.names()[:4] == ["backbone", "backbone-2", "backbone-3", "policy"]
    hub, second = plan.command("backbone"), plan.command("backbone-3")
    assert hub[hub.index("--listen") + 1] == "tcp/127.0.0.1:7000" and "--connect" not in hub
    assert second[second.index("--connect") + 1] == "tcp/127.0.0.1:7000"
    assert second[second.index("--listen") + 1] == EPHEMERAL_ENDPOINT
    with pytest.raises(ValueError, match="at least one backbone"):
        StackPlan(tmp_path, backbones=0)


def test_a_scan_of_another_scanner_is_resampled_onto_the_models_beams(bundle):
    """A 270-degree 1081-beam scan is served as its nearest-beam resampling onto the model's
    layout (sim.sensor.resample_ranges): the same tokens as that scan sent in the model's layout."""

    from sim.scanners import scanner
    from sim.sensor import resample_ranges

    hokuyo = scanner("hokuyo-utm30lx").layout()
    model = bundle.config.scan.layout()
    ranges = np.random.default_rng(3).uniform(0.5, 25.0, hokuyo.num_beams).astype(np.float32)
    native = p.Scan(0, 1, hokuyo.angle_min, hokuyo.angle_increment, hokuyo.range_min, hokuyo.range_max, ranges,
                    np.zeros(1, np.float32))  # fmt: skip
    resampled = resample_ranges(ranges, hokuyo, model)
    as_model = p.full_circle_scan(0, resampled, [0.0], range_max=model.range_max)
    served = []
    for scan in (native, as_model):
        core = BackboneCore(bundle, BackboneConfig())
        core.add_scan("r", p.encode_scan(scan), 0)
        served.append(core.step(0)[0].states)
        assert core.adapted == (scan is native)
    np.testing.assert_array_equal(served[0], served[1])
    assert np.isnan(resampled).sum() == 720 - 541  # the 90 degrees behind it: no reading, never invented


def owned_by(me: str, live: set[str], want_mine: bool) -> str:
    """A robot id that rendezvous hashing over ``live`` gives to ``me`` (or, if not, to another)."""
    return next(r for r in (f"r{i}" for i in range(100)) if (rendezvous_owner(r, live) == me) == want_mine)


def test_the_intake_drops_another_backbones_robot_undecoded_and_answers_a_bad_scan_of_its_own(bundle):
    core = BackboneCore(bundle, BackboneConfig())
    intake = BackboneIntake(core, Members("bb-1", {"bb-2"}, serving_from_ns=0))
    theirs, mine = owned_by("bb-1", {"bb-1", "bb-2"}, False), owned_by("bb-1", {"bb-1", "bb-2"}, True)
    assert intake.take("scan", theirs, b"garbage", p.now_ns()) is None  # not decoded, not answered
    assert core.not_mine == 1 and core.rejected == {} and theirs not in core.windows
    error = intake.take("scan", mine, b"garbage", p.now_ns())
    assert (error.robot, error.code, error.source) == (mine, "garbage", "backbone") and core.rejected == {"garbage": 1}
    good = p.encode_scan(make_scan(0, np.random.default_rng(0)))
    assert intake.take("scan", mine, good, p.now_ns()) is None and len(core.pending[mine]) == 1


def test_the_intake_refuses_a_flood_past_its_rate_lets_its_resets_through_and_bounds_replies_and_logs(bundle, caplog):
    core = BackboneCore(bundle, BackboneConfig(max_rate_hz=1.0))  # a burst of one message
    intake = BackboneIntake(core, Members("bb", serving_from_ns=0))
    rng = np.random.default_rng(2)
    now = p.now_ns()
    assert intake.take("scan", "r", p.encode_scan(make_scan(0, rng)), now) is None
    with caplog.at_level("WARNING", logger="pact.server.backbone"):
        replies = [intake.take("scan", "r", p.encode_scan(make_scan(1 + i, rng)), now) for i in range(30)]
    assert core.rejected == {"rate_limited": 30} and len(core.pending["r"]) == 1
    sent = [e for e in replies if e is not None]
    assert 1 <= len(sent) <= 3 and all(e.code == "rate_limited" for e in sent)  # the reply rate: 1 a second
    assert len([r for r in caplog.records if "rejected message" in r.message]) == 1  # once per robot and reason
    assert intake.take("control", "r", p.encode_control(p.Control("reset")), now) is None  # never rate-limited
    assert "r" not in core.pending


def test_a_micro_batch_waits_only_for_active_robots_with_nothing_pending(bundle):
    core = BackboneCore(bundle, BackboneConfig(max_batch=2))
    rng = np.random.default_rng(6)
    for robot in ("a", "b", "c"):
        core.add_scan(robot, p.encode_scan(make_scan(0, rng)), 0)
    core.step(0)
    now = p.now_ns()
    core.add_scan("a", p.encode_scan(make_scan(1, rng)), now)
    assert batch_waits_for(core, now, deadline_ns=now + 2_000_000) == {"b", "c"}
    assert batch_waits_for(core, now + 2_000_000, deadline_ns=now + 2_000_000) == set()  # the deadline passed
    assert batch_waits_for(core, now + 2_000_000_000, deadline_ns=now + 3_000_000_000) == set()  # b, c silent 2 s
    core.add_scan("b", p.encode_scan(make_scan(1, rng)), now)
    assert batch_waits_for(core, now, deadline_ns=now + 2_000_000) == set()  # the batch is full (max_batch 2)


def test_one_robots_flood_fills_only_its_own_intake_queue_and_the_others_are_taken_in_turn():
    """The backbone's intake (server.process.FairQueue): r1 bursts far past its share; r2's and
    r3's scans are still accepted and each is taken within one turn, and every robot's own
    messages (a reset control before its scan) keep their order."""
    q = FairQueue(maxsize=100, per_flow=8, flow_of=input_flow)
    refused = 0
    for seq in range(50):
        try:
            q.put_nowait(("scan", "pact/r1/scan", seq, 0))
        except queue.Full:
            refused += 1
    assert refused == 42 and q.size == 8
    q.put_nowait(("control", "pact/r2/control", "reset", 0))
    q.put_nowait(("scan", "pact/r2/scan", 0, 0))
    q.put_nowait(("scan", "pact/r3/scan", 0, 0))
    q.put_nowait(("predict", object(), b"", 0))
    taken = [q.get_nowait() for _ in range(6)]
    assert [(input_flow(t), t[2]) for t in taken[:4]] == [("r1", 0), ("r2", "reset"), ("r3", 0), ("query:predict", b"")]
    assert [(input_flow(t), t[2]) for t in taken[4:]] == [("r1", 1), ("r2", 0)]
    rest = [q.get(timeout=0.01)[2] for _ in range(6)]
    assert rest == [2, 3, 4, 5, 6, 7]
    with pytest.raises(queue.Empty):
        q.get(timeout=0.01)
