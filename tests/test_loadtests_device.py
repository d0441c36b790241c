"""loadtests/device_latency.py on this CPU (the GPU modes need a CUDA device; a session with a
device machine runs them there): every graph is timed in every mode, outputs agree with the
model's own, and the summary adds up the parts it names."""

from __future__ import annotations

import json

import numpy as np
import torch

from export.modules import graph_modules
from export.verify import random_inputs
from loadtests.device_latency import device_call, main, modes_for
from model.configuration_pact import preset
from model.modeling_pact import PactModel


def test_a_device_call_returns_what_the_module_returns():
    model = PactModel(preset("paper", n_layer=1, dropout=0.0)).eval()
    args = random_inputs(model.cfg, 2, np.random.default_rng(0))["trunk"]
    with torch.inference_mode():
        expected = graph_modules(model)["trunk"](*map(torch.from_numpy, args)).numpy()
    np.testing.assert_allclose(device_call(graph_modules(model)["trunk"], args, "cpu", "eager")(), expected, atol=1e-5)
    bf16 = device_call(graph_modules(model)["trunk"], args, "cpu", "eager-bf16")()
    assert bf16.dtype == np.float32 and np.abs(bf16 - expected).max() < 0.25  # bf16 rounding, not another graph
    assert model.trunk.blocks[0].attn.qkv.weight.dtype == torch.float32  # each mode converts its own copy


def test_the_script_times_every_graph_and_sums_one_scan(tmp_path):
    out = tmp_path / "device.json"
    assert main(["--device", "cpu", "--layers", "1", "--batches", "1", "--repeats", "2", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    modes = modes_for("cpu")
    assert modes == ["eager", "eager-bf16"] and report["device"] == "cpu"
    rows = {r["graph"]: r for r in report["rows"]}
    assert set(rows) == {"tokenizer", "trunk", "policy", "odometry", "mapping"}
    assert all(r[m] > 0 for r in rows.values() for m in modes)
    heads = max(rows[h]["eager"] for h in ("policy", "odometry", "mapping"))
    one_scan = rows["tokenizer"]["eager"] + rows["trunk"]["eager"] + heads
    assert abs(report["summary"]["modes"]["eager"]["one_scan_ms_L1"] - one_scan) < 1e-2
