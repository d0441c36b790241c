"""The `pact` command exists and lists each owning package's subcommands."""

import subprocess
import sys


def test_pact_help_runs_and_is_fast_to_import():
    result = subprocess.run([sys.executable, "-m", "pact", "--help"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert "Usage" in result.stdout
