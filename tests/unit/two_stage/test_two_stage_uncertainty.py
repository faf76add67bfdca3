"""The two-stage method's linearised standard deviations against known answers: the triangulated
points' covariance and pixel variance against Monte Carlo (fixed seed), the IK coordinates'
sandwich covariance against its formula with finite-difference Jacobians and, for equal weights
and isotropic targets, against the hand-computed s^2 (A^T A)^-1."""

import numpy as np
import pytest

from drakehand import synthetic as syn
from drakehand.keypoints import Keypoints2D
from drakehand.synthetic.rig import WORKSPACE_CENTER_W
from drakehand.two_stage.triangulation import TriangulationConfig, triangulate
from drakehand.two_stage.uncertainty import ik_coordinate_covariance, triangulation_covariance

EXACT = TriangulationConfig(adaptive_threshold=False, reprojection_threshold_px=50.0, max_threshold_px=50.0,
                            refine_iterations=10)  # no view rejected at 1-2 px noise: least squares


def noisy_views(rig, points_W, n_frames, sigma_px, confidence, seed):
    """(C, F, K, 3) keypoints of fixed points with Gaussian pixel noise of sd sigma_px / sqrt(confidence)
    per image coordinate (confidences as precisions) in each of n_frames frames."""
    uv = rig.project(np.broadcast_to(points_W, (n_frames, *points_W.shape)))  # (C, F, K, 2)
    rng = np.random.default_rng(seed)
    sd = sigma_px / np.sqrt(confidence)[:, None, None, None]
    data = np.concatenate([uv + sd * rng.normal(size=uv.shape),
                           np.broadcast_to(confidence[:, None, None, None], uv.shape[:-1] + (1,))], axis=-1)
    return Keypoints2D(data, rig.names, tuple(f"k{i}" for i in range(points_W.shape[0])), 30.0)


@pytest.mark.parametrize("weighted", [False, True])
def test_triangulation_covariance_matches_monte_carlo(weighted):
    rig = syn.make_rig(n_cameras=4, seed=3)
    points = WORKSPACE_CENTER_W + np.array([[0.0, 0.0, 0.0], [0.25, -0.15, 0.1]])
    confidence = np.array([1.0, 0.25, 1.0, 0.5]) if weighted else np.ones(4)
    sigma = 1.5
    keypoints = noisy_views(rig, points, 4000, sigma, confidence, seed=7)
    triangulation = triangulate(rig, keypoints, EXACT)
    assert triangulation.cameras_used.all()
    covariance, sigma2 = triangulation_covariance(rig, keypoints, triangulation)
    # the pixel variance per unit weight: sigma^2 (2 n - 3 p degrees of freedom make it unbiased)
    np.testing.assert_allclose(sigma2, sigma**2, rtol=0.03)
    for k in range(2):
        predicted = covariance[:, k]
        assert np.allclose(predicted, predicted[0], rtol=1e-3)  # the same point in every frame
        empirical = np.cov(triangulation.points[:, k].T)
        # 4000 samples: each entry within ~3 % of the spread (sd of a variance ~ sqrt(2 / 4000))
        scale = np.sqrt(np.outer(np.diag(empirical), np.diag(empirical)))
        assert np.all(np.abs(predicted[0] - empirical) < 0.1 * scale), (k, predicted[0], empirical)
    without = triangulation_covariance(rig, keypoints, triangulation, weight_by_confidence=False)[0]
    if weighted:  # ignoring the confidences misstates the spread of the weighted estimate
        assert not np.allclose(without[0, 0], covariance[0, 0], rtol=0.1)


def finite_difference_jacobian(model, q, names, scales, offsets, h=1e-6):
    """(K, 3, n_q) d positions / d q by central differences."""
    columns = []
    for i in range(model.n_coordinates):
        step = np.zeros(model.n_coordinates)
        step[i] = h
        plus, minus = (model.marker_kinematics(q + s, scales, offsets, markers=names, with_jacobians=False
                                               ).positions[0] for s in (step, -step))
        columns.append((plus - minus) / (2 * h))
    return np.stack(columns, axis=-1)


