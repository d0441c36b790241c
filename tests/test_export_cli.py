"""`pact export` end to end: a checkpoint on disk in, a verified bundle out; bad input fails clearly."""

from __future__ import annotations

import json
import subprocess
import sys

from export_fixtures import small_model

from export.bundle import load_bundle
from model.checkpoint import save_checkpoint


def _pact(*args: str, timeout: int = 180) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pact", *args], capture_output=True, text=True, timeout=timeout)


def test_export_checkpoint_to_bundle_then_inspect_and_detect_damage(tmp_path):
    run = save_checkpoint(tmp_path / "run", small_model(), {"val_action_mae": 0.031, "epoch": 3})
    out = tmp_path / "bundle"
    result = _pact("export", "--checkpoint", str(run), "--out", str(out), "--heads", "policy,odometry")
    assert result.returncode == 0, result.stderr
    assert "trunk" in result.stdout and "policy" in result.stdout
    manifest = json.loads((out / "manifest.json").read_text())
    assert sorted(manifest["graphs"]) == ["odometry", "policy", "tokenizer", "trunk"]
    assert manifest["metrics"] == {"val_action_mae": 0.031, "epoch": 3}
    assert all(c["max_abs_diff"] <= 1e-4 for c in manifest["verification"]["cases"])
    assert load_bundle(out, cache=False).config == small_model().cfg

    assert _pact("export", "inspect", str(out)).returncode == 0
    (out / "policy.onnx").write_bytes((out / "policy.onnx").read_bytes()[:-10])
    damaged = _pact("export", "inspect", str(out))
    assert damaged.returncode == 1 and "policy.onnx" in damaged.stderr and "truncated" in damaged.stderr


def test_export_missing_checkpoint_fails_with_a_message_and_writes_nothing(tmp_path):
    result = _pact("export", "--checkpoint", str(tmp_path / "nope"), "--out", str(tmp_path / "bundle"))
    assert result.returncode == 1
    assert "checkpoint directory not found" in result.stderr
    assert not (tmp_path / "bundle").exists()


def test_bench_prints_a_latency_table():
    result = _pact("export", "bench", "--preset", "small", "--layers", "1", "--batches", "1", "--repeats", "1")
    assert result.returncode == 0, result.stderr
    for word in ("tokenizer", "trunk", "policy", "odometry", "mapping", "torch eager", "ORT fp32"):
        assert word in result.stdout


def test_killed_export_leaves_the_old_bundle_whole(tmp_path):
    """SIGKILL an export while it writes its staging directory: the target is still the
    previous bundle, complete and valid, never a half one."""
    import signal
    import time

    from export.exporter import export_bundle

    run = save_checkpoint(tmp_path / "run", small_model(), {})
    out = export_bundle(small_model(), tmp_path / "bundle", heads=["policy"], verify=False)
    before = (out / "manifest.json").read_text()
    proc = subprocess.Popen(
        [sys.executable, "-m", "pact", "export", "--checkpoint", str(run), "--out", str(out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 120
    while not list(tmp_path.glob(".bundle.tmp-*")) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL, "the export finished before it could be killed"
    assert (out / "manifest.json").read_text() == before
    assert sorted(load_bundle(out, cache=False).graphs) == ["policy", "tokenizer", "trunk"]
