"""The backbone serving a streaming trunk (per-robot caches, server/stream.py) on a real exported
bundle through ONNX Runtime: every published embedding against PyTorch's recomputation of its
whole segment, lag, batching, resets, expiry, disowning, /predict, and a real stack."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from export_fixtures import small_model
from server_fixtures import Driver, Stack, make_scan, post_predict

from server import protocol as p
from server.backbone import BackboneConfig, BackboneCore, warm_up
from server.heads import HeadCore

TOLERANCE = 1e-4


@pytest.fixture(scope="module")
def streaming(tmp_path_factory):
    """(PyTorch model, exported bundle path): the small preset with a streaming trunk, fan-in
    init so embeddings are O(1) and a 1e-4 tolerance means something."""
    from export.exporter import export_bundle

    model = small_model(trunk="streaming")
    return model, export_bundle(model, tmp_path_factory.mktemp("streaming") / "bundle")


@pytest.fixture(scope="module")
def bundle(streaming):
    from export.bundle import load_bundle

    return load_bundle(streaming[1])


def reference(model, segment: list[p.Scan]) -> np.ndarray:
    """PyTorch's embeddings [2n, D] (s_0, a_0, s_1, ...) of a segment in one piece: a_i is the
    action scan i+1 carries (the last one, unknown yet, zeros)."""
    ranges = torch.from_numpy(np.stack([s.ranges for s in segment]))[None]
    actions = np.zeros((1, len(segment), 1), np.float32)
    actions[0, :-1] = np.stack([s.action for s in segment[1:]])
    with torch.no_grad():
        return model.trunk(model.tokenize(ranges), torch.from_numpy(actions))[0].numpy()


def assert_matches(embeddings: list[p.Embedding], segments: dict[int, list[p.Scan]], model) -> int:
    """Every X(s) and X(a) in ``embeddings`` against its session's segment recomputed whole;
    returns how many steps were checked."""
    checked = 0
    for session, segment in segments.items():
        ref = reference(model, segment)
        index = {s.seq: i for i, s in enumerate(segment)}
        assert np.abs(ref).max() > 0.05
        for e in (e for e in embeddings if e.session == session):
            rows = [index[seq] for seq in e.seqs]
            assert rows == list(range(rows[0], rows[0] + len(rows)))  # consecutive steps, gaps included
            np.testing.assert_allclose(e.states, ref[[2 * i for i in rows]], atol=TOLERANCE, rtol=0)
            np.testing.assert_allclose(e.actions, ref[[2 * i + 1 for i in rows[:-1]]], atol=TOLERANCE, rtol=0)
            checked += len(rows)
    return checked


def test_every_published_step_matches_pytorch_over_resets_gaps_and_lag(streaming, bundle):
    """3.5 windows of steps in three segments: a reset scan, then a control reset, between them;
    a tolerated gap in each of the first two; three scans tokenized before one trunk call."""
    model, _ = streaming
    core = BackboneCore(bundle, BackboneConfig(max_gap=3))
    K = core.K
    rng = np.random.default_rng(0)
    out: list[p.Embedding] = []
    plan = [*range(0, 10), *range(12, 16)]  # segment 1: 14 steps, 2 scans missing after seq 9
    plan += [*range(16, 25), *range(28, 35)]  # segment 2 (reset scan at 16): 16 steps, 3 missing
    plan += [*range(35, 40)]  # segment 3 (control reset before 35): 5 steps
    assert len(plan) >= 3 * K
    scans = {seq: make_scan(seq, rng, action=float(rng.normal(0, 0.3))) for seq in plan}
    scans[16].reset_pose = (1.0, 2.0, 0.5)
    for seq in plan:
        if seq == 35:
            core.control("r", p.encode_control(p.Control("reset")))
        core.add_scan("r", p.encode_scan(scans[seq]), p.now_ns())
        if seq not in (20, 21):  # 20, 21 and 22 reach one trunk call together
            out.extend(core.step(p.now_ns()))
    sessions = list(dict.fromkeys(e.session for e in out))
    assert len(sessions) == 3 and len(out) == len(plan) - 2
    first, second = plan.index(16), plan.index(35)
    segments = dict(
        zip(
            sessions,
            (
                [scans[s] for s in plan[:first]],
                [scans[s] for s in plan[first:second]],
                [scans[s] for s in plan[second:]],
            ),
            strict=True,
        )  # fmt: skip
    )
    lagged = next(e for e in out if e.seq == 22)
    assert lagged.skipped == 2 and lagged.seqs == [19, 20, 21, 22] and lagged.actions.shape[0] == 3
    assert [e.origin_pose for e in out if e.seq in (16, 40 - 1)] == [(1.0, 2.0, 0.5), None]
    assert core.windows["r"].gaps == 2 and core.windows["r"].restarts == 0
    assert all(e.step == 0 for e in out if e.seq in (0, 16, 35))
    assert assert_matches(out, segments, model) == sum(len(e.seqs) for e in out)


def test_robots_with_the_same_number_of_new_steps_share_a_call_and_stay_isolated(bundle):
    core = BackboneCore(bundle, BackboneConfig())
    alone = {r: BackboneCore(bundle, BackboneConfig()) for r in "abc"}
    rng = np.random.default_rng(1)

    def feed(robot: str, seq: int) -> None:
        scan = p.encode_scan(make_scan(seq, rng))
        core.add_scan(robot, scan, 0)
        alone[robot].add_scan(robot, scan, 0)

    for rounds in ([("a", 0), ("b", 0), ("c", 0)], [("a", 1), ("b", 1), ("c", 1), ("c", 2)]):
        for robot, seq in rounds:
            feed(robot, seq)
        calls = core.batches
        out = {e.robot: e for e in core.step(0)}
        for robot, e in out.items():
            (solo,) = alone[robot].step(0)
            np.testing.assert_allclose(e.states, solo.states, atol=TOLERANCE, rtol=0)
            np.testing.assert_allclose(e.actions, solo.actions, atol=TOLERANCE, rtol=0)
    # the last round: a and b (one new step each) in one call, c (two) in another
    assert core.batches - calls == 2 and (out["a"].batch_size, out["c"].batch_size) == (2, 1)
    assert out["c"].seqs == [0, 1, 2] and out["c"].skipped == 1 and out["a"].seqs == [0, 1]
    assert not np.allclose(out["a"].states, out["b"].states)


def test_expiry_and_disowning_start_from_an_empty_cache(bundle):
    core = BackboneCore(bundle, BackboneConfig(session_ttl_s=1.0))
    fresh = BackboneCore(bundle, BackboneConfig())
    rng = np.random.default_rng(2)
    for seq in range(3):
        core.add_scan("r", p.encode_scan(make_scan(seq, rng)), p.now_ns())
        (before,) = core.step(0)
    assert core.expire(p.now_ns() + int(2e9)) == ["r"] and "r" not in core.windows
    scan = p.encode_scan(make_scan(3, rng))
    core.add_scan("r", scan, p.now_ns())
    fresh.add_scan("r", scan, p.now_ns())
    (after,), (alone,) = core.step(0), fresh.step(0)
    assert after.step == 0 and after.session != before.session and after.seqs == [3]
    np.testing.assert_allclose(after.states, alone.states, atol=TOLERANCE, rtol=0)
    core.disown("r")
    assert "r" not in core.windows and core.not_mine == 1
    core.add_scan("r", p.encode_scan(make_scan(4, rng)), p.now_ns())
    (back,) = core.step(0)
    assert back.step == 0 and back.session != after.session


def test_a_reset_during_a_trunk_call_keeps_its_cache_out_of_the_new_session(bundle):
    class ResetWhileInTheTrunk:  # the real graph, with the robot reset in the middle of the call
        def __init__(self, graph):
            self.graph, self.spec = graph, graph.spec

        def run(self, *inputs):
            outputs = self.graph.run(*inputs)
            core.control("r", p.encode_control(p.Control("reset")))
            return outputs

    class Bundle:
        config, tokenizer, trunk_id = bundle.config, bundle.tokenizer, bundle.trunk_id
        trunk = ResetWhileInTheTrunk(bundle.trunk)

    core = BackboneCore(Bundle(), BackboneConfig())
    core.add_scan("r", p.encode_scan(make_scan(0, np.random.default_rng(3))), 0)
    (e,) = core.step(0)
    assert e.seqs == [0]  # the call's own embedding still goes out
    stream = core.windows["r"]
    assert stream.steps == 0 and stream.cache is None and stream.last_state is None


def test_predict_runs_a_window_from_an_empty_cache_as_the_stream_does(bundle):
    core = BackboneCore(bundle, BackboneConfig())
    warm_up(core)
    assert core.batches == 0 and not core.windows  # warming the step graph served no robot
    rng = np.random.default_rng(4)
    scans = [make_scan(i, rng, action=0.1 * i) for i in range(core.K)]
    streamed = []
    for s in scans:
        core.add_scan("r", p.encode_scan(s), 0)
        streamed.extend(core.step(0))
    request = p.PredictRequest(np.stack([s.ranges for s in scans]), np.stack([s.action for s in scans]))
    whole = core.predict(p.encode_predict_request(request))
    assert whole.step == core.K - 1 and whole.states.shape == (core.K, core.D) and whole.actions.shape[0] == core.K - 1
    np.testing.assert_allclose(whole.states[-2:], streamed[-1].states, atol=TOLERANCE, rtol=0)
    np.testing.assert_allclose(whole.actions[-1:], streamed[-1].actions, atol=TOLERANCE, rtol=0)
    odometry = HeadCore("odometry", bundle.heads["odometry"], "me")
    assert odometry.run([whole], [0])[0].steps == core.K - 1


@pytest.mark.timeout(120)
def test_a_robot_gets_actions_poses_and_maps_from_a_streaming_stack(streaming, tmp_path):
    stack = Stack(streaming[1], tmp_path)
    stack.start_all()
    try:
        fleet = stack.fleet([])
        try:
            d = Driver(fleet)
            d.scans(["solo"], 20)
            d.wait_outputs(["solo"])
            actions, poses = fleet.outputs("solo", "action"), fleet.outputs("solo", "pose")
            assert [a.seq for a in actions] == list(range(20))
            assert all(np.isfinite(a.action).all() for a in actions)
            assert poses[-1].seq == 19 and sum(q.steps for q in poses) == 19  # every step integrated once
            assert fleet.outputs("solo", "map")[-1].occupancy.max() <= 100
            embeddings = fleet.outputs("solo", "embedding")
            for before, after in zip(embeddings, embeddings[1:], strict=False):  # X(s_{t-1}) is the one sent
                if after.seqs[0] == before.seq:
                    np.testing.assert_array_equal(after.states[0], before.states[-1])
            assert post_predict(stack.url, d.sent["solo"][-4:]).status_code == 200
        finally:
            fleet.close()
    finally:
        codes = stack.stop_all()
    assert all(code == 0 for code in codes.values()), f"servers exited with {codes}"
