"""The compiled reprojection kernels against the camera's projection and Jacobian (themselves
tested against ``cv2.projectPoints`` and central differences) and central differences of their own
cost."""

import numpy as np
import pytest

from drakehand.camera import CameraRig
from drakehand.end_to_end import reprojection_kernels as RK
from drakehand.end_to_end.losses import RobustLoss
from tests.unit.test_camera import random_camera


def scene(seed, C=4, F=6, K=5):
    """A rig, points (F, K, 3), noisy observations (C, F, K, 2) with NaN gaps, weights (C, F, K)
    (0 at the gaps and at a few observed ones) and one point behind camera 0."""
    rng = np.random.default_rng(seed)
    rig = CameraRig(tuple(random_camera(rng, f"c{i}") for i in range(C)))
    p_W = rng.normal(scale=0.3, size=(F, K, 3))
    cam0 = rig.cameras[0]
    for back in np.linspace(0.2, 3.0, 15):  # behind camera 0 (its optical axis is R_CW[2])
        p_W[0, 0] = cam0.center_W - back * cam0.R_CW[2]
        depths = [c.points_in_camera(p_W[0, 0])[2] for c in rig.cameras[1:]]
        if min(abs(d) for d in depths) > 0.5:  # and well away from the other cameras' planes
            break
    uv = np.stack([c.project(p_W) for c in rig.cameras]) + rng.normal(scale=4.0, size=(C, F, K, 2))
    uv[:, 1, 2] += 60.0  # far outside the robust losses' quadratic range
    weight = rng.uniform(0.2, 1.0, size=(C, F, K)) / 97.0
    gaps = rng.uniform(size=(C, F, K)) < 0.15
    uv[gaps] = np.nan
    weight[gaps] = 0.0
    weight[rng.uniform(size=(C, F, K)) < 0.05] = 0.0
    return rig, p_W, uv, weight


def reference(rig, p_W, uv, weight, loss):
    """The same quantities from the camera's projection and Jacobian."""
    cost, JtJ, Jte = 0.0, np.zeros(p_W.shape[:2] + (3, 3)), np.zeros(p_W.shape)
    for c, cam in enumerate(rig.cameras):
        projected, J = cam.project_with_jacobian(p_W)
        e = projected - np.nan_to_num(uv[c])
        used = (weight[c] > 0) & cam.in_front(p_W)
        rho, drho = loss.rho(np.sum(e * e, axis=-1))
        g = np.where(used, weight[c] * drho, 0.0)
        cost += float(np.sum(np.where(used, weight[c] * rho, 0.0)))
        JtJ += g[..., None, None] * (J.transpose(0, 1, 3, 2) @ J)
        Jte += g[..., None] * np.einsum("fkai,fka->fki", J, e)
    return cost, JtJ, Jte


@pytest.mark.parametrize("kind", ["huber", "cauchy", "none"])
@pytest.mark.parametrize("seed", range(2))
def test_cost_and_normal_terms_equal_the_cameras_projection(kind, seed):
    rig, p_W, uv, weight = scene(seed)
    loss = RobustLoss(kind, 10.0)
    arrays = RK.RigArrays.of(rig)
    cost, JtJ, Jte = RK.normal_terms(arrays, p_W, uv, weight, loss)
    expected_cost, expected_JtJ, expected_Jte = reference(rig, p_W, uv, weight, loss)
    assert not rig.cameras[0].in_front(p_W[0, 0])  # the point behind camera 0 is left out
    assert cost == pytest.approx(expected_cost, rel=1e-12)
    assert RK.reprojection_cost(arrays, p_W, uv, weight, loss) == cost
    np.testing.assert_allclose(JtJ, expected_JtJ, rtol=1e-11, atol=1e-12 * np.abs(expected_JtJ).max())
    np.testing.assert_allclose(Jte, expected_Jte, rtol=1e-9, atol=1e-12 * np.abs(expected_Jte).max())


def test_normal_vector_is_half_the_cost_gradient():
    """sum_c w rho' J^T e = (1/2) d cost / d p, by central differences of the kernel's own cost."""
    rig, p_W, uv, weight = scene(3)
    arrays, loss = RK.RigArrays.of(rig), RobustLoss("huber", 10.0)
    _, _, Jte = RK.normal_terms(arrays, p_W, uv, weight, loss)
    h = 1e-7
    for f, k in [(1, 2), (2, 0), (4, 4)]:
        numeric = []
        for axis in range(3):
            step = np.zeros_like(p_W)
            step[f, k, axis] = h
            numeric.append((RK.reprojection_cost(arrays, p_W + step, uv, weight, loss)
                            - RK.reprojection_cost(arrays, p_W - step, uv, weight, loss)) / (2 * h))
        np.testing.assert_allclose(Jte[f, k], 0.5 * np.array(numeric), rtol=1e-5)


def test_shapes_that_do_not_match_are_an_error():
    rig, p_W, uv, weight = scene(0)
    with pytest.raises(ValueError, match="do not match"):
        RK.normal_terms(RK.RigArrays.of(rig), p_W[:, :-1], uv, weight, RobustLoss())


def test_offset_columns_add_each_keypoints_block_where_it_belongs():
    rng = np.random.default_rng(7)
    F, K, n = 4, 3, 5
    T, R = rng.normal(size=(F, K, 3, n)), rng.normal(size=(F, K, 3, 3))
    rows, columns = np.array([0, 2, 3, 6, 7]), np.array([1, 10, 4])  # scattered rows, unordered columns
    H = rng.normal(size=(F, 9, 14))
    expected = H.copy()
    for k in range(K):
        expected[:, rows[:, None], columns[k] + np.arange(3)] += np.einsum("fai,fab->fib", T[:, k], R[:, k])
    RK.add_offset_columns(T, R, rows, columns, H)
    np.testing.assert_allclose(H, expected, rtol=1e-14, atol=1e-14)
    with pytest.raises(ValueError, match="do not match"):
        RK.add_offset_columns(T, R, rows, np.array([1, 10, 12]), H)  # a block past the last column
