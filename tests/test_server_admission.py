"""Per-robot rate accounting (server/admission.py) and the backbone's per-robot bound on pending
scans: what keeps a flooding robot's cost its own."""

import numpy as np
import pytest
from server_fixtures import make_scan, small_bundle  # noqa: F401 - pytest fixture

from server import protocol as p
from server.admission import Admission, TokenBucket
from server.backbone import BackboneConfig, BackboneCore

S = 1_000_000_000


def test_a_bucket_allows_its_burst_then_its_rate():
    bucket = TokenBucket(rate=10.0, burst=3.0)
    t = 5 * S
    assert [bucket.take(t) for _ in range(4)] == [True, True, True, False]
    assert bucket.take(t + S // 10) and not bucket.take(t + S // 10)  # one token per 100 ms
    assert sum(bucket.take(t + S // 10 + i * S // 40) for i in range(1, 41)) == 10  # 1 s at 40 Hz: 10 pass


def test_admission_is_per_robot_forgets_idle_ones_and_zero_means_no_limit():
    gate = Admission(rate_hz=2.0, burst=2.0, idle_s=10.0)
    t = 5 * S
    assert [gate.admit("flood", t) for _ in range(5)] == [True, True, False, False, False]
    assert gate.admit("calm", t)  # another robot has its own bucket
    gate.forget_idle(t + 11 * S)
    assert gate.buckets == {}
    assert all(Admission(rate_hz=0.0, burst=0.0).admit("any", t) for _ in range(1000))


def test_pending_scans_are_bounded_per_robot(small_bundle):  # noqa: F811
    from export.bundle import load_bundle

    core = BackboneCore(load_bundle(small_bundle, graphs=["tokenizer", "trunk"]), BackboneConfig())
    rng = np.random.default_rng(0)
    for seq in range(3 * core.K):  # a robot far ahead of the tokenizer
        core.add_scan("flood", p.encode_scan(make_scan(seq, rng)), 0)
    core.add_scan("calm", p.encode_scan(make_scan(0, rng)), 0)
    assert len(core.pending["flood"]) == core.K and core.windows["flood"].dropped == 2 * core.K
    assert [ps.scan.seq for ps in core.pending["flood"]] == list(range(2 * core.K, 3 * core.K))  # the newest
    calm, flood = sorted(core.step(0), key=lambda e: e.robot)
    assert flood.seq == 3 * core.K - 1 and calm.seq == 0


def test_the_rate_limit_is_validated():
    with pytest.raises(ValueError, match="max_rate_hz"):
        BackboneConfig(max_rate_hz=-1)
