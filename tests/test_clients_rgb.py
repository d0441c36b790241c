"""The Habitat-style RGB agent closed loop through the real serving stack (backbone, heads and
monitor as processes, Zenoh on loopback, a tiny random rgb/discrete bundle): every frame it
renders gets a discrete action that it applies, and its report is consistent; `pact robot
habitat` does the same from the command line and fails clearly without a server."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from rgb_fixtures import SIZE, rgb_bundle, rgb_model_bundle  # noqa: F401 - fixtures

from clients.habitat import HabitatAgent
from clients.stack import peer_options, serving
from sim.habitat.agent import ACTIONS
from sim.habitat.simulator import HabitatSim
from sim.simulator import load_map

pytestmark = pytest.mark.timeout(180)
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def stack_port(rgb_bundle, tmp_path_factory):  # noqa: F811
    with serving(rgb_bundle, tmp_path_factory.mktemp("rgb-clients"), image_size=SIZE) as (_, port):
        yield port


def test_the_agent_applies_served_actions_closed_loop(stack_port):
    seen: list[tuple[int, bool]] = []
    with HabitatAgent(options=peer_options(stack_port), max_steps=12, seed=3) as agent:
        assert agent.sim.camera.height == SIZE  # asked the backbone for its model's image size
        report = agent.run(2, on_step=lambda seq, _ms, late: seen.append((seq, late)))
    m = report.metrics()
    assert m["episodes"] == 2 and m["no_reply"] == 0 and not any(late for _, late in seen)
    assert m["steps"] == len(seen) == sum(r["steps"] for r in m["per_episode"])
    assert [seq for seq, _ in seen] == list(range(m["steps"]))
    assert m["e2e_ms"]["n"] == m["steps"] and m["e2e_ms"]["p50"] > 0
    for r in m["per_episode"]:
        assert r["end"] in ("goal", "stopped", "max_steps") and 1 <= r["steps"] <= 12
        assert r["steps"] == 12 if r["end"] == "max_steps" else r["steps"] <= 12
        assert 0.0 <= r["spl"] <= 1.0 and r["shortest_path_length"] > 0
    assert 0.0 <= m["success_rate"] <= 1.0 and len(ACTIONS) == 4
    # Poses and maps came back for the frames, and the first pose of each episode is its true start.
    assert m["odometry_ate_m"] is not None and m["map_mse"] is not None
    for episode in report.episodes:
        first = episode.start_seq
        assert episode.odometry[first][:2] == pytest.approx(tuple(episode.truth[first][:2]), abs=1e-4)
    # Episode i is HabitatSim(seed=3 + i)'s start and goal: the in-process evaluation's deployments.
    occupancy = load_map("procedural", 0)
    for i, row in enumerate(m["per_episode"]):
        sim = HabitatSim(occupancy, image_size=SIZE, seed=3 + i)
        assert row["seed"] == 3 + i and row["start"] == pytest.approx(sim.reset().tolist(), abs=1e-3)
        assert row["goal"] == pytest.approx(sim.goal.tolist(), abs=1e-3)


def pact(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "pact", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )


def test_pact_robot_habitat_prints_its_metrics_and_writes_a_report(stack_port, tmp_path):
    connect = f"tcp/127.0.0.1:{stack_port}"
    done = pact(
        "robot", "habitat", "--episodes", "1", "--max-steps", "8", "--connect", connect, "--report", str(tmp_path)
    )
    assert done.returncode == 0, done.stderr
    written = json.loads((tmp_path / "agent.json").read_text())
    assert written["episodes"] == 1 and written["steps"] >= 1 and written["no_reply"] == 0
    assert written["settings"]["max_steps"] == 8
    printed = json.loads(done.stdout[done.stdout.index("{") : done.stdout.rindex("}") + 1])
    assert printed == {k: v for k, v in written.items() if k != "settings"}
    for png in ("episodes.png", "local_maps.png"):
        assert (tmp_path / png).read_bytes()[:4] == b"\x89PNG"


def test_pact_robot_habitat_without_a_server_fails_clearly():
    nowhere = ["--connect", "tcp/127.0.0.1:9", "--episodes", "1"]
    done = pact("robot", "habitat", *nowhere, "--image-size", str(SIZE), "--timeout", "0.3")
    assert done.returncode == 1 and "no action arrived" in done.stderr
    done = pact("robot", "habitat", "--encoding", "gif", *nowhere, "--image-size", str(SIZE))
    assert done.returncode == 2 and "encoding" in done.stderr
