"""The bundle loader: what the server sees. Bad bundles fail at load with a message naming the
file and the reason; good ones give callables with the spec's names and shapes."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from export_fixtures import lively, small_model

from export.bundle import BundleError, load_bundle, onnx_opsets
from export.exporter import export_bundle, export_graph
from export.modules import graph_modules
from export.spec import graph_specs
from model.configuration_pact import preset
from model.modeling_pact import PactModel


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> tuple[object, Path]:
    model = small_model()
    return model, export_bundle(model, tmp_path_factory.mktemp("export") / "bundle", verify=False)


@pytest.fixture
def bundle_dir(exported, tmp_path) -> Path:
    """A private copy to damage."""
    return Path(shutil.copytree(exported[1], tmp_path / "bundle", ignore=shutil.ignore_patterns(".ort_cache")))


def _edit_manifest(bundle: Path, change) -> None:
    path = bundle / "manifest.json"
    manifest = json.loads(path.read_text())
    change(manifest)
    path.write_text(json.dumps(manifest))


def test_loaded_graphs_have_spec_shapes_and_agree_with_each_other(exported):
    model, path = exported
    bundle = load_bundle(path, cache=False)
    cfg = bundle.config
    assert cfg == model.cfg
    k, d, a = cfg.context_steps, cfg.n_embd, cfg.action_input_dim
    rng = np.random.default_rng(0)
    scans = rng.uniform(0.1, 9.0, (3 * k, cfg.scan.num_beams)).astype(np.float32)
    scans[0, :10] = [np.inf, -np.inf, np.nan, 0.0, 11.0, np.inf, np.nan, 1.0, 2.0, 3.0]
    tokens = bundle.tokenizer(scans)
    assert tokens.shape == (3 * k, d) and tokens.dtype == np.float32 and np.isfinite(tokens).all()
    embeddings = bundle.trunk(tokens.reshape(3, k, d), np.zeros((3, k, a), np.float32))
    assert embeddings.shape == (3, 2 * k, d)
    s_t, s_prev, a_prev = embeddings[:, -2], embeddings[:, -4], embeddings[:, -3]
    assert bundle.heads["policy"](s_t).shape == (3, a)
    assert bundle.heads["odometry"](s_prev, a_prev, s_t).shape == (3, 3)
    assert bundle.heads["mapping"](s_t).shape == (3, cfg.map_size, cfg.map_size)


def test_binned_policy_graph_acts_with_the_same_angle_as_torch(tmp_path):
    torch.manual_seed(0)
    model = lively(PactModel(preset("small", policy_bins=27)))
    bundle = load_bundle(export_bundle(model, tmp_path / "bundle", heads=["policy"], verify=False), cache=False)
    states = np.random.default_rng(0).normal(size=(64, model.cfg.n_embd)).astype(np.float32)
    action = bundle.heads["policy"](states)
    with torch.no_grad():
        expected = model.heads["policy"](torch.from_numpy(states)).numpy()
    assert action.shape == (64, 1)
    np.testing.assert_array_equal(action, expected)  # an angle from the 27, not a regression
    assert len(np.unique(action)) > 1 and set(np.unique(action)) <= set(model.heads["policy"].bin_values.tolist())


def test_polar_mapping_graph_exports_verified_and_draws_the_same_map_as_torch(tmp_path):
    torch.manual_seed(0)
    model = lively(PactModel(preset("small", mapping_decoder="polar")))
    out = export_bundle(model, tmp_path / "bundle", heads=["mapping"])  # verify: ParityError if any graph is off
    bundle = load_bundle(out, cache=False)
    assert bundle.config.mapping_decoder == "polar"
    states = np.random.default_rng(0).normal(size=(16, model.cfg.n_embd)).astype(np.float32)
    logits = bundle.heads["mapping"](states)
    with torch.no_grad():
        expected = model.heads["mapping"](torch.from_numpy(states)).numpy()
    assert logits.shape == (16, 64, 64)
    np.testing.assert_allclose(logits, expected, atol=1e-4, rtol=0)
    assert logits.std() > 0.1  # the drawn ranges vary, so the comparison is not of constants
    ops = {node.op_type for node in onnx.load(out / "mapping.onnx").graph.node}
    assert "Gather" in ops and "Atan" not in ops  # the cells' bins are constants, not computed at run time


def test_a_head_worker_loads_only_its_head(exported):
    bundle = load_bundle(exported[1], graphs=["policy"], cache=False)
    assert list(bundle.graphs) == ["policy"]
    with pytest.raises(KeyError, match="not loaded"):
        bundle.heads["mapping"]
    with pytest.raises(BundleError, match="tokenizer.*not loaded"):
        _ = bundle.tokenizer


def test_wrong_input_shape_is_a_clear_value_error(exported):
    bundle = load_bundle(exported[1], graphs=["trunk"], cache=False)
    k, d, a = bundle.config.context_steps, bundle.config.n_embd, bundle.config.action_input_dim
    with pytest.raises(ValueError, match=rf"state_tokens.*\[B, {k}, {d}\].*\[2, {k + 1}, {d}\]"):
        bundle.trunk(np.zeros((2, k + 1, d)), np.zeros((2, k + 1, a)))
    with pytest.raises(ValueError, match="takes 2 inputs"):
        bundle.trunk(np.zeros((2, k, d)))


def test_hash_mismatch_is_rejected(bundle_dir):
    path = bundle_dir / "trunk.onnx"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size, one flipped byte inside the weights
    path.write_bytes(bytes(data))
    with pytest.raises(BundleError, match=r"trunk\.onnx sha256 .* does not match"):
        load_bundle(bundle_dir, cache=False)


def test_truncated_file_is_rejected(bundle_dir):
    path = bundle_dir / "tokenizer.onnx"
    path.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(BundleError, match=r"tokenizer\.onnx is 1000 bytes.*truncated"):
        load_bundle(bundle_dir, cache=False)


def test_missing_file_and_missing_manifest_are_rejected(bundle_dir):
    (bundle_dir / "mapping.onnx").unlink()
    load_bundle(bundle_dir, graphs=["policy"], cache=False)  # a policy worker does not care
    with pytest.raises(BundleError, match=r"mapping\.onnx is missing"):
        load_bundle(bundle_dir, cache=False)
    (bundle_dir / "manifest.json").unlink()
    with pytest.raises(BundleError, match="manifest.json not found"):
        load_bundle(bundle_dir, cache=False)
    with pytest.raises(BundleError, match="bundle directory not found"):
        load_bundle(bundle_dir / "nope")


def test_manifest_with_unsupported_opset_is_rejected(bundle_dir):
    _edit_manifest(bundle_dir, lambda m: m.update(opset=11))
    with pytest.raises(BundleError, match="opset 11.*supports opsets 17"):
        load_bundle(bundle_dir, cache=False)


def test_graph_file_with_a_different_opset_than_the_manifest_is_rejected(exported, bundle_dir):
    """A graph re-exported at opset 18 and re-hashed into the manifest still fails: the loader
    reads the opset from inside the file."""
    model, _ = exported
    spec = graph_specs(model.cfg)["policy"]
    export_graph(graph_modules(model)["policy"], spec, bundle_dir / spec.file, opset=18)
    from export.exporter import _graph_entry

    _edit_manifest(bundle_dir, lambda m: m["graphs"].update(policy=_graph_entry(spec, bundle_dir / spec.file)))
    with pytest.raises(BundleError, match=r"policy\.onnx declares opset 18, the manifest says 17"):
        load_bundle(bundle_dir, graphs=["policy"], cache=False)


def test_config_that_disagrees_with_the_graphs_is_rejected(bundle_dir):
    _edit_manifest(bundle_dir, lambda m: m.update(n_embd=64))
    with pytest.raises(BundleError, match=r"\(K, D, A\)"):
        load_bundle(bundle_dir, cache=False)


def test_graph_whose_shapes_do_not_match_the_config_is_rejected(exported, bundle_dir):
    """The manifest says K+2 consistently everywhere, but the trunk file holds a K window."""
    k, d = exported[0].cfg.context_steps, exported[0].cfg.n_embd

    def grow_window(m):
        m["config"]["context_steps"] = m["context_steps"] = k + 2
        for entry in m["graphs"].values():
            for t in entry["inputs"] + entry["outputs"]:
                if t["name"] in ("state_tokens", "actions", "embeddings"):
                    t["shape"][1] = (k + 2) * (2 if t["name"] == "embeddings" else 1)

    _edit_manifest(bundle_dir, grow_window)
    load_bundle(bundle_dir, graphs=["policy"], cache=False)
    with pytest.raises(BundleError, match=rf"trunk\.onnx: state_tokens has shape \['B', {k}, {d}\], expected"):
        load_bundle(bundle_dir, graphs=["trunk"], cache=False)


def test_corrupt_manifest_is_rejected(bundle_dir):
    (bundle_dir / "manifest.json").write_text('{"format": "pact-bundle", ')
    with pytest.raises(BundleError, match="not valid JSON"):
        load_bundle(bundle_dir, cache=False)
    (bundle_dir / "manifest.json").write_text('{"format": "something-else"}')
    with pytest.raises(BundleError, match="not a pact-bundle manifest"):
        load_bundle(bundle_dir, cache=False)


def test_optimized_graph_is_cached_and_a_damaged_cache_is_rebuilt(bundle_dir):
    first = load_bundle(bundle_dir, graphs=["trunk"])
    cached = list((bundle_dir / ".ort_cache").glob("trunk.*.onnx"))
    assert len(cached) == 1
    cfg = first.config
    x = np.random.default_rng(0).standard_normal((2, cfg.context_steps, cfg.n_embd)).astype(np.float32)
    a = np.zeros((2, cfg.context_steps, cfg.action_input_dim), np.float32)
    expected = first.trunk(x, a)
    np.testing.assert_allclose(load_bundle(bundle_dir, graphs=["trunk"]).trunk(x, a), expected, atol=1e-6)
    cached[0].write_bytes(b"not an onnx model")
    np.testing.assert_allclose(load_bundle(bundle_dir, graphs=["trunk"]).trunk(x, a), expected, atol=1e-6)
    assert cached[0].stat().st_size > 1000  # rewritten


def test_bundle_that_cannot_hold_a_cache_caches_elsewhere(bundle_dir, tmp_path, monkeypatch):
    """When .ort_cache cannot be created in the bundle (read-only mount; here a file in the way,
    since tests may run as root), optimized graphs go to $PACT_ORT_CACHE."""
    monkeypatch.setenv("PACT_ORT_CACHE", str(tmp_path / "cache"))
    (bundle_dir / ".ort_cache").write_text("in the way")
    load_bundle(bundle_dir, graphs=["policy"])
    assert list((tmp_path / "cache").glob("policy.*.onnx"))


def test_opset_reader_agrees_with_onnx(exported):
    path = exported[1] / "trunk.onnx"
    expected = {o.domain or "ai.onnx": o.version for o in onnx.load(str(path)).opset_import}
    assert onnx_opsets(path.read_bytes()) == expected
    with pytest.raises(ValueError):
        onnx_opsets(path.read_bytes()[:-7])


def test_loader_never_imports_torch():
    code = "import sys, export.bundle; assert 'torch' not in sys.modules, 'torch imported'"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr


def test_malformed_graph_entries_are_rejected(bundle_dir):
    _edit_manifest(bundle_dir, lambda m: m.update(graphs=["tokenizer.onnx"]))
    with pytest.raises(BundleError, match="'graphs' must map"):
        load_bundle(bundle_dir, cache=False)


def test_graph_entry_without_a_hash_is_rejected(bundle_dir):
    _edit_manifest(bundle_dir, lambda m: m["graphs"]["policy"].pop("sha256"))
    with pytest.raises(BundleError, match="policy.onnx lacks its bytes or sha256"):
        load_bundle(bundle_dir, graphs=["policy"], cache=False)


def test_a_bundle_exported_with_the_odometry_heads_old_graph_name_loads(bundle_dir):
    """Bundles from before the rename name the odometry graph "localization" in their manifest."""
    _edit_manifest(bundle_dir, lambda m: m["graphs"].__setitem__("localization", m["graphs"].pop("odometry")))
    bundle = load_bundle(bundle_dir, graphs=["odometry"], cache=False)
    d = bundle.config.n_embd
    assert bundle.heads["odometry"](*(np.zeros((2, d), np.float32),) * 3).shape == (2, 3)
