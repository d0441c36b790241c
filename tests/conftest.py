"""Fixtures several test modules share (plain helpers live in the *_fixtures.py modules)."""

from pathlib import Path

import pytest

from sim.office import generate_office


@pytest.fixture(scope="module")
def small_office():
    """A 30 x 15 m procedural office: big enough for a few expert episodes, fast to record."""
    return generate_office(7, width_m=30.0, height_m=15.0)


@pytest.fixture(scope="session")
def dataset(tmp_path_factory) -> Path:
    """The model tests' dataset, recorded once per run: 20 expert episodes of 60 steps on procedural
    office 1 (train, val and test splits). Read-only: a test that changes data copies it first; a
    module that needs other data defines its own ``dataset``."""
    from model_fixtures import record

    return record(tmp_path_factory.mktemp("office") / "ds", episodes=20, max_steps=60)
