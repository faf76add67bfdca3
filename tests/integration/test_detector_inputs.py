"""Keypoints as whole-body detectors give them, on synthetic recordings with ground truth: the
thorax determined by shoulders and hips, arm-only and hand-only inputs through both methods with
what they cannot determine held and reported."""

import numpy as np
import pytest

from drakehand import synthetic as syn
from drakehand.end_to_end import fit_end_to_end
from drakehand.two_stage import fit_two_stage


@pytest.fixture(scope="module")
def scene(right_model):
    rig = syn.make_rig(seed=0)
    participant = syn.make_participant(right_model, "P01", seed=1)
    return rig, participant


def fit_both(model, rig, participant, convention, task="grasp_ball"):
    rec = syn.simulate_recording(model, rig, participant, task, duration=6.0, repetitions=1, seed=2,
                                 keypoint_convention=convention)
    two_stage = fit_two_stage(model, rig, {rec.name: rec.keypoints})
    end_to_end = fit_end_to_end(model, rig, {rec.name: rec.keypoints}, initial=two_stage)
    return rec, two_stage.recordings[0], end_to_end.recordings[0]


def errors_deg(model, fit, rec, groups):
    index = model.coordinates_in(*groups)
    index = index[~model.is_translation[index]]
    return np.degrees(np.abs(fit.coordinates[:, index] - rec.coordinates[:, index]))


def test_shoulders_and_hips_determine_the_thorax(right_model, scene):
    """BlazePose / COCO-like keypoints (MediaPipe Holistic): shoulders, hips, elbow, wrist, hand 21."""
    rec, two_stage, end_to_end = fit_both(right_model, *scene, "mediapipe_holistic75")
    assert set(rec.keypoints.keypoint_names) >= {"shoulder_other", "hip", "hip_other"}
    for fit in (two_stage, end_to_end):
        assert fit.converged and fit.held == (), (fit.status, fit.held)
        thorax = errors_deg(right_model, fit, rec, [right_model.base_group])
        shoulder = errors_deg(right_model, fit, rec, ["arm"])[:, :3]  # elv_angle, shoulder_elv, shoulder_rot
        assert thorax.mean(axis=0).max() < 3.0 and shoulder.mean(axis=0).max() < 3.0


def test_body_keypoints_alone_fit_the_arm_and_hold_the_hand(right_model, scene):
    rec, two_stage, end_to_end = fit_both(right_model, *scene, "openpose_body25")
    digits = {right_model.coordinate_names[i] for i in right_model.coordinates_in(*right_model.digit_groups)}
    for fit in (two_stage, end_to_end):
        assert fit.converged, fit.message
        assert set(fit.held) == digits | {"pro_sup", "deviation", "flexion"}
        held = right_model.coordinate_index(list(fit.held))
        neutral = np.broadcast_to(right_model.neutral_coordinates()[held], (rec.keypoints.n_frames, len(held)))
        np.testing.assert_array_equal(fit.coordinates[:, held], neutral)
        measured = errors_deg(right_model, fit, rec, [right_model.base_group, "arm"])
        determined = measured[:, [0, 1, 2, 3, 4, 5, 6]]  # thorax rotation, shoulder, elbow flexion
        assert determined.mean() < 2.5 and determined.mean(axis=0).max() < 5.0


def test_a_hand_alone_fits_the_fingers_and_the_base_carries_it(right_model, scene):
    rec, two_stage, end_to_end = fit_both(right_model, *scene, "hand21", task="asl_o")
    _, *with_arm = fit_both(right_model, *scene, "paper28", task="asl_o")
    between = right_model.coordinates_in("arm", "wrist")
    for fit, reference in zip((two_stage, end_to_end), with_arm):
        assert fit.converged, fit.message
        assert set(fit.held) == {right_model.coordinate_names[i] for i in between}
        # held at one estimate for the whole recording (an arm posture that best fits the first hand)
        assert np.ptp(fit.coordinates[:, between], axis=0).max() == 0.0
        fingers = errors_deg(right_model, fit, rec, right_model.digit_groups)
        fingers_with_arm = errors_deg(right_model, reference, rec, right_model.digit_groups)
        # nearly as well as with the reference study's 28 keypoints (measured 4.46 / 4.30 deg vs
        # 4.35 / 3.38): the arm keypoints add only the forearm's orientation to the hand's
        assert fingers.mean() < min(1.5 * fingers_with_arm.mean(), 5.0), (fingers.mean(), fingers_with_arm.mean())


def test_a_left_hand_fitted_with_the_right_model_is_not_called_converged(right_model, left_model):
    rig = syn.make_rig(seed=0)
    participant = syn.make_participant(left_model, "P01", seed=1)
    rec = syn.simulate_recording(left_model, rig, participant, "grasp_bottle", duration=4.0, repetitions=1,
                                 seed=2, keypoint_convention="hand21")
    two_stage = fit_two_stage(right_model, rig, {rec.name: rec.keypoints})
    end_to_end = fit_end_to_end(right_model, rig, {rec.name: rec.keypoints}, initial=two_stage)
    for result in (two_stage, end_to_end):
        fit = result.recordings[0]
        assert not fit.converged and fit.severity != "ok"
        assert any(w.startswith("wrong_side: the right hand's keypoints show a left hand") for w in fit.warnings)
    right = fit_two_stage(left_model, rig, {rec.name: rec.keypoints}).recordings[0]
    assert not any(w.startswith("wrong_side") for w in right.warnings)  # the left model: no complaint
