"""Helpers for the export tests: models whose outputs are large enough to make parity mean something."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from torch import nn

from model.configuration_pact import preset
from model.modeling_pact import PactModel


def lively(model: PactModel, seed: int = 0) -> PactModel:
    """Re-initialise every layer with PyTorch's default (fan-in) init.

    PactModel's own init (std 0.02) makes tokens ~1e-4, so a 1e-4 tolerance would pass almost
    anything; with fan-in init the tokenizer, trunk and heads produce O(1) outputs.
    """
    torch.manual_seed(seed)
    for module in model.modules():
        if isinstance(module, nn.Linear | nn.ConvTranspose2d | nn.Conv2d | nn.LayerNorm):
            module.reset_parameters()
    return model.eval()


def small_model(seed: int = 0, **overrides) -> PactModel:
    torch.manual_seed(seed)
    return lively(PactModel(preset("small", **overrides)), seed)


def paper_model(n_layer: int = 24, seed: int = 0) -> PactModel:
    torch.manual_seed(seed)
    return PactModel(preset("paper", n_layer=n_layer)).eval()


# AOTInductor compiles the bf16 variant with the system's g++ (a system package, not a Python
# one); on a machine without it the bf16 tests say so and skip, the int8 ones still run.
HAS_CXX = shutil.which("g++") is not None
needs_cxx = pytest.mark.skipif(not HAS_CXX, reason="no g++ on PATH: AOTInductor cannot compile the bf16 variant")


@pytest.fixture(scope="session")
def variant_bundle(tmp_path_factory):
    """A small bundle holding the optional variants (int8, and bf16 where g++ exists), shared by
    the export and server tests because the bf16 compile takes ~30 s."""
    from export.exporter import export_bundle

    path = tmp_path_factory.mktemp("variants") / "bundle"
    return export_bundle(small_model(), path, int8=True, bf16=HAS_CXX, verify=False)


def graph_inputs_and_recorded_parity(bundle_dir: Path, graph: str) -> list[tuple[str, list]]:
    """``graph``'s (input name, shape) pairs from the bundle's manifest, after asserting that its
    parity check ran on recorded inputs and held to 1e-3."""
    manifest = json.loads((bundle_dir / "manifest.json").read_text())
    cases = [c for c in manifest["verification"]["cases"] if c["graph"] == graph]
    assert {c["inputs"] for c in cases} >= {"recorded"} and all(c["max_abs_diff"] < 1e-3 for c in cases)
    return [(i["name"], i["shape"]) for i in manifest["graphs"][graph]["inputs"]]