@pytest.fixture(scope="module")
def pose(right_model):
    """A pose inside the joint limits, the participant's scales and offsets, every marker observed."""
    model = right_model
    participant = syn.make_participant(model, "P01", seed=2)
    q = np.clip(model.neutral_coordinates() + np.radians(5.0), model.lower_limits + 0.05, model.upper_limits - 0.05)
    q[model.is_translation] = model.neutral_coordinates()[model.is_translation]
    names = list(model.marker_names)
    targets = model.marker_kinematics(q, participant.scales, participant.offsets, markers=names,
                                      with_jacobians=False).positions
    return model, q, names, participant, targets


def test_ik_covariance_is_the_sandwich_with_finite_difference_jacobians(pose):
    model, q, names, participant, targets = pose
    K, n_q = len(names), model.n_coordinates
    rng = np.random.default_rng(4)
    weights = rng.uniform(0.5, 2.0, K)
    roots = rng.normal(scale=2e-3, size=(K, 3, 3))
    target_cov = roots @ np.swapaxes(roots, -1, -2)  # (K, 3, 3) anisotropic
    spread_roots = rng.normal(scale=1e-3, size=(K, 3, 3))
    spread = spread_roots @ np.swapaxes(spread_roots, -1, -2)  # in each marker's body frame
    held = np.zeros(n_q, bool)
    held[-1] = True
    cov = ik_coordinate_covariance(model, q[None], targets, target_cov[None], names, participant.scales,
                                   participant.offsets, weights, held, marker_spread=spread)[0]
    A = finite_difference_jacobian(model, q, names, participant.scales, participant.offsets)
    A[..., held] = 0.0
    R = model.marker_kinematics(q, participant.scales, participant.offsets, markers=names).d_offsets[0]  # R_WB
    N = sum(weights[k] * A[k].T @ A[k] for k in range(K)) + np.diag(held.astype(float))
    meat = sum(weights[k] ** 2 * A[k].T @ (target_cov[k] + R[k] @ spread[k] @ R[k].T) @ A[k] for k in range(K))
    expected = np.linalg.solve(N, np.linalg.solve(N, meat).T)
    expected[held, :] = expected[:, held] = 0.0
    assert np.isfinite(cov).all()
    np.testing.assert_allclose(cov, expected, rtol=1e-4, atol=1e-6 * np.abs(expected).max())
    assert np.all(cov[held] == 0) and np.all(np.diag(cov)[~held] > 0)


def test_ik_covariance_of_isotropic_equal_weight_targets_is_s2_inverse_normal_matrix(pose):
    """v = 1, Sigma_t = s^2 I, no marker spread: the sandwich is s^2 (A^T A)^-1."""
    model, q, names, participant, targets = pose
    K, n_q = len(names), model.n_coordinates
    s2 = 4e-6
    cov = ik_coordinate_covariance(model, q[None], targets, np.broadcast_to(s2 * np.eye(3), (1, K, 3, 3)), names,
                                   participant.scales, participant.offsets, np.ones(K), np.zeros(n_q, bool),
                                   marker_spread=np.zeros((K, 3, 3)))[0]
    A = finite_difference_jacobian(model, q, names, participant.scales, participant.offsets).reshape(3 * K, n_q)
    expected = s2 * np.linalg.inv(A.T @ A)
    np.testing.assert_allclose(cov, expected, rtol=1e-4, atol=1e-6 * np.abs(expected).max())  # (differences' error)


def test_ik_covariance_has_no_estimate_at_a_limit_or_an_unsolved_frame(pose):
    model, q, names, participant, targets = pose
    K, n_q = len(names), model.n_coordinates
    frames = np.stack([q, q, np.full(n_q, np.nan)])
    i = int(np.flatnonzero(~model.is_translation)[-1])
    frames[1, i] = model.upper_limits[i]
    cov = ik_coordinate_covariance(model, frames, np.broadcast_to(targets, (3, K, 3)),
                                   np.broadcast_to(1e-6 * np.eye(3), (3, K, 3, 3)), names, participant.scales,
                                   participant.offsets, np.ones(K), np.zeros(n_q, bool),
                                   marker_spread=np.zeros((K, 3, 3)))
    assert np.isfinite(cov[0]).all() and np.isnan(cov[2]).all()
    assert np.isnan(cov[1, i]).all() and np.isnan(cov[1, :, i]).all()
    others = np.arange(n_q) != i
    assert np.isfinite(cov[1][np.ix_(others, others)]).all()
