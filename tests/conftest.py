"""Shared fixtures: a seeded random generator and the paper's whip."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import settings

from pipeline.config import WhipSpec
from pipeline.reference import ReferenceMotion, motion_from_arrays

TEST_SEED = 20181

# Property tests draw the same examples on every run, so CI cannot fail by luck.
settings.register_profile("whip", derandomize=True, deadline=None)
settings.load_profile("whip")


@pytest.fixture
def rng() -> np.random.Generator:
    """A generator seeded the same way in every test, so failures reproduce."""
    return np.random.default_rng(TEST_SEED)


@pytest.fixture(scope="session")
def spec() -> WhipSpec:
    """The whip of the paper's Tab. 1."""
    return WhipSpec()


REFERENCE_NPZ = Path(__file__).parent / "data" / "reference" / "rod_0p6s.npz"


@pytest.fixture(scope="session")
def rod_reference() -> ReferenceMotion:
    """0.6 s of the Cosserat rod released from horizontal (tests/data/reference/make_reference.py)."""
    with np.load(REFERENCE_NPZ) as arrays:
        return motion_from_arrays(arrays)
