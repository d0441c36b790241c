"""Helpers for the export tests: models whose outputs are large enough to make parity mean something."""

from __future__ import annotations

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


def small_model(seed: int = 0) -> PactModel:
    torch.manual_seed(seed)
    return lively(PactModel(preset("small")), seed)


def paper_model(n_layer: int = 24, seed: int = 0) -> PactModel:
    torch.manual_seed(seed)
    return PactModel(preset("paper", n_layer=n_layer)).eval()
