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
    result = _pact("export", "--checkpoint", str(run), "--out", str(out), "--heads", "policy,localization")
    assert result.returncode == 0, result.stderr
    assert "trunk" in result.stdout and "policy" in result.stdout
    manifest = json.loads((out / "manifest.json").read_text())
    assert sorted(manifest["graphs"]) == ["localization", "policy", "tokenizer", "trunk"]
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
    for word in ("tokenizer", "trunk", "policy", "localization", "mapping", "torch eager", "ORT fp32"):
        assert word in result.stdout
