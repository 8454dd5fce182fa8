"""Shared fixtures: a seeded random generator and the paper's whip."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.config import WhipSpec

TEST_SEED = 20181


@pytest.fixture
def rng() -> np.random.Generator:
    """A generator seeded the same way in every test, so failures reproduce."""
    return np.random.default_rng(TEST_SEED)


@pytest.fixture(scope="session")
def spec() -> WhipSpec:
    """The whip of the paper's Tab. 1."""
    return WhipSpec()
