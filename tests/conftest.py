"""Fixtures shared by the test folders, which mirror the package's layers."""

from __future__ import annotations

import warnings

import pytest

from matbp_envs.theory.mfe import AssumptionWarning


@pytest.fixture
def quiet_assumption():
    """Silence the MFE solver's warning that the paper's contraction condition fails: it does on
    the paper preset, and the tests that use it check the solution, not the warning."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AssumptionWarning)
        yield
