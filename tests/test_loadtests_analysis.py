"""The load test's arithmetic: latency/miss accounting, the capacity search, FLOP counting."""

from __future__ import annotations

import pytest

from clients.client import Reply
from clients.stats import summarize_ms
from loadtests.analysis import analyze, stage_gaps
from loadtests.measure import capacity_search, meets_budget
from loadtests.traffic import RobotLog
from server import protocol

MS = 1_000_000


def reply(seq: int, sent: int, latency_ms: float, stamps: dict[str, int] | None = None) -> Reply:
    message = protocol.ActionOut(robot="r", seq=seq, stamp_ns=sent, replica="x", stamps=stamps or {}, action=None)
    return Reply("action", seq, message, sent + int(latency_ms * MS))


def test_summarize_ms_percentiles_and_empty():
    s = summarize_ms(range(1, 101))
    assert (s["p50"], s["p99"], s["max"], s["n"]) == (50.5, 99.01, 100.0, 100)
    assert summarize_ms([])["p99"] is None and summarize_ms([])["n"] == 0


def test_analyze_counts_late_lost_and_skips_warmup():
    start = 10_000 * MS
    log = RobotLog("r")
    # 1 s of warm-up (seq 0, at t=0.5 s, not counted), then seq 1..4 in the measured second.
    times = {
        0: start + 500 * MS,
        1: start + 1100 * MS,
        2: start + 1200 * MS,
        3: start + 1300 * MS,
        4: start + 1400 * MS,
    }
    log.sent_ns = times
    log.replies = {
        0: reply(0, times[0], 500.0),
        1: reply(1, times[1], 5.0),
        2: reply(2, times[2], 7.0),
        3: reply(3, times[3], 90.0),  # late
    }  # 4 is lost
    r = analyze([log], start, warmup_s=1.0, duration_s=2.0, budget_ms=76.9)
    assert r["messages"] == {"sent": 4, "received": 3}
    assert (r["late"], r["lost"], r["deadline_misses"]) == (1, 1, 2)
    assert r["e2e_ms"]["max"] == 90.0 and r["e2e_ms"]["n"] == 3
    assert r["rate_hz_per_robot"]["mean"] == 2.0  # two answers in time over the measured second
    assert not meets_budget(r, 76.9)


def test_stage_gaps_follow_the_stamps_in_time_order():
    sent = 1_000 * MS
    gaps = stage_gaps(sent, {"b": sent + 3 * MS, "a": sent + 1 * MS}, sent + 10 * MS)
    assert gaps == {"a": 1.0, "b": 2.0, "deliver": 7.0}


def test_capacity_search_finds_the_largest_passing_count():
    true_capacity = 27
    tried = []

    def run(n: int) -> dict:
        tried.append(n)
        ok = n <= true_capacity
        return {"robots": n, "e2e_ms": {"p99": 10.0 if ok else 200.0}, "deadline_misses": 0 if ok else 5}

    cap, trials = capacity_search(run, 76.9, start=4, max_robots=64)
    assert true_capacity - cap <= max(1, cap // 10) and cap <= true_capacity
    assert tried[:4] == [4, 8, 16, 32] and len(trials) == len(tried) <= 8


def test_capacity_search_stops_at_max_robots():
    def run(n: int) -> dict:
        return {"robots": n, "e2e_ms": {"p99": 1.0}, "deadline_misses": 0}

    assert capacity_search(run, 76.9, start=4, max_robots=20)[0] == 20


def test_step_flops_match_the_hand_count_for_the_paper_preset():
    from loadtests.flops import step_flops
    from model.configuration_pact import preset

    cfg = preset("paper", n_layer=24)
    f = step_flops(cfg)
    d, t, n = cfg.n_embd, 2 * cfg.context_steps, cfg.scan.num_beams
    pointnet = 2 * n * (2 * 64 + 64 * 128 + 128 * 1024) + 2 * (1024 * 256 + 256 * 128)
    assert f.tokenizer_one_scan * 1e9 == pytest.approx(pointnet, rel=1e-6)
    per_layer = 2 * t * 12 * d * d + 2 * 2 * t * t * d  # projections + MLP, then QK^T and AV
    actions = cfg.context_steps * 2 * (1 * d + d * d)
    assert f.trunk_window * 1e9 == pytest.approx(24 * per_layer + actions, rel=1e-3)
    assert f.baseline(cfg.context_steps) > 6 * f.serving  # the whole point of the server design
    streaming = step_flops(preset("paper", n_layer=24, trunk="streaming"))  # two tokens against a 2K - 1 cache
    per_layer = 2 * 2 * 12 * d * d + 2 * 2 * 2 * t * d
    assert streaming.trunk_window * 1e9 == pytest.approx(24 * per_layer + 2 * (d + d * d), rel=2e-2)


def test_gemm_peak_is_measured():
    from loadtests.flops import gemm_peak_gflops

    assert gemm_peak_gflops(threads=1, n=256, seconds=0.2) > 1.0
