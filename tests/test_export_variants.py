"""The opt-in tokenizer/trunk variants (ONNX int8, AOTInductor bf16): measured at export,
recorded in the manifest, loaded on request, checked like every other file."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from export_fixtures import needs_cxx, small_model, variant_bundle  # noqa: F401 - pytest fixture

from export.bundle import BundleError, load_bundle
from export.exporter import export_bundle
from export.optimize import VARIANT_MIN_COSINE, cosine_rows
from export.spec import variant_file


@pytest.mark.parametrize("variant", ["int8", pytest.param("bf16", marks=needs_cxx)])
def test_variant_is_measured_and_close_to_fp32(variant_bundle, variant):  # noqa: F811
    recorded = json.loads((variant_bundle / "manifest.json").read_text())["variants"][variant]
    assert sorted(recorded["graphs"]) == ["tokenizer", "trunk"]
    accuracy = recorded["accuracy_vs_fp32"]
    assert accuracy["embedding_cos_min"] >= VARIANT_MIN_COSINE
    assert {"action_mae", "ate_vs_fp32_m", "token_cos_min"} <= set(accuracy)

    fp32, other = load_bundle(variant_bundle, cache=False), load_bundle(variant_bundle, cache=False, variant=variant)
    assert other.variant == variant and other.graphs["trunk"].path.name == variant_file("trunk", variant)
    assert other.heads["policy"].path.name == "policy.onnx"  # heads stay fp32
    cfg = fp32.config
    scans = np.random.default_rng(0).uniform(0.2, 9.0, (cfg.context_steps, cfg.scan.num_beams)).astype(np.float32)
    scans[:, ::5] = np.inf  # no return: data, not an error (REP 117)
    actions = np.zeros((1, cfg.context_steps, cfg.action_input_dim), np.float32)
    outputs = [b.trunk(b.tokenizer(scans)[None], actions)[0] for b in (fp32, other)]
    assert cosine_rows(*outputs).min() > VARIANT_MIN_COSINE
    assert np.abs(outputs[0] - outputs[1]).max() > 1e-6  # it really is a different graph
    for batch in (1, 3):  # the batch dimension stays dynamic
        tokens = np.zeros((batch, cfg.context_steps, cfg.n_embd), np.float32)
        assert other.trunk(tokens, actions.repeat(batch, 0)).shape[0] == batch
    with pytest.raises(ValueError, match="input 'observation' must have shape"):
        other.tokenizer(scans[:, :10])


@pytest.mark.parametrize("variant", ["int8", pytest.param("bf16", marks=needs_cxx)])
def test_variant_file_is_checked_and_missing_variant_is_explained(variant_bundle, variant, tmp_path):  # noqa: F811
    copy = shutil.copytree(variant_bundle, tmp_path / "bundle", ignore=shutil.ignore_patterns(".ort_cache"))
    target = copy / variant_file("trunk", variant)
    data = bytearray(target.read_bytes())
    data[-100] ^= 0x01
    target.write_bytes(bytes(data))
    load_bundle(copy, cache=False)  # fp32 serving does not read it
    with pytest.raises(BundleError, match=rf"{variant_file('trunk', variant)} sha256"):
        load_bundle(copy, cache=False, variant=variant)
    plain = export_bundle(small_model(), tmp_path / "plain", heads=["policy"], verify=False)
    with pytest.raises(BundleError, match=f"no {variant} tokenizer.*--{variant}"):
        load_bundle(plain, variant=variant)
    with pytest.raises(BundleError, match="unknown variant"):
        load_bundle(plain, variant="fp16")


@needs_cxx
def test_bf16_compiled_for_another_machine_is_refused_before_loading(variant_bundle, tmp_path):  # noqa: F811
    copy = shutil.copytree(variant_bundle, tmp_path / "bundle", ignore=shutil.ignore_patterns(".ort_cache"))
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["variants"]["bf16"]["compiled_for"]["cpu_isa"] = "neon"
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match=r"compiled for another machine: cpu_isa 'neon'.*--bf16"):
        load_bundle(copy, cache=False, variant="bf16")
    load_bundle(copy, cache=False, variant="int8")  # the other variants are unaffected


@needs_cxx
def test_loading_bf16_says_when_this_cpu_would_emulate_it(variant_bundle, caplog):  # noqa: F811
    from export.compiled import native_bf16, warn_if_emulated

    native = native_bf16()
    recorded = json.loads((variant_bundle / "manifest.json").read_text())["variants"]["bf16"]
    assert recorded["native_bf16"] == native  # written at export, on this machine
    warn_if_emulated.cache_clear()
    with caplog.at_level("WARNING", logger="pact.export"):
        load_bundle(variant_bundle, cache=False, variant="bf16")
        load_bundle(variant_bundle, cache=False, variant="bf16")
    warnings = [r.getMessage() for r in caplog.records if "runs emulated" in r.getMessage()]
    assert len(warnings) == (1 if native is False else 0)  # once per process, and only where it is true
