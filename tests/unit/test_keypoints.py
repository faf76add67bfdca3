"""Keypoints2D: schema checks, selection, mapping onto model markers."""


import numpy as np
import pytest

from drakehand.io.keypoint_maps import load_keypoint_map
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
    markers = kp.to_markers(right_model, load_keypoint_map("openpose_body25b"))
    assert markers.keypoint_names == right_model.marker_names
    observed = [n for n, o in zip(markers.keypoint_names, markers.observed()[0, 0]) if o]
    assert sorted(observed) == ["elbow", "shoulder", "wrist_center"]
    assert markers.uv[0, 0, right_model.marker_index("wrist_center"), 0] == 2
    left = kp.to_markers(left_model, load_keypoint_map("openpose_body25b"))
    assert left.keypoint_names == left_model.marker_names
    assert left.uv[0, 0, left_model.marker_index("wrist_center"), 0] == 3  # LWrist
    with pytest.raises(ValueError, match="none of its input keypoints"):
        kp.to_markers(right_model, load_keypoint_map("hand21"))
    with pytest.raises(TypeError, match=r"expected a KeypointMap, got str 'hand21' \(a shipped map by name: "
                                        r"load_keypoint_map\('hand21'\)\)"):
        kp.to_markers(right_model, "hand21")


def test_merge_observations_takes_each_keypoint_from_the_first_part_that_saw_it():
    names, cameras = ("a", "b"), ("c1", "c2")
    first = np.full((2, 3, 2, 3), np.nan)
    first[..., 2] = 0.0
    first[0, 0, 0] = [1, 1, 0.9]
    second = np.full((2, 3, 2, 3), np.nan)
    second[..., 2] = 0.0
    second[0, 0, 0] = [5, 5, 0.99]  # also seen by the first part: the first part wins
    second[1, 2, 1] = [7, 8, 0.4]  # seen only here: taken
    merged = Keypoints2D.merge_observations(Keypoints2D(first, cameras, names, 30),
                                            Keypoints2D(second, cameras, names, 30))
    np.testing.assert_array_equal(merged.data[0, 0, 0], [1, 1, 0.9])
    np.testing.assert_array_equal(merged.data[1, 2, 1], [7, 8, 0.4])
    assert merged.observed().sum() == 2
    with pytest.raises(ValueError, match="merge_observations: parts must share cameras, keypoint names"):
        Keypoints2D.merge_observations(Keypoints2D(first, cameras, names, 30), Keypoints2D(second, cameras, names, 60))


def test_screening_rejects_far_outside_keypoints_and_clips_scores():
    from drakehand.camera import Camera, CameraRig

    camera = Camera("c1", np.array([[1000.0, 0, 500], [0, 1000.0, 400], [0, 0, 1]]), np.zeros(5), np.eye(3),
                    np.zeros(3), (1000, 800))
    data = np.array([[[[500, 400, 0.9], [1099, 400, 1.2], [1101, 400, 0.9], [-200, 50, 0.8], [3e5, 1, 0.5]]]], float)
    kp = Keypoints2D(data, ("c1",), ("a", "b", "c", "d", "e"), 30)
    screened, counts = kp.screened(CameraRig((camera,)))
    # 10 % margin: u in [-100, 1100], v in [-80, 880]
    np.testing.assert_array_equal(screened.observed()[0, 0], [True, True, False, False, False])
    assert screened.confidence[0, 0, 1] == 1.0 and screened.confidence[0, 0, 0] == 0.9
    assert counts["n_rejected_outside_image"].tolist() == [3] and counts["n_confidence_clipped"].tolist() == [1]
