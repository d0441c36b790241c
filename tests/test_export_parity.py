"""Every exported graph matches PyTorch eager within 1e-4 (fp32), and a bundle that does not is never written."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from export_fixtures import lively, paper_model, small_model

from export.bundle import load_bundle
from export.exporter import ExportError, export_bundle
from export.spec import ALL_GRAPHS
from export.verify import BATCHES, TOLERANCE, ParityError, box_room_scans, check_parity, driven_poses
from model.configuration_pact import preset
from model.modeling_pact import PactModel


def _assert_full_parity(model, bundle_dir):
    results = check_parity(model, load_bundle(bundle_dir, cache=False), seed=1)
    covered = {(r.graph, r.case, r.batch) for r in results}
    assert covered == {(g, c, b) for g in ALL_GRAPHS for c in ("random", "realistic") for b in BATCHES}
    bad = [r for r in results if not r.ok]
    assert not bad, bad
    assert max(r.max_abs_diff for r in results) <= TOLERANCE
    return results


def test_small_model_every_graph_matches_pytorch(tmp_path):
    model = small_model()
    out = export_bundle(model, tmp_path / "bundle", metrics={"val_loss": 0.25})
    results = _assert_full_parity(model, out)
    # The check is meaningful: outputs are O(0.1..1), not the ~1e-4 of a std-0.02 init.
    assert min(r.scale for r in results if r.graph in ("tokenizer", "trunk", "mapping")) > 0.05
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["metrics"] == {"val_loss": 0.25}
    assert len(manifest["verification"]["cases"]) == len(results)


@pytest.mark.timeout(120)
def test_random_paper_preset_24_layers_every_graph_matches_pytorch(tmp_path):
    model = paper_model(n_layer=24)
    out = export_bundle(model, tmp_path / "paper24", verify=False)  # checked here instead, once
    _assert_full_parity(model, out)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["preset"] == "paper" and manifest["config"]["n_layer"] == 24
    assert (manifest["context_steps"], manifest["n_embd"], manifest["action_dim"]) == (16, 128, 1)


def test_realistic_scans_contain_every_kind_of_invalid_return():
    model = small_model()
    rng = np.random.default_rng(0)
    poses, _ = driven_poses(64, rng)
    scans = box_room_scans(model.cfg, poses, rng)
    assert np.isposinf(scans).any() and np.isneginf(scans).any() and np.isnan(scans).any()
    finite = scans[np.isfinite(scans)]
    assert 0 < finite.min() and finite.max() <= model.cfg.scan.range_max + 0.1
    # ...and the tokenizer turns them into finite tokens in both runtimes.
    tokens = model.state_tokenizer(torch.from_numpy(scans)).detach().numpy()
    assert np.isfinite(tokens).all()


class _TraceOnlyHook:
    """A forward hook that changes the eager output but not the traced graph: the kind of
    Python-side behaviour a tracer silently drops, which verification exists to catch."""

    def __call__(self, module, inputs, output):
        return output if torch.jit.is_tracing() else output + 1e-3


def test_failed_verification_writes_nothing(tmp_path):
    model = small_model()
    model.heads["policy"].register_forward_hook(_TraceOnlyHook())
    target = tmp_path / "bundle"
    with pytest.raises(ParityError, match="policy"):
        export_bundle(model, target, heads=["policy"])
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []  # no temporary directory left behind either


def test_failed_verification_keeps_the_previous_bundle(tmp_path):
    target = tmp_path / "bundle"
    export_bundle(small_model(), target, heads=["policy"])
    before = (target / "manifest.json").read_text()
    model = small_model(seed=1)
    model.trunk.register_forward_hook(_TraceOnlyHook())
    with pytest.raises(ParityError, match="trunk"):
        export_bundle(model, target, heads=["policy"])
    assert (target / "manifest.json").read_text() == before
    load_bundle(target, cache=False)


def test_reexport_replaces_a_bundle_but_never_a_foreign_directory(tmp_path):
    target = tmp_path / "bundle"
    export_bundle(small_model(), target, heads=["policy"], verify=False)
    export_bundle(small_model(), target, heads=["mapping"], verify=False)
    assert sorted(json.loads((target / "manifest.json").read_text())["graphs"]) == ["mapping", "tokenizer", "trunk"]
    assert not (target / "policy.onnx").exists()
    foreign = tmp_path / "notes"
    foreign.mkdir()
    (foreign / "keep.txt").write_text("mine")
    with pytest.raises(ExportError, match="not a bundle"):
        export_bundle(small_model(), foreign, verify=False)
    assert (foreign / "keep.txt").read_text() == "mine"


def test_unknown_head_is_rejected(tmp_path):
    with pytest.raises(ExportError, match="unknown head"):
        export_bundle(small_model(), tmp_path / "b", heads=["dynamics"])
    assert not (tmp_path / "b").exists()


@pytest.mark.slow
def test_bev_pair_tokenizer_and_discrete_actions_export_and_match(tmp_path):
    """The spec follows the config: a bev_pair tokenizer draws its images inside the graph, so it
    takes scan pairs [B, 2, beams]; a discrete policy returns [B, num_discrete_actions] logits;
    and both still match PyTorch."""
    torch.manual_seed(0)
    cfg = preset("small", lidar_tokenizer="bev_pair", bev_size=32, resnet_base_width=8, action="discrete")
    model = lively(PactModel(cfg))
    out = export_bundle(model, tmp_path / "bev", verify=False)  # checked below, once
    bundle = load_bundle(out, cache=False)
    assert bundle.tokenizer.spec.inputs[0].shape == ("B", 2, cfg.scan.num_beams)
    assert bundle.heads["policy"].spec.outputs[0].shape == ("B", cfg.num_discrete_actions)
    assert all(r.ok for r in check_parity(model, bundle, seed=2))


@pytest.mark.parametrize("trunk", ["window", "streaming"])
def test_no_command_token_exports_and_a_nan_action_reads_as_it(tmp_path, trunk):
    """A model with the no-command token (``action_none_token``) matches PyTorch on windows where
    some steps sent no command (NaN; the verification's own cases hold some), and in the exported
    trunk a NaN action is the token, not the action 0 a model without it reads."""
    model = small_model(action_none_token=True, trunk=trunk)
    torch.nn.init.normal_(model.trunk.action_tokenizer.none)
    out = export_bundle(model, tmp_path / "bundle", verify=False)
    bundle = load_bundle(out, cache=False)
    assert all(r.ok for r in check_parity(model, bundle, seed=3))
    if trunk == "window":
        k, d = model.cfg.context_steps, model.cfg.n_embd
        tokens = np.random.default_rng(0).normal(size=(1, k, d)).astype(np.float32)
        none, zero = np.zeros((1, k, 1), np.float32), np.zeros((1, k, 1), np.float32)
        none[0, 0] = np.nan
        with torch.no_grad():
            expected = model.trunk(torch.from_numpy(tokens), torch.from_numpy(none)).numpy()
        served = bundle.trunk(tokens, none)
        np.testing.assert_allclose(served, expected, atol=TOLERANCE)
        assert np.isfinite(served).all()
        assert not np.allclose(served[0, 2:], bundle.trunk(tokens, zero)[0, 2:], atol=1e-3)


def _record(tmp_path, steps: int):
    out = tmp_path / f"ds{steps}"
    args = ["record", "--map", "procedural", "--episodes", "1", "--out", str(out), "--max-steps", str(steps)]
    result = subprocess.run(
        [sys.executable, "-m", "pact", "sim", *args],  # default 30 m goal: not reached in these few steps
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    return out


def test_parity_on_recorded_scans_from_the_simulator(tmp_path):
    model = small_model()
    data = _record(tmp_path, steps=max(BATCHES) + model.cfg.context_steps + 2)
    out = export_bundle(model, tmp_path / "bundle", data=data)
    verification = json.loads((out / "manifest.json").read_text())["verification"]
    assert verification["recorded"] == {"dataset": str(data), "episode": "ep_000000"}
    recorded = [c for c in verification["cases"] if c["inputs"] == "recorded"]
    assert {(c["graph"], c["batch"]) for c in recorded} == {(g, b) for g in ALL_GRAPHS for b in BATCHES}
    assert all(c["max_abs_diff"] <= TOLERANCE for c in recorded)

    # The paper preset's K = 16 needs more steps than this episode has: refused before writing.
    with pytest.raises(ExportError, match="no episode with"):
        export_bundle(PactModel(preset("paper", n_layer=1)), tmp_path / "paper", data=data)
    assert not (tmp_path / "paper").exists()
