"""Cameras' detections combined into one recording: frames matched by index with per-camera
offsets, different lengths, confidences (hand-computed cases; no detector needed)."""

import numpy as np
import pytest

from drakehand.detect.videos import CameraDetections, combine_cameras


def detections(camera, n_frames, fps=30.0, start=0.0):
    uv = start + np.arange(n_frames, dtype=float)[:, None, None] * np.ones((1, 75, 2))  # u = v = frame number
    uv[:, 40] = np.nan  # one hand landmark never found
    visibility = np.full((n_frames, 33), 0.25)
    return CameraDetections(camera, uv, visibility, np.ones((n_frames, 3), bool), fps, raw=None)


def missing(points):
    """The package's missing keypoint: no position, confidence 0."""
    return np.isnan(points[..., :2]).all() and (points[..., 2] == 0).all()


def test_frames_are_matched_by_index_with_each_cameras_offset():
    a, b = detections("a", 5), detections("b", 3)
    kp = combine_cameras([a, b], {"a": 2, "b": -1})
    assert kp.camera_names == ("a", "b") and kp.data.shape == (2, 4, 75, 3)
    np.testing.assert_array_equal(kp.data[0, :3, 0, 0], [2, 3, 4])  # a: its first 2 frames skipped
    assert missing(kp.data[0, 3])  # a has no 4th frame: missing, never filled
    assert missing(kp.data[1, 0])  # b starts one frame later
    np.testing.assert_array_equal(kp.data[1, 1:, 0, 0], [0, 1, 2])


def test_pose_confidence_is_visibility_and_a_found_hand_landmark_counts_as_present():
    kp = combine_cameras([detections("a", 2)], {})
    np.testing.assert_array_equal(kp.data[0, :, :33, 2], 0.25)
    np.testing.assert_array_equal(kp.data[0, :, 33:40, 2], 1.0)
    assert missing(kp.data[0, :, 40])  # a landmark not found
    assert kp.keypoint_names[33] == "right_hand_wrist" and kp.keypoint_names[54] == "left_hand_wrist"


def test_cameras_at_different_frame_rates_are_refused():
    with pytest.raises(ValueError, match="frame rates differ"):
        combine_cameras([detections("a", 2, fps=30.0), detections("b", 2, fps=60.0)], {})
