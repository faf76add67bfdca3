"""Shared fixtures: the loaded models (expensive, built once per session) and the shared data."""

from pathlib import Path

import pytest

from drakehand.model import load_model

PROJECT_ROOT = Path(__file__).resolve().parent.parent
SHARED_DATA = PROJECT_ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def right_model():
    return load_model("right")


@pytest.fixture(scope="session")
def left_model():
    return load_model("left")


@pytest.fixture(scope="session")
def both_model():
    return load_model("both")


@pytest.fixture(scope="session")
def opensim():
    """The ``opensim`` package (the ``opensim`` extra); skipped without it, except where
    DRAKEHAND_REQUIRE_OPENSIM=1 (CI installs it: there these tests must run)."""
    import os

    if os.environ.get("DRAKEHAND_REQUIRE_OPENSIM") == "1":
        import opensim

        return opensim
    return pytest.importorskip("opensim", reason="the opensim extra is not installed")


@pytest.fixture
def shared_data():
    """The public recordings in ../shared/data (skipped with the reason when absent)."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared recordings not present at {SHARED_DATA} (a fresh clone has none)")
    return SHARED_DATA
