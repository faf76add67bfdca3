"""Time offsets: whole frames from the keypoints alone, and keypoints moved onto the recording's
frames without filling what a camera lacks."""

import numpy as np
import pytest

from drakehand.end_to_end.time_offsets import body_time_shifts, coarse_time_offsets, shifted, snapped
from drakehand.keypoints import Keypoints2D


@pytest.fixture(scope="module")
def noisy_grasp(right_model):
    from drakehand import synthetic as syn

    rig = syn.make_rig(seed=0)
    participant = syn.make_participant(right_model, "P01", seed=4)
    rec = syn.simulate_recording(right_model, rig, participant, "grasp_ball", duration=8.0, seed=5)
    return rig, rec


def late(keypoints: Keypoints2D, offsets) -> Keypoints2D:
    """Keypoints whose camera c's frame f shows the scene at frame f + offsets[c]."""
    return shifted(keypoints, -np.asarray(offsets, float))


def test_an_integer_shift_moves_frames_and_leaves_the_ends_missing():
    data = np.random.default_rng(0).uniform(1, 100, (2, 6, 3, 3))
    data[..., 2] = 0.9
    kp = Keypoints2D(data, ("a", "b"), ("x", "y", "z"), 30.0)
    out = shifted(kp, np.array([0.0, 2.0]))
    np.testing.assert_array_equal(out.data[0], kp.data[0])
    np.testing.assert_array_equal(out.data[1, 2:], kp.data[1, :4])
    assert (out.data[1, :2, :, 2] == 0).all() and np.isnan(out.data[1, :2, :, :2]).all()


def test_a_fractional_shift_interpolates_only_between_observed_frames():
    t = np.arange(8.0)
    data = np.zeros((1, 8, 1, 3))
    data[0, :, 0, 0], data[0, :, 0, 1], data[0, :, 0, 2] = 10 + 3 * t, 5 - t, 0.8
    data[0, 4, 0, 2] = 0.0  # frame 4 missing
    kp = Keypoints2D(data, ("a",), ("x",), 30.0)
    out = shifted(kp, np.array([0.25]))  # recording frame g shows the camera's frame g - 0.25
    np.testing.assert_allclose(out.uv[0, 1:4, 0, 0], 10 + 3 * (np.arange(1, 4) - 0.25))
    assert (out.confidence[0, [0, 4, 5]] == 0).all()  # before the first frame; either side of the gap
    assert out.confidence[0, 6, 0] == pytest.approx(0.8)


def test_snapped_keeps_real_fractions():
    np.testing.assert_array_equal(snapped(np.array([0.04, -2.96, 0.3, 1.5])), [0.0, -3.0, 0.3, 1.5])


def test_coarse_offsets_recover_whole_frames(noisy_grasp):
    rig, rec = noisy_grasp
    truth = np.zeros(len(rig), int)
    truth[2], truth[5] = 4, -3
    found = coarse_time_offsets(rig, late(rec.keypoints, truth))
    np.testing.assert_array_equal(found, truth)
    np.testing.assert_array_equal(coarse_time_offsets(rig, rec.keypoints), np.zeros(len(rig), int))


def test_the_body_names_a_late_camera(right_model, noisy_grasp):
    rig, rec = noisy_grasp
    truth = np.zeros(len(rig), int)
    truth[6] = -3
    names = rec.keypoints.keypoint_names
    points = rec.markers_W[:, right_model.marker_index(names)]
    best, ratio = body_time_shifts(rig, points, late(rec.keypoints, truth))
    assert best[6] == -3 and ratio[6] < 0.5
    assert (np.delete(best, 6) == 0).all()
