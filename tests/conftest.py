"""Fixtures several test modules share (plain helpers live in the *_fixtures.py modules)."""

import pytest

from sim.office import generate_office


@pytest.fixture(scope="module")
def small_office():
    """A 30 x 15 m procedural office: big enough for a few expert episodes, fast to record."""
    return generate_office(7, width_m=30.0, height_m=15.0)
