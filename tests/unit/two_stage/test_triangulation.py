"""Robust triangulation against synthetic ground truth, with outliers injected."""

import numpy as np
import pytest

from drakehand import synthetic as syn
from drakehand.keypoints import Keypoints2D
from drakehand.two_stage.triangulation import TriangulationConfig, triangulate


@pytest.fixture(scope="module")
def scene(right_model):
    rig = syn.make_rig(seed=0)
    participant = syn.make_participant(right_model, "P01", seed=1)
    rec = syn.simulate_recording(right_model, rig, participant, "asl_o", duration=4.0,
                                 noise=syn.KeypointNoise.none(), seed=2)
    truth = rec.markers_W[:, right_model.marker_index(rec.keypoints.keypoint_names)]
    return rig, rec, truth


def test_clean_keypoints_triangulate_below_a_micrometre(scene):
    rig, rec, truth = scene
    tri = triangulate(rig, rec.keypoints)
    error = np.linalg.norm(tri.points - truth, axis=-1)
    assert np.isfinite(error).mean() > 0.99
    assert np.nanmax(error) < 1e-6  # far below the required 1 mm
    assert np.nanmax(tri.reprojection_error_px) < 1e-6
    assert (tri.n_cameras_used[np.isfinite(error)] >= 6).mean() > 0.95


def test_outliers_in_one_camera_are_rejected(scene):
    rig, rec, truth = scene
    data = rec.keypoints.data.copy()
    rng = np.random.default_rng(0)
    bad = rng.random(data.shape[1:3]) < 0.5  # half the keypoints of camera 3: 50-300 px off
    offsets = rng.uniform(50, 300, size=data.shape[1:3] + (2,)) * rng.choice([-1, 1], size=data.shape[1:3] + (2,))
    data[3, :, :, :2] += np.where(bad[..., None], offsets, 0.0)
    data[3, :, :, 2] = 0.95  # confidently wrong
    corrupted = Keypoints2D(data, rec.keypoints.camera_names, rec.keypoints.keypoint_names, 30)
    tri = triangulate(rig, corrupted)
    error_mm = 1e3 * np.linalg.norm(tri.points - truth, axis=-1)
    assert np.nanmax(error_mm) < 1e-3
    assert not tri.cameras_used[3][bad & corrupted.observed()[3]].any()
    assert tri.cameras_used[3][~bad & corrupted.observed()[3]].mean() > 0.99  # good views kept
    plain = rig.triangulate_dlt(corrupted.uv, corrupted.confidence)
    assert np.nanmax(1e3 * np.linalg.norm(plain - truth, axis=-1)) > 20  # DLT alone is dragged off


def test_noisy_keypoints_with_outliers_stay_accurate(right_model, scene):
    rig, _, _ = scene
    participant = syn.make_participant(right_model, "P01", seed=1)
    noise = syn.KeypointNoise(hand_swap_probability=0.05, finger_swap_probability=0.05)
    rec = syn.simulate_recording(right_model, rig, participant, "asl_a", duration=4.0, noise=noise, seed=3)
    truth = rec.markers_W[:, right_model.marker_index(rec.keypoints.keypoint_names)]
    tri = triangulate(rig, rec.keypoints)
    error_mm = 1e3 * np.linalg.norm(tri.points - truth, axis=-1)
    plain = rig.triangulate_dlt(rec.keypoints.uv, rec.keypoints.observed(0.25) * rec.keypoints.confidence)
    plain_mm = 1e3 * np.linalg.norm(plain - truth, axis=-1)
    assert np.nanpercentile(error_mm, 99) < 10 < np.nanpercentile(plain_mm, 99.9)
    assert np.nanmedian(error_mm) < 2.5


def test_each_keypoint_triangulates_alone(right_model, scene):
    """A subset of the keypoints triangulates to exactly the points of the whole set (thresholds
    are per keypoint), with noise and outliers that make the robust passes exclude views."""
    rig, _, _ = scene
    participant = syn.make_participant(right_model, "P01", seed=1)
    noise = syn.KeypointNoise(hand_swap_probability=0.05, finger_swap_probability=0.05)
    keypoints = syn.simulate_recording(right_model, rig, participant, "asl_a", duration=2.0, noise=noise,
                                       seed=3).keypoints
    full = triangulate(rig, keypoints)
    names = list(keypoints.keypoint_names[::3])
    part = triangulate(rig, keypoints.select(keypoints=names))
    index = [keypoints.keypoint_names.index(n) for n in names]
    assert (~full.cameras_used[:, :, index] & keypoints.observed()[:, :, index]).any()  # views excluded
    np.testing.assert_array_equal(part.points, full.points[:, index])
    np.testing.assert_array_equal(part.cameras_used, full.cameras_used[:, :, index])


