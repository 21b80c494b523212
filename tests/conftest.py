"""Shared fixtures: a seeded generator, a simulated studio and small sessions."""

from __future__ import annotations

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def studio():
    from mocaptools.simulation import make_studio

    return make_studio(seed=7)


@pytest.fixture(scope="session")
def calibration_session(tmp_path_factory):
    """A short calibration session (6 cameras, 6 s at 10 fps)."""
    from mocaptools.simulation import simulate_calibration

    out = tmp_path_factory.mktemp("calibration")
    return simulate_calibration(out, seed=3, fps=10.0, seconds=6.0)


@pytest.fixture(scope="session")
def capture_session(tmp_path_factory):
    """A short capture session (6 cameras, 0.25 s at 100 fps)."""
    from mocaptools.simulation import simulate_capture

    out = tmp_path_factory.mktemp("capture")
    return simulate_capture(out, seed=3, fps=100.0, seconds=0.25)


@pytest.fixture(scope="session")
def corpus(tmp_path_factory):
    """Tiny valid inputs (``tests/fuzzing.py``: recordings of 3 cameras, 64 x 64, 8 time
    steps, in every layout the writer has; a rig, control points, a markers table), built
    once per test process for the fuzz and hardening tests, which only read them."""
    import fuzzing

    return fuzzing.build_corpus(tmp_path_factory.mktemp("corpus"))


@pytest.fixture(scope="session")
def refine_problem(studio):
    """A small synthetic refine problem with known answers (``tests/refine_synthetic.py``): three
    cameras of ``studio``, eight time steps of five markers, no noise, no recording."""
    import refine_synthetic

    return refine_synthetic.make_problem(studio.true_rig.select(["cam1", "cam2", "cam3"]))
