"""Head replicas (server/heads.py) without Zenoh: a late replica adopts the owner's poses, and a
head that fell behind answers only each robot's newest embedding."""

import numpy as np
import pytest
from server_fixtures import make_scan, small_bundle  # noqa: F401 - pytest fixture

from server import protocol as p
from server.backbone import BackboneConfig, BackboneCore
from server.heads import HeadCore, newest_per_robot


@pytest.fixture(scope="module")
def bundle(small_bundle):  # noqa: F811
    from export.bundle import load_bundle

    return load_bundle(small_bundle)


def embeddings_of(bundle, steps: int, seed: int = 3) -> list[p.Embedding]:
    core = BackboneCore(bundle, BackboneConfig())
    rng = np.random.default_rng(seed)
    out = []
    for seq in range(steps):
        core.add_scan("r", p.encode_scan(make_scan(seq, rng, action=0.05)), 0)
        out += core.step(0)
    return out


def test_a_late_replica_adopts_the_owners_pose_and_then_keeps_it_exactly(bundle):
    graph = bundle.heads["odometry"]
    owner, late = HeadCore("odometry", graph, "owner"), HeadCore("odometry", graph, "late")
    stream = embeddings_of(bundle, 3 * 8)
    poses = [owner.run([e], [p.now_ns()])[0] for e in stream]
    # The late one starts at step 12: its first window holds only the last K steps, from (0, 0, 0).
    late.run([stream[12]], [p.now_ns()])
    assert late.tracks["r"].pose != (poses[12].x, poses[12].y, poses[12].theta)
    late.run([stream[13]], [p.now_ns()])  # it is one step ahead of the pose it now hears
    assert late.adopt(poses[12])
    assert late.tracks["r"].pose == pytest.approx((poses[13].x, poses[13].y, poses[13].theta), abs=1e-6)
    for i in range(14, len(stream)):  # from here it integrates on its own, and stays equal
        (mine,) = late.run([stream[i]], [p.now_ns()])
        assert (mine.x, mine.y, mine.theta) == pytest.approx((poses[i].x, poses[i].y, poses[i].theta), abs=1e-5)


def test_a_pose_for_a_window_the_replica_has_not_seen_is_not_adopted(bundle):
    late = HeadCore("odometry", bundle.heads["odometry"], "late")
    out = p.PoseOut("r", 3, 0, "owner", {}, x=1.0, y=2.0, theta=0.5, delta=(0.0, 0.0, 0.0), steps=1)
    assert not late.adopt(out) and "r" not in late.tracks


def test_only_each_robots_newest_embedding_is_answered():
    def emb(robot: str, seq: int) -> p.Embedding:
        return p.Embedding(robot, seq, 0, 0, 0, [seq], np.zeros((1, 2), np.float32), np.zeros((0, 2), np.float32))

    drained = [emb("a", 5), emb("b", 9), emb("a", 6), emb("a", 0)]  # a restarted: 0 came last
    assert newest_per_robot(drained) == {1, 3}


def test_a_backlog_is_run_in_bounded_calls_with_the_same_result(bundle):
    from server.heads import MAX_GRAPH_BATCH

    core = HeadCore("policy", bundle.heads["policy"], "me")
    rows = np.random.default_rng(4).normal(size=(2 * MAX_GRAPH_BATCH + 5, bundle.config.n_embd)).astype(np.float32)
    assert np.allclose(core.call(rows), core.graph(rows), atol=1e-6)
