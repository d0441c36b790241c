"""Data-parallel training under torchrun (2 processes, gloo) matches one process."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from model_ddp_worker import gradients, settings
from model_fixtures import record, tiny_config
from safetensors.torch import load_file

from model.training import train


@pytest.mark.slow  # 13 s on a lightly loaded 2-core machine, ~60 s on a busy one
@pytest.mark.timeout(240)
def test_two_process_ddp_matches_single_process(tmp_path):
    data = str(record(tmp_path / "ds", episodes=20, max_steps=40))
    tests = Path(__file__).parent
    env = {**os.environ, "PYTHONPATH": f"{tests.parent}{os.pathsep}{tests}", "GLOO_SOCKET_IFNAME": "lo"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(tests / "model_ddp_worker.py"), data, str(tmp_path)]  # fmt: skip
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=200)
    assert done.returncode == 0, done.stderr[-3000:]

    ddp, single = torch.load(tmp_path / "grads_ddp.pt"), gradients(data)
    assert ddp.keys() == single.keys()
    for name in single:
        # float32 sums in another order: agree to 1e-3 of the gradient's own size
        assert (ddp[name] - single[name]).norm() <= 1e-3 * single[name].norm() + 1e-7, name

    one = train(settings(data, str(tmp_path / "single_run")), tiny_config())
    a, b = load_file(one / "model.safetensors"), load_file(tmp_path / "ddp_run" / "model.safetensors")
    for name in a:  # Adam turns float noise on ~0 gradients into lr-sized steps on a few elements
        assert (a[name] - b[name]).norm() <= 1e-3 * a[name].norm() + 1e-6, name
