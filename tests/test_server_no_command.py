"""A robot that sends no command (an empty ``action``: commanded otherwise than the model acts, or
driven by something else) is served its embeddings: a model with the no-command token reads
those steps as the token, one without it as the action 0; a wrong action width is still refused
with the reason. A real exported bundle under ONNX Runtime."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from export_fixtures import small_model
from server_fixtures import make_scan

from export.bundle import load_bundle
from export.exporter import export_bundle
from server import protocol as p
from server.backbone import BackboneConfig, BackboneCore

pytestmark = pytest.mark.timeout(120)


def _core(tmp_path, none_token: bool):
    model = small_model(n_layer=1, action_none_token=none_token)
    if none_token:
        torch.nn.init.normal_(model.trunk.action_tokenizer.none)
    bundle = export_bundle(model, tmp_path / "bundle", verify=False)
    return model, BackboneCore(load_bundle(bundle, cache=False), BackboneConfig())


def _serve(core: BackboneCore, scans: list[p.Scan]) -> p.Embedding:
    for scan in scans:
        core.add_scan("r", p.encode_scan(scan), 0)
        newest = core.step(0)
    return newest[-1]


@torch.no_grad()
def _pytorch_states(model, scans: list[p.Scan], actions: np.ndarray) -> np.ndarray:
    """X(s_t) of the window as the trunk computes it in PyTorch, step t carrying ``actions[t]``."""
    k = model.cfg.context_steps
    tokens = torch.zeros(1, k, model.cfg.n_embd)
    tokens[0, : len(scans)] = model.state_tokenizer(torch.from_numpy(np.stack([s.ranges for s in scans])))
    window = torch.zeros(1, k, 1)
    window[0, : len(scans) - 1] = torch.from_numpy(actions[1:])
    return model.split(model.trunk(tokens, window))[0][0].numpy()


@pytest.mark.parametrize("none_token", [True, False])
def test_a_robot_without_commands_is_served_as_none_sent(tmp_path, none_token):
    model, core = _core(tmp_path, none_token)
    rng = np.random.default_rng(0)
    scans = [dataclasses.replace(make_scan(seq, rng), action=np.zeros(0, np.float32)) for seq in range(5)]
    served = _serve(core, scans)
    read_as = np.full((5, 1), np.nan if none_token else 0.0, np.float32)
    np.testing.assert_allclose(served.states[-1], _pytorch_states(model, scans, read_as)[4], atol=1e-4)
    steering = np.full((5, 1), 0.0, np.float32)
    differs = not np.allclose(served.states[-1], _pytorch_states(model, scans, steering)[4], atol=1e-3)
    assert differs == none_token  # with the token, no command is not "steering 0"


def test_an_action_of_another_width_is_refused_with_the_reason(tmp_path):
    _, core = _core(tmp_path, True)
    scan = dataclasses.replace(make_scan(0, np.random.default_rng(1)), action=np.zeros(2, np.float32))
    with pytest.raises(p.ProtocolError, match=r"2 values; the model expects 1 \(or none: empty\)"):
        core.add_scan("r", p.encode_scan(scan), 0)


@pytest.mark.parametrize("none_token", [True, False])
def test_a_predict_window_without_commands_is_read_as_scans_that_sent_none(tmp_path, none_token):
    """/predict's window says "none sent" as a NaN row, or with no action columns at all; either
    is served as scans with an empty action are."""
    _, core = _core(tmp_path, none_token)
    rng = np.random.default_rng(2)
    scans = [dataclasses.replace(make_scan(seq, rng), action=np.zeros(0, np.float32)) for seq in range(4)]
    served = _serve(core, scans)
    ranges = np.stack([s.ranges for s in scans])
    for actions in (np.full((4, 1), np.nan, np.float32), np.zeros((4, 0), np.float32)):
        whole = core.predict(p.encode_predict_request(p.PredictRequest(ranges, actions)))
        np.testing.assert_allclose(whole.states[-1], served.states[-1], atol=1e-4)


def test_a_predict_row_partly_nan_is_refused_with_the_reason(tmp_path):
    _, core = _core(tmp_path, True)
    rng = np.random.default_rng(3)
    ranges = np.stack([make_scan(seq, rng).ranges for seq in range(2)])
    actions = np.array([[0.0, 0.0], [0.1, np.nan]], np.float32)
    with pytest.raises(p.ProtocolError, match="finite, or a whole row NaN for none sent"):
        core.predict(p.encode_predict_request(p.PredictRequest(ranges, actions)))
    with pytest.raises(p.ProtocolError, match=r"2 values; need 1 \(or none: 0\)"):
        core.predict(p.encode_predict_request(p.PredictRequest(ranges, np.zeros((2, 2), np.float32))))