def test_minimum_cameras_and_confidence_threshold(scene):
    rig, rec, truth = scene
    data = rec.keypoints.data.copy()
    data[1:, :, 0, 2] = 0.2  # keypoint 0 visible with confidence >= 0.25 in camera 0 only
    kp = Keypoints2D(data, rec.keypoints.camera_names, rec.keypoints.keypoint_names, 30)
    tri = triangulate(rig, kp, TriangulationConfig(min_confidence=0.25))
    assert np.isnan(tri.points[:, 0]).all()
    tri = triangulate(rig, kp, TriangulationConfig(min_confidence=0.1))
    assert np.nanmax(np.linalg.norm(tri.points[:, 0] - truth[:, 0], axis=-1)) < 1e-6
    with pytest.raises(ValueError, match="min_cameras: expected >= 2"):
        TriangulationConfig(min_cameras=1)
    with pytest.raises(ValueError, match="differ from the rig"):
        triangulate(rig.subset(rig.names[:3]), kp)


def test_threshold_follows_the_detections_spread(right_model):
    """Views that disagree by 10 px per axis (real hand detectors: 10-50 px between views) are all
    kept, where a fixed 15 px threshold drops about a tenth of them and the points get worse; the
    threshold read from the data is 3 sigma; gross outliers are still rejected."""
    rig = syn.make_rig(seed=0)
    rig = rig.subset(rig.names[:4])
    participant = syn.make_participant(right_model, "P01", seed=1)
    noise = syn.KeypointNoise(pixel_sigma=10.0, occluded_displacement_probability=0.0, finger_swap_probability=0.0,
                              hand_swap_probability=0.0)
    rec = syn.simulate_recording(right_model, rig, participant, "asl_a", duration=4.0, noise=noise, seed=3)
    data = rec.keypoints.data.copy()
    rng = np.random.default_rng(1)
    bad = rng.random(data.shape[1:3]) < 0.1  # camera 2: a tenth of its keypoints 120-300 px off
    data[2, :, :, :2] += np.where(bad[..., None], rng.uniform(120, 300, bad.shape + (2,)), 0.0)
    kp = Keypoints2D(data, rec.keypoints.camera_names, rec.keypoints.keypoint_names, 30)
    truth = rec.markers_W[:, right_model.marker_index(kp.keypoint_names)]
    fixed = triangulate(rig, kp, TriangulationConfig(adaptive_threshold=False))
    adaptive = triangulate(rig, kp)
    error = {name: 1e3 * np.linalg.norm(t.points - truth, axis=-1) for name, t in (("fixed", fixed),
                                                                                     ("adaptive", adaptive))}
    corrupted = np.zeros(kp.observed().shape, bool)
    corrupted[2] = bad
    good = kp.observed() & ~corrupted
    assert adaptive.cameras_used[good].mean() > 0.97 > 0.92 > fixed.cameras_used[good].mean()
    # a wrong view is kept only where it happens to agree with the one other view of a point
    assert adaptive.cameras_used[corrupted & kp.observed()].mean() < 0.02
    assert np.nanmedian(error["adaptive"]) < 0.9 * np.nanmedian(error["fixed"])
    assert np.nanpercentile(error["adaptive"], 99) < np.nanpercentile(error["fixed"], 99)
    sigma_threshold = np.median(adaptive.threshold_px) / 3
    assert 8.5 < sigma_threshold < 11.5
    assert np.all(fixed.threshold_px == 15.0)


def test_each_cameras_median_error_counts_only_the_points_it_was_used_for():
    from drakehand.two_stage.triangulation import Triangulation

    error = np.array([[[1.0, 2.0, 9.0]], [[4.0, np.nan, 5.0]]])  # (C=2, F=1, K=3) px
    used = np.array([[[True, True, False]], [[False, False, False]]])
    t = Triangulation(np.zeros((1, 3, 3)), used, error, np.zeros((1, 3)), np.ones(3), ("a", "b", "c"),
                      ("cam_1", "cam_2"), 30.0)
    medians = t.median_error_by_camera()
    assert medians["cam_1"] == 1.5 and np.isnan(medians["cam_2"])  # 9 px not used; cam_2 used for none
