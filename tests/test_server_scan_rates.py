"""A robot whose scanner runs at a rate the model was not trained at is served and told so once
(``untrained_rate``), on a real exported bundle whose manifest names its trained rate."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest
from server_fixtures import make_scan, small_bundle  # noqa: F401 - pytest fixture

from server import protocol as p
from server.backbone import BackboneConfig, BackboneCore, BackboneIntake
from server.ownership import Members
from server.scan_rates import MIN_INTERVALS, RateCheck, trained_rates

MS = 1_000_000


def stamped(seq: int, period_ms: float, rng) -> bytes:
    return p.encode_scan(replace(make_scan(seq, rng), stamp_ns=1 + int(seq * period_ms * MS)))


@pytest.fixture(scope="module")
def bundle_at_13_hz(small_bundle, tmp_path_factory):  # noqa: F811
    """The test bundle, its manifest saying it was trained on a 13 Hz scanner."""
    from export.bundle import load_bundle

    path = tmp_path_factory.mktemp("b") / "bundle"
    shutil.copytree(small_bundle, path)
    manifest = json.loads((path / "manifest.json").read_text())
    manifest["metrics"] = {"data": {"sensors": [{"sensor": {}, "scan_rate_hz": 13.0}]}}
    (path / "manifest.json").write_text(json.dumps(manifest))
    return load_bundle(path)


def test_the_trained_rates_come_from_the_manifest():
    assert trained_rates({"metrics": {"data": {"sensors": [{"scan_rate_hz": 13.0}, {"scan_rate_hz": 5.5}]}}}) == (
        5.5,
        13.0,
    )
    assert trained_rates({"metrics": {}}) == ()
    # A rate only a frozen finetune's head learned from (model/default's randomized mapping stage).
    head_only = [{"scan_rate_hz": 13.0}, {"scan_rate_hz": 40.0, "backbone": False}]
    assert trained_rates({"metrics": {"data": {"sensors": head_only}}}) == (13.0,)


def test_a_rate_is_judged_once_known_and_warned_once_per_session():
    check = RateCheck((13.0,))
    fast = [check.observe("fast", seq, seq * 25 * MS) for seq in range(MIN_INTERVALS + 5)]
    assert fast[:MIN_INTERVALS] == [None] * MIN_INTERVALS  # not judged on a few intervals
    warnings = [w for w in fast if w is not None]
    assert len(warnings) == 1 and warnings[0].code == "untrained_rate" and "40.0 Hz" in warnings[0].reason
    near = [check.observe("near", seq, seq * 70 * MS) for seq in range(20)]  # 14.3 Hz: within 30 % of 13
    assert near == [None] * 20
    again = [check.observe("fast", seq, 10**12 + seq * 25 * MS) for seq in range(MIN_INTERVALS + 1)]
    assert sum(w is not None for w in again) == 1  # it restarted counting: a new session, judged afresh
    assert all(RateCheck(()).observe("r", s, s * 25 * MS) is None for s in range(20))  # no rates: no judgement


def test_a_40_hz_robot_is_served_and_told_once_while_a_13_hz_one_is_not(bundle_at_13_hz):
    core = BackboneCore(bundle_at_13_hz, BackboneConfig())
    intake = BackboneIntake(core, Members("bb", serving_from_ns=0))
    rng = np.random.default_rng(4)
    replies = {robot: [] for robot in ("fast", "usual")}
    for seq in range(20):
        for robot, period in (("fast", 25.0), ("usual", 1000 / 13)):
            replies[robot].append(intake.take("scan", robot, stamped(seq, period, rng), p.now_ns()))
        core.step(0)
    told = [e for e in replies["fast"] if e is not None]
    assert len(told) == 1 and told[0].code == "untrained_rate" and told[0].source == "backbone"
    assert replies["usual"] == [None] * 20 and core.rejected == {}  # a warning is not a rejection
    assert core.windows["fast"].seqs[-1] == 19  # every one of its scans was served
