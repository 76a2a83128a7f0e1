"""Shared fixtures: seeded generators (never global seeding), headless matplotlib."""

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20210101)
