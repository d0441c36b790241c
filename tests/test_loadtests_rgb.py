"""`loadtests/latency.py --modality rgb`: the pre-rendered frame pool, and (slow: ~30 s here,
the lidar twin in test_loadtests_latency covers the shared harness) a real run of a tiny
rgb/discrete bundle served by the real processes, two robots publishing PNG frames."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from rgb_fixtures import SIZE, rgb_bundle, rgb_model_bundle  # noqa: F401 - fixtures

REPO = Path(__file__).resolve().parent.parent


def test_the_frame_pool_holds_model_sized_frames_and_expert_actions():
    from loadtests.traffic import image_pool
    from server import protocol as p

    pool = image_pool(trajectories=2, steps=6, seed=1, size=SIZE)
    assert pool.steps == 6 and pool.actions.shape == (2, 6) and set(pool.actions.ravel()) <= {0, 1, 2, 3}
    image = p.Image(0, 1, pool.encoding, SIZE, SIZE, pool.frames[1][4], None)
    assert p.decode_pixels(image, SIZE, SIZE).shape == (SIZE, SIZE, 3)
    frames, actions = pool.robot_stream(1, 4)  # trajectory 1 from step 4, wrapping around
    assert frames[0] == pool.frames[1][4] and frames[2] == pool.frames[1][0] and actions[0] == pool.actions[1, 4]


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_rgb_load_test_serves_frames_and_writes_its_json(rgb_bundle, tmp_path):  # noqa: F811
    out = tmp_path / "rgb.json"
    cmd = [sys.executable, "loadtests/latency.py", "--modality", "rgb", "--bundle", str(rgb_bundle), "--robots", "2",
           "--duration", "2", "--warmup", "0.5", "--pool-steps", "30", "--json", str(out)]  # fmt: skip
    done = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=220)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    r = json.loads(out.read_text())
    assert (r["modality"], r["robots"], r["preset"]) == ("rgb", 2, "tiny-rgb-test")
    sent = r["messages"]["sent"]
    assert sent >= 2 * 13 * 2 * 0.8 and 0 < r["messages"]["received"] <= sent
    assert r["e2e_ms"]["p50"] > 0 and r["stages_ms"]["tokenize"]["p50"] is not None
    assert r["gflop_per_step"]["tokenizer_one_scan"] > 0 and r["backbone_cpu_cores"] > 0


def test_the_baseline_is_lidar_only():
    done = subprocess.run(
        [sys.executable, "loadtests/latency.py", "--modality", "rgb", "--baseline"],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 2 and "LaserScans only" in done.stderr
