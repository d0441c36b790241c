"""Shared pieces of the rgb (Habitat-style) serving tests: a tiny random rgb/discrete model
exported to a bundle, camera frames, and a test robot fleet that publishes images."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from server_fixtures import RobotFleet

from server import protocol as p

# Tiny on purpose: export, parity and serving of it take seconds. 32x32 frames, ResNet-18
# widths 8-64, one 32-wide layer, K = 4, the four Habitat actions.
TINY_RGB = {
    "observation": "rgb",
    "action": "discrete",
    "num_discrete_actions": 4,
    "image_size": 32,
    "resnet_base_width": 8,
    "n_embd": 32,
    "n_head": 2,
    "n_layer": 1,
    "context_steps": 4,
    "preset": "tiny-rgb-test",
}
SIZE = TINY_RGB["image_size"]


@pytest.fixture(scope="session")
def rgb_model_bundle(tmp_path_factory):
    """(the PyTorch model in eval mode, its bundle directory), exported with export's own parity check."""
    import torch

    from export.exporter import export_bundle
    from model.configuration_pact import PactConfig
    from model.modeling_pact import PactModel

    torch.manual_seed(0)
    model = PactModel(PactConfig(**TINY_RGB))
    path = export_bundle(model, tmp_path_factory.mktemp("rgb-bundle") / "tiny-rgb")
    return model.eval(), path


@pytest.fixture(scope="session")
def rgb_bundle(rgb_model_bundle) -> Path:
    return rgb_model_bundle[1]


def frame(rng: np.random.Generator, size: int = SIZE) -> np.ndarray:
    """A camera-like uint8 RGB frame: smooth colour gradients plus noise (compresses like a render)."""
    y, x = np.mgrid[0:size, 0:size] / size
    base = np.stack([x, y, 1 - x * y], axis=-1) * rng.uniform(120, 255, 3)
    return np.clip(base + rng.normal(0, 8, base.shape), 0, 255).astype(np.uint8)


class ImageFleet(RobotFleet):
    """RobotFleet whose robots publish on ``pact/<robot>/image`` instead of ``.../scan``."""

    input_key = staticmethod(p.image_key)
