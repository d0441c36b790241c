"""A short real load test: export a 1-layer paper model, start the services, drive 2 robots
for a few seconds and check the JSON the command writes (fields and their consistency).

The budget is set impossibly tight (10 microseconds) so that ``--check`` must fail and every
answered scan must count as a deadline miss; the JSON is still written."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent


@pytest.mark.timeout(280)
def test_short_load_test_writes_the_promised_json(tmp_path):
    out = tmp_path / "latency.json"
    cmd = [sys.executable, "loadtests/latency.py", "--layers", "1", "--robots", "2", "--duration", "3",
           "--warmup", "1", "--json", str(out), "--check", "--budget-ms", "0.01"]  # fmt: skip
    done = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=260)
    assert done.returncode == 1, done.stdout[-3000:] + done.stderr[-3000:]
    assert "FAIL: the budget of 0.01 ms was missed" in done.stderr
    r = json.loads(out.read_text())
    assert (r["layers"], r["robots"], r["rate_hz"]) == (1, 2, 13.0)
    assert r["budget_ms"] == 0.01
    assert set(r["e2e_ms"]) >= {"p50", "p95", "p99", "max"}
    assert 0 < r["e2e_ms"]["p50"] <= r["e2e_ms"]["p95"] <= r["e2e_ms"]["p99"] <= r["e2e_ms"]["max"]
    sent = r["messages"]["sent"]
    assert sent >= 2 * 13 * 3 * 0.8  # two robots, 13 Hz, 3 measured seconds
    assert r["deadline_misses"] == sent  # every action was later than 10 us, or lost
    assert 0 < r["messages"]["received"] <= sent
    assert r["late"] + r["lost"] == sent and r["lost"] == sent - r["messages"]["received"]
    assert r["stages_ms"] and all(s["p50"] is not None for s in r["stages_ms"].values())
    assert r["gemm_peak"]["gflops"] > 0 and r["gflop_per_step"]["serving_step"] > 0
    assert r["backbone_cpu_cores"] > 0
    floor = r["compute_floor"]  # timed in-process before the services started
    # The robots take only actions (the default --outputs): the floor counts the heads that then
    # run (odometry integrates always; mapping is computed only for a subscriber).
    assert r["outputs"] == ["action"]
    assert floor["robots"] == 2 and set(floor["heads_ms"]) == {"policy", "odometry"}
    parts = floor["tokenize_ms"] + floor["trunk_ms"] + sum(floor["heads_ms"].values())
    assert floor["core_ms_per_period"] == pytest.approx(parts, abs=0.01)
    assert floor["cores_busy"] == pytest.approx(floor["core_ms_per_period"] / floor["period_ms"], abs=1e-3)
    assert floor["period_ms"] == pytest.approx(1000 / 13, abs=1e-3) and floor["one_robot_ms"] > 0
    per_step = r["cpu_per_robot_step_ms"]  # served CPU beside the floor's, per robot-step
    served = sum(c for name, c in r["cpu_cores"].items() if name != "loadgen") * 1000 / (2 * 13)
    assert per_step["served_ms"] == pytest.approx(served, rel=0.01) and per_step["floor_ms"] > 0
    assert per_step["ratio"] == pytest.approx(per_step["served_ms"] / per_step["floor_ms"], rel=0.01)


def test_a_sensor_preset_sets_the_robots_scans_rate_and_deadline():
    """--sensor: the pool holds that scanner's beams (raycast at the car's pose), the robots send
    at its rate and the deadline is its period; --rate still overrides the rate."""
    from loadtests.latency import parse_args
    from loadtests.traffic import scan_pool
    from sim.scanners import scanner

    args = parse_args(["--sensor", "hokuyo-utm30lx"])
    assert (args.rate, args.budget_ms) == (40.0, 25.0)
    assert parse_args(["--sensor", "rplidar-a1", "--rate", "10"]).budget_ms == 100.0
    layout = scanner("hokuyo-utm30lx").layout()
    pool = scan_pool(trajectories=1, steps=3, layout=layout)
    assert pool.ranges.shape == (1, 3, 1081) and pool.layout == layout
    assert np.isfinite(pool.ranges).any() and (pool.ranges[np.isfinite(pool.ranges)] <= 30.0).all()
