"""Shared test helpers."""

from __future__ import annotations

import importlib.util
import os
import sys
from multiprocessing import resource_tracker
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
from hypothesis import settings

# The leak checker (tests/leaks.py): pytest finds its hooks and autouse fixture here by name.
from leaks import (  # noqa: F401
    _leak_check,
    pytest_configure,
    pytest_fixture_setup,
    pytest_runtest_makereport,
)

from cellctl.physics.beads import Bead, Sampling, Surface, sample

# multiprocessing's resource tracker (the fake camera's render worker shares memory with it)
# is one process per interpreter, with a pipe open for the interpreter's life: started here,
# before any test, so the leak checker sees it as there from the start and not as a leak.
resource_tracker.ensure_running()

# CI runs the same examples every time (a red CI must be reproducible); a developer's run
# explores new ones and keeps what fails in .hypothesis/ (set HYPOTHESIS_PROFILE=ci to match CI).
settings.register_profile("ci", derandomize=True, print_blob=True, deadline=None)
settings.register_profile("dev", print_blob=True, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci" if os.environ.get("CI") else "dev"))


SCRIPTS = Path(__file__).resolve().parent.parent / "scripts"


def load_script(name: str) -> ModuleType:
    """Import scripts/NAME.py (the generators are scripts, not a package; they import their
    shared helper from beside them)."""
    if str(SCRIPTS) not in sys.path:
        sys.path.insert(0, str(SCRIPTS))
    spec = importlib.util.spec_from_file_location(name, SCRIPTS / f"{name}.py")
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20181)


def bead_slice(rng: np.random.Generator, shape: str = "parabolic", width: float = 7.0,
               height: float = 3.0, centre: float = 0.0, length: float = 2.5,
               **sampling) -> np.ndarray:
    """Points (mm) of one straight bead, sampled like a depth camera."""
    return sample(Surface([Bead(shape, width, height, centre)]), 0.0, length,
                  Sampling(**sampling), rng)
