"""Shared test helpers."""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import settings

from cellctl.sim.beads import Bead, Sampling, Surface, sample

# CI runs the same examples every time (a red CI must be reproducible); a developer's run
# explores new ones and keeps what fails in .hypothesis/ (set HYPOTHESIS_PROFILE=ci to match CI).
settings.register_profile("ci", derandomize=True, print_blob=True)
settings.register_profile("dev", print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci" if os.environ.get("CI") else "dev"))


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20181)


def bead_slice(rng: np.random.Generator, shape: str = "parabolic", width: float = 7.0,
               height: float = 3.0, centre: float = 0.0, length: float = 2.5,
               **sampling) -> np.ndarray:
    """Points (mm) of one straight bead, sampled like a depth camera."""
    return sample(Surface([Bead(shape, width, height, centre)]), 0.0, length,
                  Sampling(**sampling), rng)
