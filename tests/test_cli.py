"""The `pact` command exists and lists each owning package's subcommands."""

import subprocess
import sys

import pytest


def test_pact_help_runs_and_is_fast_to_import():
    result = subprocess.run([sys.executable, "-m", "pact", "--help"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert "Usage" in result.stdout


# Runs a command's --help in this interpreter and prints which heavy packages it imported.
HEAVY_IMPORTS = """
import sys
from pact.cli import main
sys.argv = ["pact", *sys.argv[1:]]
try:
    main()
except SystemExit:
    pass
print(sorted(name for name in ("sim", "torch", "numba") if name in sys.modules))
"""


@pytest.mark.parametrize("command", ["backbone", "head policy", "monitor", "gateway"])
def test_serve_help_imports_neither_sim_torch_nor_numba(command):
    """A serving host installs only the `serve` extra: its commands must not need the training stack."""
    result = subprocess.run([sys.executable, "-c", HEAVY_IMPORTS, "serve", *command.split(), "--help"],
                            capture_output=True, text=True, timeout=60)  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().splitlines()[-1] == "[]"


def test_pact_help_loads_no_simulator_or_model_library():
    probe = (
        "import sys; from pact.cli import build_app; build_app(); "
        "print([m for m in ('numba', 'scipy', 'torch', 'onnxruntime') if m in sys.modules])"
    )
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"
