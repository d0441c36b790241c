"""A scan-pair or bev_pair model (its tokenizer reads s_{t-1} with s_t) exports, verifies and is served: the
backbone keeps each robot's previous scan, so a served robot gets what PactPolicy computes
in-process from the same scans, over real Zenoh and a real ONNX Runtime."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from export_fixtures import small_model
from model_fixtures import record
from server_fixtures import drive_stack, make_scan

from export.bundle import load_bundle
from export.exporter import export_bundle
from model.inference import PactPolicy
from model.modeling_pact import PactModel
from model.observations import tokenizer_inputs
from server import protocol as p
from server.backbone import BackboneConfig, BackboneCore

pytestmark = pytest.mark.timeout(180)


PAIRED = {  # each tokenizer that reads (s_{t-1}, s_t), small enough to export in seconds
    "scan_pair": {"lidar_tokenizer": "scan_pair"},
    "bev_pair": {"lidar_tokenizer": "bev_pair", "bev_size": 32, "bev_extent_m": 20.0, "resnet_base_width": 8},
}


@pytest.fixture(scope="module", params=list(PAIRED))
def model(request) -> PactModel:
    """One layer, every weight O(1) (He init for the pair tokenizer), so parity means something."""
    return small_model(n_layer=1, tokenizer_init="he", **PAIRED[request.param])


@pytest.fixture(scope="module")
def bundle_dir(model, tmp_path_factory) -> Path:
    data = record(tmp_path_factory.mktemp("data") / "ds", episodes=4, max_steps=60)
    return export_bundle(model, tmp_path_factory.mktemp("bundle") / "pairs", data=data)  # raises on parity


@torch.no_grad()
def _tokens(model: PactModel, scans: np.ndarray) -> np.ndarray:
    """The PyTorch tokens of one trajectory's scans, paired as training pairs them."""
    return model.state_tokenizer(torch.from_numpy(tokenizer_inputs(scans, scan_pairs=True))).numpy()


def test_the_bundle_takes_pairs_and_a_robot_still_sends_one_scan(bundle_dir):
    manifest = json.loads((bundle_dir / "manifest.json").read_text())
    assert manifest["graphs"]["tokenizer"]["inputs"][0]["shape"] == ["B", 2, 720]
    assert manifest["observation_shape"] == [720] and manifest["config"]["lidar_tokenizer"] in PAIRED
    cases = manifest["verification"]["cases"]
    recorded = [c for c in cases if c["graph"] == "tokenizer" and c["inputs"] == "recorded"]
    assert recorded and all(c["max_abs_diff"] < 1e-4 < c["max_abs_output"] for c in recorded)


def test_the_backbone_pairs_each_robots_scans_across_the_window_and_a_reset(model, bundle_dir):
    core = BackboneCore(load_bundle(bundle_dir), BackboneConfig())
    rng, k = np.random.default_rng(0), model.cfg.context_steps
    sent = {robot: [make_scan(seq, rng) for seq in range(k + 3)] for robot in ("a", "b")}
    for seq in range(k + 3):  # interleaved, as two robots' scans arrive
        for robot in ("a", "b"):
            core.add_scan(robot, p.encode_scan(sent[robot][seq]), 0)
        core.step(0)
    for robot in ("a", "b"):  # the window's oldest token still reads the scan before it
        want = _tokens(model, np.stack([s.ranges for s in sent[robot]]))[-k:]
        np.testing.assert_allclose(core.windows[robot].tokens, want, atol=1e-4)

    restart = dataclasses.replace(make_scan(k + 3, rng), reset_pose=(1.0, 2.0, 0.0))
    core.add_scan("a", p.encode_scan(restart), 0)
    core.step(0)
    window = core.windows["a"]
    assert window.length == 1  # a new trajectory: its first scan is paired with itself
    np.testing.assert_allclose(window.tokens[0], _tokens(model, restart.ranges[None])[0], atol=1e-4)

    scans = sent["b"][-k:]
    request = p.PredictRequest(np.stack([s.ranges for s in scans]), np.stack([s.action for s in scans]))
    whole = core.predict(p.encode_predict_request(request))  # a window alone: its first scan with itself
    with torch.no_grad():
        tokens = torch.from_numpy(_tokens(model, request.ranges))[None]
        actions = torch.zeros(1, k, model.cfg.action_input_dim)
        actions[0, :-1] = torch.from_numpy(request.actions[1:])
        states = model.split(model.trunk(tokens, actions))[0][0].numpy()
    np.testing.assert_allclose(whole.states, states, atol=1e-4)


def test_a_served_robot_gets_the_actions_pact_policy_computes_in_process(model, bundle_dir, tmp_path):
    steps = model.cfg.context_steps + 4  # past a full window, so pairs roll with it
    sent, outputs = drive_stack(bundle_dir, tmp_path, "pairbot", steps, "action", seed=3)
    served = {seq: a.action for seq, a in outputs.items()}
    policy = PactPolicy(model, heads=("policy",))
    for scan in sent:
        want = policy.step(scan.ranges, applied=scan.action).action
        np.testing.assert_allclose(served[scan.seq], want, atol=1e-4, err_msg=f"seq {scan.seq}")
    assert not math.isclose(float(served[0][0]), float(served[steps - 1][0]))  # the actions are not constant
