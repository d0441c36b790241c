"""The opt-in int8 variant: measured at export, recorded in the manifest, loaded on request,
checked like every other file."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from export_fixtures import small_model

from export.bundle import BundleError, load_bundle
from export.exporter import export_bundle
from export.optimize import INT8_MIN_COSINE, cosine_rows


@pytest.fixture(scope="module")
def int8_bundle(tmp_path_factory):
    model = small_model()
    return model, export_bundle(model, tmp_path_factory.mktemp("int8") / "bundle", int8=True, verify=False)


def test_int8_variant_is_measured_and_close_to_fp32(int8_bundle):
    _, path = int8_bundle
    variant = json.loads((path / "manifest.json").read_text())["variants"]["int8"]
    assert sorted(variant["graphs"]) == ["tokenizer", "trunk"]
    accuracy = variant["accuracy_vs_fp32"]
    assert accuracy["embedding_cos_min"] >= INT8_MIN_COSINE
    assert {"action_mae", "ate_vs_fp32_m", "token_cos_min"} <= set(accuracy)

    fp32, int8 = load_bundle(path, cache=False), load_bundle(path, cache=False, variant="int8")
    assert int8.variant == "int8" and int8.graphs["trunk"].path.name == "trunk.int8.onnx"
    assert int8.heads["policy"].path.name == "policy.onnx"  # heads stay fp32
    cfg = fp32.config
    scans = np.random.default_rng(0).uniform(0.2, 9.0, (cfg.context_steps, cfg.scan.num_beams)).astype(np.float32)
    actions = np.zeros((1, cfg.context_steps, cfg.action_input_dim), np.float32)
    outputs = [b.trunk(b.tokenizer(scans)[None], actions)[0] for b in (fp32, int8)]
    assert cosine_rows(*outputs).min() > INT8_MIN_COSINE
    assert np.abs(outputs[0] - outputs[1]).max() > 1e-6  # it really is a different graph


def test_int8_file_is_checked_and_missing_variant_is_explained(int8_bundle, tmp_path):
    _, path = int8_bundle
    copy = shutil.copytree(path, tmp_path / "bundle", ignore=shutil.ignore_patterns(".ort_cache"))
    target = copy / "trunk.int8.onnx"
    data = bytearray(target.read_bytes())
    data[-100] ^= 0x01
    target.write_bytes(bytes(data))
    load_bundle(copy, cache=False)  # fp32 serving does not read it
    with pytest.raises(BundleError, match=r"trunk\.int8\.onnx sha256"):
        load_bundle(copy, cache=False, variant="int8")
    plain = export_bundle(small_model(), tmp_path / "plain", heads=["policy"], verify=False)
    with pytest.raises(BundleError, match="no int8 tokenizer.*--int8"):
        load_bundle(plain, variant="int8")
    with pytest.raises(BundleError, match="unknown variant"):
        load_bundle(plain, variant="fp16")
