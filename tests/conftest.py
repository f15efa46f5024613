"""Shared test helpers."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.sim.beads import Bead, Sampling, Surface, sample


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20181)


def bead_slice(rng: np.random.Generator, shape: str = "parabolic", width: float = 7.0,
               height: float = 3.0, centre: float = 0.0, length: float = 2.5,
               **sampling) -> np.ndarray:
    """Points (mm) of one straight bead, sampled like a depth camera."""
    return sample(Surface([Bead(shape, width, height, centre)]), 0.0, length,
                  Sampling(**sampling), rng)
