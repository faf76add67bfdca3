"""Keypoints2D: schema checks, selection, mapping onto model markers."""


import numpy as np
import pytest

from drakehand.keypoints import Keypoints2D

rng = np.random.default_rng(0)


def make_keypoints(C=3, F=5, K=4, missing=0.2):
    data = np.concatenate([rng.uniform(0, 2000, (C, F, K, 2)), rng.uniform(0.1, 1, (C, F, K, 1))], -1)
    data[rng.random((C, F, K)) < missing] = [np.nan, np.nan, 0.0]
    return Keypoints2D(data, tuple(f"cam_{i}" for i in range(C)), tuple(f"k{i}" for i in range(K)), 30.0)


def test_missing_is_normalised_and_shape_errors():
    data = np.ones((1, 2, 2, 3))
    data[0, 0, 0, 2] = 0.0  # confidence 0 -> missing
    data[0, 1, 1, 0] = np.nan  # NaN u -> missing
    kp = Keypoints2D(data, ("a",), ("x", "y"), 30)
    assert np.isnan(kp.uv[0, 0, 0]).all() and kp.confidence[0, 1, 1] == 0
    assert kp.observed().sum() == 2
    with pytest.raises(ValueError,
                       match=r"data: expected shape \(n_cameras, n_frames, n_keypoints, 3\), got \(2, 2, 3\)"):
        Keypoints2D(np.ones((2, 2, 3)), ("a", "b"), ("x", "y"), 30)
    with pytest.raises(ValueError, match="keypoint_names: expected 2 names, got 1"):
        Keypoints2D(data, ("a",), ("x",), 30)
    with pytest.raises(ValueError, match="fps: expected a positive number"):
        Keypoints2D(data, ("a",), ("x", "y"), 0)
    negative = data.copy()
    negative[0, 0, 1, 2] = -1
    with pytest.raises(ValueError, match="confidence"):
        Keypoints2D(negative, ("a",), ("x", "y"), 30)


def test_threshold_and_select():
    kp = make_keypoints()
    low = kp.with_min_confidence(0.5)
    assert np.all(low.confidence[low.observed()] >= 0.5)
    assert low.observed().sum() == (kp.confidence >= 0.5).sum()
    part = kp.select(cameras=["cam_2", "cam_0"], keypoints=["k3"], frames=slice(1, 3))
    np.testing.assert_array_equal(part.data, kp.data[[2, 0]][:, 1:3][:, :, [3]])
    with pytest.raises(ValueError, match=r"unknown camera\(s\) \['cam_9'\]"):
        kp.select(cameras=["cam_9"])


def test_to_markers_takes_the_side_from_the_model(right_model, left_model):
    names = ("RShoulder", "RElbow", "RWrist", "LWrist")
    data = np.ones((2, 3, 4, 3))
    for k in range(4):
        data[:, :, k, 0] = k
    kp = Keypoints2D(data, ("a", "b"), names, 30)
    markers = kp.to_markers(right_model, "openpose_body25b")
    assert markers.keypoint_names == right_model.marker_names
    observed = [n for n, o in zip(markers.keypoint_names, markers.observed()[0, 0]) if o]
    assert sorted(observed) == ["elbow", "shoulder", "wrist_center"]
    assert markers.uv[0, 0, right_model.marker_index("wrist_center"), 0] == 2
    left = kp.to_markers(left_model, "openpose_body25b")
    assert left.keypoint_names == left_model.marker_names
    assert left.uv[0, 0, left_model.marker_index("wrist_center"), 0] == 3  # LWrist
    with pytest.raises(ValueError, match="none of its input keypoints"):
        kp.to_markers(right_model, "hand21")
