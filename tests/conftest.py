"""Shared fixtures: the default arm model and the Set A geometry-swap model."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
MODELS = Path(__file__).resolve().parent / "models"

try:  # the package is normally installed (pip install -e .); a bare checkout works too
    import arm26  # noqa: F401
except ImportError:  # pragma: no cover - depends on how pytest is started
    sys.path.insert(0, str(REPO))


@pytest.fixture(scope="session")
def default_model():
    """The packaged models/arm26.xml (segment Set B), loaded once per session."""
    import arm26

    return arm26.load_model()


@pytest.fixture(scope="session")
def model_path_setA() -> Path:
    """Path of tests/models/arm26_setA.xml: segment Set A of model_spec.md 3.3, moved sites."""
    return MODELS / "arm26_setA.xml"


@pytest.fixture(scope="session")
def setA_model(model_path_setA):
    """The Set A geometry-swap model, loaded once per session."""
    import arm26

    return arm26.load_model(model_path_setA)


@pytest.fixture
def failing_simulation(monkeypatch):
    """Make the experiment's 1st and 4th simulated episodes fail (status "failed:nonfinite",
    NaN hand): the failure-penalty tests' stand-in for a diverging simulation."""
    import dataclasses

    import numpy as np

    from arm26 import experiment

    real = experiment._simulate
    calls = [0]

    def failing(model, U, duration, sim):
        out = []
        for tr, seconds in real(model, U, duration, sim):
            calls[0] += 1
            if calls[0] in (1, 4):
                tr = dataclasses.replace(tr, status="failed:nonfinite",
                                         hand=np.full_like(tr.hand, np.nan))
            out.append((tr, seconds))
        return out

    monkeypatch.setattr(experiment, "_simulate", failing)
