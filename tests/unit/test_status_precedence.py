"""Which status names a recording where several statuses' conditions hold: one test per pair of the
health table's statuses, and the recording whose fit followed a bystander in half its frames."""

import itertools
import re

import numpy as np
import pytest

import drakehand.health as health
from drakehand.health import (
    PRECEDENCE,
    SolverVerdict,
    assess,
    median_reprojection_error,
    prevailing,
    recording_fit,
    with_warnings,
)
from drakehand.model.reprojection import project_markers
from drakehand.result import SEVERITY, SEVERITY_NAMES, RecordingFit

DIAGONAL = 2560.0  # a 2048 x 1536 image: 2 % is 51.2 px
N_FRAMES = 100
# The order the issue asks for, written out here so that a change of PRECEDENCE fails a pair below.
EXPECTED = ("failed", "reprojection_too_large", "not_converged", "too_many_frames_flagged", "frames_flagged",
            "iteration_limit_small_change", "implausible", "converged")
VERDICTS = {"converged", "not_converged", "iteration_limit_small_change"}  # what a solver says


def test_the_table_lists_every_status_in_precedence_order_failures_first():
    rows = re.findall(r"^``(\w+)``\s+(ok|warning|failure)\s", health.__doc__, flags=re.MULTILINE)
    assert rows == [(s, SEVERITY_NAMES[SEVERITY[s]]) for s in PRECEDENCE]
    assert sorted(PRECEDENCE) == sorted(SEVERITY)
    severities = [SEVERITY[s] for s in PRECEDENCE]
    assert severities == sorted(severities, reverse=True)


def _inputs(conditions: set[str]) -> tuple:
    """assess's arguments where each of ``conditions`` (statuses assess names) holds: 4 cameras x 10
    keypoints at 2.5 px, the solver's verdict, half the frames two cameras 300-600 px off (a fit that
    followed another person there), 10 or 30 of 100 frames not solved."""
    (verdict,) = conditions & VERDICTS or {"converged"}
    errors = np.full((4, N_FRAMES, 10), 2.5)
    if "reprojection_too_large" in conditions:
        errors[:2, :N_FRAMES // 2] = np.random.default_rng(0).uniform(300.0, 600.0, (2, N_FRAMES // 2, 10))
    solved = np.ones(N_FRAMES, bool)
    solved[N_FRAMES - (30 if "too_many_frames_flagged" in conditions else
                       10 if "frames_flagged" in conditions else 0):] = False
    errors[:, ~solved] = np.nan
    return SolverVerdict(verdict, f"{verdict} here"), solved, errors, np.ones(N_FRAMES), DIAGONAL


def _status(conditions: set[str]) -> str:
    """The status of a recording where each of ``conditions`` holds: assess on inputs made so, then
    a plausibility warning (with_warnings). A solver gives one verdict, and a method that raised no
    result to check: two verdicts, or "failed", meet only in :func:`prevailing`."""
    if len(conditions & VERDICTS) > 1 or "failed" in conditions:
        return prevailing(conditions)
    verdict, solved, errors, views, diagonal = _inputs(conditions)
    a = assess(verdict, solved, errors, views, diagonal)
    flagged = 1 - a.frame_ok.mean()
    held = {"converged": verdict.status == "converged", "implausible": True,
            "not_converged": "not_converged: not_converged here" in a.message,
            "iteration_limit_small_change": "iteration_limit_small_change: " in a.message,
            "reprojection_too_large": median_reprojection_error(errors) > 0.02 * DIAGONAL
            and "reprojection_too_large: median reprojection error" in a.message,
            "frames_flagged": flagged > 0.05, "too_many_frames_flagged": flagged > 0.2}
    assert all(held[c] for c in conditions), (conditions, a.message)  # both conditions hold
    if "implausible" not in conditions:
        return a.status
    fit = RecordingFit("r", np.arange(N_FRAMES) / 30, np.zeros((N_FRAMES, 1)), ("q",), a.frame_ok,
                       status=a.status, message=a.message)
    return with_warnings(fit, ("frame_jump: jumps > 60 deg between consecutive frames (q 1)",)).status


@pytest.mark.parametrize("first, second", list(itertools.combinations(EXPECTED, 2)),
                         ids=[f"{a}-over-{b}" for a, b in itertools.combinations(EXPECTED, 2)])
def test_of_two_statuses_that_hold_the_first_in_the_table_names_the_recording(first, second):
    assert _status({first, second}) == first
    assert _status({first}) == first  # and alone, each one names it


def test_prevailing_refuses_a_name_that_is_not_a_status():
    assert prevailing([]) == "converged"
    with pytest.raises(ValueError, match=r"statuses: expected names of \['failed', .*\], got \['diverged'\]"):
        prevailing(["frames_flagged", "diverged"])


@pytest.fixture(scope="module")
def bystander(right_model):
    """A recording whose fit followed a bystander 0.4 m away in the first half of its 60 frames, where
    5 of the 8 cameras saw the bystander and 3 the participant, and frames 40-45 seen by one camera:
    the rig, the keypoints, the fit's coordinates and the participant."""
    from drakehand import synthetic as syn
    from drakehand.keypoints import Keypoints2D

    study = syn.make_study(right_model, n_participants=1, tasks=("asl_b",), duration=2.0, seed=11)
    rig, rec, participant = study.rig, study.recordings[0], study.participants[0]
    half = len(rec.coordinates) // 2
    shift = [i for i in right_model.coordinates_in(right_model.base_group) if right_model.is_translation[i]][0]
    q = rec.coordinates.copy()
    q[:half, shift] += 0.4
    seen = project_markers(right_model, rig, q, participant.scales, participant.offsets, rec.keypoints.keypoint_names)
    data = rec.keypoints.data.copy()
    data[:5, :half, :, :2] = seen[:5, :half]
    data[1:, 40:46] = [np.nan, np.nan, 0.0]
    keypoints = Keypoints2D(data, rec.keypoints.camera_names, rec.keypoints.keypoint_names, rec.keypoints.fps)
    return rig, keypoints, q, participant


def test_a_fit_that_followed_a_bystander_in_half_the_frames_is_reprojection_too_large(right_model, bystander):
    """Half the frames hundreds of px off in 3 of 8 cameras, the other half about 2 px: most single
    observations fit, so their median is small (1.9 px: the status was frames_flagged, a warning);
    the median of the frames' errors, the one reported, is not, and names the status whatever else
    holds."""
    rig, keypoints, q, participant = bystander
    fit = recording_fit(right_model, rig, "r", keypoints, q, participant.scales, participant.offsets,
                        SolverVerdict("converged"), solved=np.ones(len(q), bool))
    frame_error = fit.diagnostics["reprojection_error_px"]
    reported = float(np.nanmedian(frame_error))  # what `drakehand fit` prints
    assert np.median(frame_error[30:]) < 5.0 and np.median(frame_error[:30]) > 100.0
    assert fit.status == "reprojection_too_large" and fit.severity == "failure", fit.message
    assert fit.message.startswith(f"reprojection_too_large: median reprojection error {reported:.4g} px > 51.2 px")
    assert "; frames_flagged: 6 of 60 frames not trusted (10%): 6 seen by fewer than two cameras" in fit.message
