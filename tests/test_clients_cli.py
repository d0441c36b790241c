"""`pact robot sim|replay`: registered, documented, and bad input ends with a clear message."""

from __future__ import annotations

import subprocess
import sys


def pact(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pact", *args], capture_output=True, text=True, timeout=120)


def test_robot_commands_are_registered():
    done = pact("robot", "--help")
    assert done.returncode == 0 and "sim" in done.stdout and "replay" in done.stdout


def test_bad_robot_id_is_refused_clearly():
    done = pact("robot", "sim", "--robot-id", "no/slashes", "--duration", "1", "--connect", "tcp/127.0.0.1:9")
    assert done.returncode == 2
    assert "cannot start the robot" in done.stderr and "robot id" in done.stderr


def test_replay_of_a_missing_dataset_is_refused_clearly(tmp_path):
    done = pact("robot", "replay", str(tmp_path / "nothing"), "--connect", "tcp/127.0.0.1:9")
    assert done.returncode == 2 and "cannot replay" in done.stderr


def test_sim_without_a_server_says_so_and_fails():
    done = pact("robot", "sim", "--duration", "1", "--connect", "tcp/127.0.0.1:9")
    assert done.returncode == 1 and "no action arrived" in done.stderr
