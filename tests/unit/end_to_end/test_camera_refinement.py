"""The camera block of the fit: cameras and time offsets recovered against a known body, its
Jacobian against finite differences, the Hermite interpolation and the rig's changes."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drakehand.camera import Camera, CameraRig, rig_changes
from drakehand.end_to_end.camera_refinement import (
    BodyTrack,
    CameraPriors,
    CameraRefinement,
    hermite,
    perturbed_rig,
)
from drakehand.end_to_end.losses import RobustLoss
from drakehand.end_to_end.time_offsets import shifted


def test_hermite_is_exact_on_quadratics():
    t = np.arange(12.0)
    points = np.stack([1.0 + 0.5 * t - 0.2 * t**2, 3.0 * t, -t**2], axis=-1)[:, None, :]  # (F, 1, 3)
    times = np.array([0.0, 0.25, 3.5, 7.9, 10.999])  # (Catmull-Rom tangents are exact inside; not at the ends)
    times = times[(times >= 1) & (times <= 10)]
    value, slope = hermite(points, times, np.zeros(len(times), int))
    truth = np.stack([1.0 + 0.5 * times - 0.2 * times**2, 3.0 * times, -times**2], axis=-1)
    truth_slope = np.stack([0.5 - 0.4 * times, np.full_like(times, 3.0), -2 * times], axis=-1)
    np.testing.assert_allclose(value, truth, atol=1e-12)
    np.testing.assert_allclose(slope, truth_slope, atol=1e-12)
    outside, _ = hermite(points, np.array([-0.5, 11.5]))
    assert np.isnan(outside).all()


def test_perturbed_rig_and_changes_agree(clean_grasp):
    rig = clean_grasp[0]
    deviations = np.zeros((len(rig), 7))
    deviations[1, :3] = np.radians(1.5) * np.array([0.0, 0.6, 0.8])
    deviations[2, 3:6] = [0.006, -0.008, 0.0]
    deviations[3, 6] = 0.015
    changes = rig_changes(rig, perturbed_rig(rig, deviations))
    np.testing.assert_allclose(changes[1], [1.5, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(changes[2], [0.0, 10.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(changes[3], [0.0, 0.0, 1.5], atol=1e-9)
    np.testing.assert_allclose(perturbed_rig(rig, deviations)[1].center_W, rig[1].center_W, atol=1e-12)


def _tracks(rec, names, points, rig_for_uv=None):
    kp = rec.keypoints
    return [BodyTrack(points, kp.uv, np.where(kp.observed(0.25), kp.confidence, 0.0))]


def test_gradient_matches_finite_differences(clean_grasp):
    rig, _, rec, names, points = clean_grasp
    refinement = CameraRefinement(rig, _tracks(rec, names, points), RobustLoss("huber", 10.0), CameraPriors(),
                                  refine_time=True, time_offsets=np.zeros((1, len(rig))))
    rng = np.random.default_rng(1)
    x = np.r_[0.01 * rng.normal(size=7 * len(rig)), 0.2 * rng.normal(size=len(rig))]
    x[6:7 * len(rig):7] *= 0.3
    for j in range(len(rig)):  # (rotations at the given ones: there the step's rotation Jacobian is exact; elsewhere
        x[7 * j:7 * j + 3] = 0.0  # it is the left-perturbation one, off by |omega| / 2, which moves the steps only)
    cost, g, _, _ = refinement._normal_equations(x)
    for i in (0, 4, 6, 7 * 3 + 2, 7 * len(rig) + 2):
        h = 1e-6
        plus, minus = x.copy(), x.copy()
        plus[i] += h
        minus[i] -= h
        numeric = (refinement._normal_equations(plus, with_terms=False)[0]
                   - refinement._normal_equations(minus, with_terms=False)[0]) / (2 * h)
        assert g[i] == pytest.approx(0.5 * numeric, rel=2e-3, abs=1e-6 * abs(cost))


def test_a_perturbed_rig_is_recovered_against_the_true_body(clean_grasp):
    rig, _, rec, names, points = clean_grasp
    cams = list(rig.cameras)
    c = cams[1]
    R = Rotation.from_rotvec(np.radians(1.5) * np.array([0.0, 1.0, 0.0])).as_matrix() @ c.R_CW
    cams[1] = Camera(c.name, c.K, c.distortion, R, -R @ c.center_W, c.image_size)  # turned about its centre
    c = cams[3]
    K = c.K.copy()
    K[0, 0] *= 1.015
    K[1, 1] *= 1.015
    cams[3] = Camera(c.name, K, c.distortion, c.R_CW, c.p_CW, c.image_size)
    bad = CameraRig(tuple(cams))
    solution = CameraRefinement(bad, _tracks(rec, names, points), RobustLoss("huber", 10.0), CameraPriors()).solve()
    error = rig_changes(rig, solution.rig)
    assert error[1, 0] < 0.01 and error[:, 0].max() < 0.01  # deg: the keypoints are exact
    assert abs(error[3, 2]) < 0.3  # % (focal and depth trade: the prior decides part of it)
    assert solution.moves[1] > 1.0 and solution.moves[[0, 2, 4, 5, 6, 7]].max() < 0.5


def test_a_fractional_time_offset_is_recovered(right_model):
    from drakehand import synthetic as syn

    rig = syn.make_rig(seed=0)
    participant = syn.make_participant(right_model, "P01", seed=4)
    fine = syn.simulate_recording(right_model, rig, participant, "grasp_ball", duration=4.0, fps=300.0,
                                  noise=syn.KeypointNoise.none(), seed=5)
    frames = np.arange(0, fine.keypoints.n_frames - 10, 10)  # 30 fps
    data = fine.keypoints.data[:, frames].copy()
    data[2] = fine.keypoints.data[2, frames + 4]  # camera 2's frame f shows the scene at f + 0.4
    names = fine.keypoints.keypoint_names
    points = fine.markers_W[frames][:, right_model.marker_index(names)]
    from drakehand.keypoints import Keypoints2D

    kp = Keypoints2D(data, rig.names, names, 30.0)
    track = BodyTrack(points, kp.uv, np.where(kp.observed(0.25), kp.confidence, 0.0))
    solution = CameraRefinement(rig, [track], RobustLoss("huber", 10.0), CameraPriors(), refine_poses=False,
                                refine_focal=False, refine_time=True, time_offsets=np.zeros((1, len(rig)))).solve()
    assert solution.time_offsets[0, 2] == pytest.approx(0.4, abs=0.02)
    assert np.abs(np.delete(solution.time_offsets[0], 2)).max() < 0.02
    # the keypoints resampled by that offset are the scene's at the recording's frames
    aligned = shifted(kp, np.r_[0, 0, solution.time_offsets[0, 2], np.zeros(len(rig) - 3)])
    seen = aligned.observed(0.25)[2] & kp.observed(0.25)[0]
    error = np.linalg.norm(aligned.uv[2] - rig[2].project(points), axis=-1)[seen]
    raw = np.linalg.norm(kp.uv[2] - rig[2].project(points), axis=-1)[seen]
    assert np.median(error) < 1.0 and np.median(error) < 0.3 * np.median(raw)  # px (linear interpolation, 30 fps)
