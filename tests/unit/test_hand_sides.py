"""Detected hands put on the side their 3D tracks support (drakehand.hand_sides), against known
answers: a synthetic two-arm recording whose hand labels are swapped in planted camera-frames."""

import numpy as np
import pytest

from drakehand import synthetic as syn
from drakehand.hand_sides import reside_hands
from drakehand.io.keypoint_maps import load_keypoint_map
from drakehand.keypoints import Keypoints2D
from drakehand.model import load_model
from drakehand.side_assignment import hand_keypoints


@pytest.fixture(scope="module")
def world():
    model = load_model("both")
    rig = syn.make_rig(5, seed=1)
    participant = syn.make_participant(model, "P01", 3)
    noise = syn.KeypointNoise(hand_swap_probability=0.0, finger_swap_probability=0.0)
    recording = syn.simulate_recording(model, rig, participant, "ball_pass", duration=3.0, seed=1, noise=noise)
    kmap = load_keypoint_map("paper56")
    names = list(recording.keypoints.keypoint_names)
    bases = [b for b in hand_keypoints() if b in kmap.right]
    right = [names.index(kmap.right[b]) for b in bases]
    left = [names.index(kmap.left[b]) for b in bases]
    return model, rig, recording.keypoints, right, left, bases


def swapped(keypoints, right, left, cells):
    """``keypoints`` with the two hands' labels exchanged in the camera-frames ``cells`` [(c, frames)]."""
    data = np.array(keypoints.data)
    for c, frames in cells:
        r, l_ = data[c][np.ix_(frames, right)], data[c][np.ix_(frames, left)]
        data[c][np.ix_(frames, right)], data[c][np.ix_(frames, left)] = l_, r
    return Keypoints2D(data, keypoints.camera_names, keypoints.keypoint_names, keypoints.fps)


def test_hands_whose_labels_the_detector_swapped_go_back_to_their_sides(world):
    model, rig, truth, right, left, bases = world
    planted = [(1, np.arange(10, 45)), (3, np.arange(0, 6)), (4, np.arange(60, 90))]
    labelled = swapped(truth, right, left, planted)
    fixed, sides = reside_hands(model, rig, labelled, right, left, bases)
    np.testing.assert_array_equal(fixed.data, truth.data)
    expected = np.zeros(truth.data.shape[:2], bool)
    for c, frames in planted:
        expected[c, frames] = True
    seen = truth.observed()[:, :, right].any(-1) | truth.observed()[:, :, left].any(-1)
    assert np.array_equal(sides.moved, expected & seen)
    assert sorted(t.side for t in sides.tracks[:2]) == ["left", "right"]
    assert all(t.by == "chirality" for t in sides.tracks[:2])


def test_chirality_outvotes_labels_swapped_in_most_cameras(world):
    # the labels wrong in 3 of 5 cameras throughout: a majority of labels says the other side,
    # the hands' chirality does not
    model, rig, truth, right, left, bases = world
    F = truth.n_frames
    labelled = swapped(truth, right, left, [(c, np.arange(F)) for c in (0, 2, 4)])
    fixed, sides = reside_hands(model, rig, labelled, right, left, bases)
    np.testing.assert_array_equal(fixed.data, truth.data)
    assert all(t.labels_agree < 0.5 for t in sides.tracks[:2])


def test_one_camera_leaves_the_labels_as_they_are(world):
    model, rig, truth, right, left, bases = world
    one = truth.select(cameras=rig.names[:1])
    fixed, sides = reside_hands(model, rig.subset(rig.names[:1]), one, right, left, bases)
    np.testing.assert_array_equal(fixed.data, one.data)
    assert not sides.moved.any() and sides.tracks == ()
