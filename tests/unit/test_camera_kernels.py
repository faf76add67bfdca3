"""The compiled passes over a rig's observations against the camera's projection and Jacobian (themselves
tested against ``cv2.projectPoints`` and central differences) and central differences of their own
cost."""

import numpy as np
import pytest

from drakehand import camera_kernels as CK
from drakehand.camera import CameraRig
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
    arrays = CK.RigArrays.of(rig)
    cost, JtJ, Jte = CK.normal_terms(arrays, p_W, uv, weight, kind, 10.0)
    expected_cost, expected_JtJ, expected_Jte = reference(rig, p_W, uv, weight, loss)
    assert not rig.cameras[0].in_front(p_W[0, 0])  # the point behind camera 0 is left out
    assert cost == pytest.approx(expected_cost, rel=1e-12)
    assert CK.reprojection_cost(arrays, p_W, uv, weight, kind, 10.0) == cost
    np.testing.assert_allclose(JtJ, expected_JtJ, rtol=1e-11, atol=1e-12 * np.abs(expected_JtJ).max())
    np.testing.assert_allclose(Jte, expected_Jte, rtol=1e-9, atol=1e-12 * np.abs(expected_Jte).max())


def test_normal_vector_is_half_the_cost_gradient():
    """sum_c w rho' J^T e = (1/2) d cost / d p, by central differences of the kernel's own cost."""
    rig, p_W, uv, weight = scene(3)
    arrays = CK.RigArrays.of(rig)
    _, _, Jte = CK.normal_terms(arrays, p_W, uv, weight, "huber", 10.0)
    h = 1e-7
    for f, k in [(1, 2), (2, 0), (4, 4)]:
        numeric = []
        for axis in range(3):
            step = np.zeros_like(p_W)
            step[f, k, axis] = h
            numeric.append((CK.reprojection_cost(arrays, p_W + step, uv, weight, "huber", 10.0)
                            - CK.reprojection_cost(arrays, p_W - step, uv, weight, "huber", 10.0)) / (2 * h))
        np.testing.assert_allclose(Jte[f, k], 0.5 * np.array(numeric), rtol=1e-5)


def test_shapes_that_do_not_match_are_an_error():
    rig, p_W, uv, weight = scene(0)
    with pytest.raises(ValueError, match="do not match"):
        CK.normal_terms(CK.RigArrays.of(rig), p_W[:, :-1], uv, weight)


def test_view_errors_are_the_cameras_pixel_errors_and_nan_where_undefined():
    rig, p_W, uv, _ = scene(5)
    p_W[3, 1] = np.nan
    errors = CK.view_errors(CK.RigArrays.of(rig), p_W, uv)
    for c, cam in enumerate(rig.cameras):
        expected = np.linalg.norm(cam.project(np.nan_to_num(p_W)) - uv[c], axis=-1)
        expected[~cam.in_front(np.nan_to_num(p_W)) | ~np.isfinite(p_W).all(-1)] = np.nan
        np.testing.assert_allclose(errors[c], expected, rtol=1e-12, atol=1e-9)
    assert np.isnan(errors[0, 0, 0]) and np.isnan(errors[:, 3, 1]).all()  # behind camera 0; no point
    assert np.isnan(errors[np.isnan(uv[..., 0])]).all()  # unobserved views


def test_an_unknown_loss_is_an_error():
    rig, p_W, uv, weight = scene(0)
    with pytest.raises(ValueError, match="robust loss kind: expected one of"):
        CK.reprojection_cost(CK.RigArrays.of(rig), p_W, uv, weight, "tukey")
