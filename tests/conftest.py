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
def clean_grasp(right_model):
    """A 4-s synthetic grasp without keypoint noise: (rig, participant, recording, keypoint names,
    (F, K, 3) true marker positions in keypoint order), for per-frame IK against the truth."""
    from drakehand import synthetic as syn

    rig = syn.make_rig(seed=0)
    participant = syn.make_participant(right_model, "P01", seed=4)
    rec = syn.simulate_recording(right_model, rig, participant, "grasp_ball", duration=4.0,
                                 noise=syn.KeypointNoise.none(), seed=5)
    names = rec.keypoints.keypoint_names
    return rig, participant, rec, names, rec.markers_W[:, right_model.marker_index(names)]


@pytest.fixture(scope="session")
def opensim():
    """The ``opensim`` package (the ``opensim`` extra); skipped without it, except where
    DRAKEHAND_REQUIRE_OPENSIM=1 (CI installs it: there these tests must run)."""
    import os

    if os.environ.get("DRAKEHAND_REQUIRE_OPENSIM") == "1":
        import opensim
    else:
        opensim = pytest.importorskip("opensim", reason="the opensim extra is not installed")
    opensim.Logger.removeFileSink()  # no opensim.log in the working folder
    return opensim


@pytest.fixture
def shared_data():
    """The public recordings in ../shared/data (skipped with the reason when absent)."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared recordings not present at {SHARED_DATA} (a fresh clone has none)")
    return SHARED_DATA
