"""Checkpoints: a run directory with ``config.json``, ``model.safetensors`` and ``metrics.json``.

Writes are atomic (temporary file + rename), so a killed trainer leaves the previous checkpoint
readable rather than a half-written one that loads as valid.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from model.configuration_pact import ConfigError, PactConfig, current_name
from model.modeling_pact import PactModel, PolarMappingHead

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
METRICS_FILE = "metrics.json"


class CheckpointError(RuntimeError):
    """A run directory that does not hold a loadable checkpoint; the message says what is wrong."""


@contextlib.contextmanager
def atomic_path(path: Path) -> Iterator[str]:
    """Yield a temporary path beside ``path``; on success it replaces ``path`` in one rename,
    on failure it is removed. Readers see the old file or the whole new one, never half."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; a checkpoint is read by other users' servers
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: Path, data: bytes) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def save_checkpoint(run_dir: str | Path, model: PactModel, metrics: dict[str, Any] | None = None) -> Path:
    """Save ``model`` (config + weights) and ``metrics`` into ``run_dir``; returns the directory."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    with atomic_path(run_dir / WEIGHTS_FILE) as tmp:
        save_file(tensors, tmp, metadata={"format": "pact", "preset": model.cfg.preset})
    atomic_write_bytes(run_dir / CONFIG_FILE, (json.dumps(model.cfg.to_dict(), indent=2) + "\n").encode())
    atomic_write_bytes(run_dir / METRICS_FILE, (json.dumps(metrics or {}, indent=2) + "\n").encode())
    return run_dir


# Parameters added after checkpoints were saved, which such a checkpoint gets at their starting
# values: the scan's own cells in a polar mapping head that reads the scan (modeling_pact).
ADDED_PARAMETERS = {
    "heads.mapping.cell_hit_logit": PolarMappingHead.init_cell_logit,
    "heads.mapping.cell_free_logit": -PolarMappingHead.init_cell_logit,
}


def load_checkpoint(run_dir: str | Path) -> tuple[PactModel, dict[str, Any]]:
    """Load a run directory into an eval-mode PactModel and its metrics, or raise CheckpointError."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise CheckpointError(f"checkpoint directory not found: {run_dir}")
    try:
        cfg = PactConfig.load(run_dir / CONFIG_FILE)
    except ConfigError as err:
        raise CheckpointError(f"bad checkpoint config in {run_dir}: {err}") from None
    weights = run_dir / WEIGHTS_FILE
    if not weights.is_file():
        raise CheckpointError(f"checkpoint weights not found: {weights}")
    try:
        state = {current_name(k): v for k, v in load_file(weights).items()}
    except (SafetensorError, OSError, ValueError) as err:
        raise CheckpointError(f"checkpoint weights {weights} are unreadable: {err}") from None
    model = PactModel(cfg)
    expected = model.state_dict()
    for name, value in ADDED_PARAMETERS.items():  # a checkpoint saved before they existed
        if name in expected and name not in state:
            state[name] = torch.full_like(expected[name], value)
    try:
        model.load_state_dict(state)
    except RuntimeError as err:
        raise CheckpointError(f"checkpoint weights {weights} do not match its config: {err}") from None
    metrics_path = run_dir / METRICS_FILE
    metrics = json.loads(metrics_path.read_text()) if metrics_path.is_file() else {}
    return model.eval(), metrics


def save_torch_state(path: Path, state: dict[str, Any]) -> None:
    """Atomically save a training state (optimizer, scheduler, RNG) for resuming."""
    with atomic_path(path) as tmp:
        torch.save(state, tmp)
