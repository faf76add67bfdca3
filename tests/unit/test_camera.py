"""Projection equals OpenCV; its Jacobian equals finite differences; DLT recovers exact points."""

import cv2
import numpy as np
import pytest

from drakehand.camera import Camera, CameraRig


def random_camera(rng, name="cam", k3=True):
    f = rng.uniform(800, 2000)
    K = np.array([[f, 0.0, rng.uniform(900, 1100)],
                  [0, f * rng.uniform(0.98, 1.02), rng.uniform(700, 800)], [0, 0, 1]])
    dist = np.r_[rng.uniform(-0.3, 0.3), rng.uniform(-0.1, 0.1), rng.uniform(-0.01, 0.01, 2),
                 rng.uniform(-0.05, 0.05) if k3 else 0.0]
    rvec = rng.normal(size=3)
    R, _ = cv2.Rodrigues(rvec)
    # Place the camera 2-4 m from the origin looking roughly at it.
    t = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(2, 4)])
    return Camera(name=name, K=K, distortion=dist, R_CW=R, p_CW=t, image_size=(2048, 1536))


def points_in_view(rng, n=200):
    return rng.normal(scale=0.4, size=(n, 3))


@pytest.mark.parametrize("seed", range(5))
def test_projection_equals_cv2_projectpoints(seed):
    rng = np.random.default_rng(seed)
    cam = random_camera(rng)
    p_W = points_in_view(rng)
    rvec, _ = cv2.Rodrigues(cam.R_CW)
    expected, _ = cv2.projectPoints(p_W, rvec, cam.p_CW, cam.K, cam.distortion)
    np.testing.assert_allclose(cam.project(p_W), expected.reshape(-1, 2), atol=1e-6, rtol=0)


@pytest.mark.parametrize("seed", range(3))
def test_projection_jacobian_matches_central_differences(seed):
    rng = np.random.default_rng(seed)
    cam = random_camera(rng)
    p_W = points_in_view(rng, 20)
    uv, J = cam.project_with_jacobian(p_W)
    np.testing.assert_array_equal(uv, cam.project(p_W))
    h = 1e-6
    numeric = np.stack([(cam.project(p_W + h * e) - cam.project(p_W - h * e)) / (2 * h)
                        for e in np.eye(3)], axis=-1)
    assert np.max(np.abs(J - numeric)) / np.max(np.abs(numeric)) < 1e-7


def test_undistort_inverts_projection_and_rays_hit_the_point():
    rng = np.random.default_rng(11)
    cam = random_camera(rng)
    p_W = points_in_view(rng, 50)
    p_C = cam.points_in_camera(p_W)
    xy = cam.undistort(cam.project(p_W))
    np.testing.assert_allclose(xy, p_C[:, :2] / p_C[:, 2:], atol=1e-9)
    origin, d = cam.rays(cam.project(p_W))
    to_point = p_W - origin
    off_ray = to_point - (to_point * d).sum(axis=1, keepdims=True) * d
    assert np.max(np.linalg.norm(off_ray, axis=1)) < 1e-8
    assert np.all(np.isnan(cam.undistort(np.array([[np.nan, 3.0]]))))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_undistort_equals_cv2_undistortpoints_to_convergence(seed):
    rng = np.random.default_rng(seed)
    cam = random_camera(rng)
    uv = cam.project(points_in_view(rng))
    expected = cv2.undistortPoints(uv.reshape(-1, 1, 2), cam.K, cam.distortion,
                                   criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-15))[:, 0]
    np.testing.assert_allclose(cam.undistort(uv), expected, atol=1e-9)


def test_dlt_recovers_exact_points_and_ignores_zero_weight_views():
    rng = np.random.default_rng(3)
    rig = CameraRig(tuple(random_camera(rng, f"cam_{i}") for i in range(6)))
    p_W = points_in_view(rng, 100).reshape(10, 10, 3)
    uv = rig.project(p_W)  # (6, 10, 10, 2)
    np.testing.assert_allclose(rig.triangulate_dlt(uv), p_W, atol=1e-9)
    corrupted = uv.copy()
    corrupted[0] += 300.0  # a wrong camera, weight 0 -> ignored
    weights = np.ones(uv.shape[:-1])
    weights[0] = 0.0
    np.testing.assert_allclose(rig.triangulate_dlt(corrupted, weights), p_W, atol=1e-9)
    weights[1:, 0, 0] = 0.0  # only one camera left for this point
    assert np.all(np.isnan(rig.triangulate_dlt(corrupted, weights)[0, 0]))


def test_dlt_of_noisy_views_is_the_last_right_singular_vector_of_its_rows():
    """With noise the DLT is a least-squares null vector: numpy's SVD of the same weighted rows."""
    rng = np.random.default_rng(4)
    rig = CameraRig(tuple(random_camera(rng, f"cam_{i}") for i in range(5)))
    p_W = points_in_view(rng, 40)
    uv = rig.project(p_W) + rng.normal(scale=2.0, size=(5, 40, 2))
    weights = rng.uniform(0.2, 1.0, size=(5, 40))
    xy = rig.undistort(uv)
    P = np.stack([np.c_[c.R_CW, c.p_CW] for c in rig])
    expected = []
    for n in range(40):
        rows = [w * (xy[c, n, a] * P[c, 2] - P[c, a]) for c, w in enumerate(weights[:, n]) for a in (0, 1)]
        X = np.linalg.svd(np.array(rows))[2][-1]
        expected.append(X[:3] / X[3])
    np.testing.assert_allclose(rig.triangulate_dlt(uv, weights), np.array(expected), rtol=1e-9, atol=1e-12)


def test_invalid_camera_parameters_are_clear_errors():
    good = dict(name="c", K=np.eye(3), distortion=np.zeros(5), R_CW=np.eye(3), p_CW=np.zeros(3),
                image_size=(10, 10))
    with pytest.raises(ValueError, match=r"camera 'c': distortion: expected 4 or 5 values"):
        Camera(**{**good, "distortion": np.zeros(3)})
    with pytest.raises(ValueError, match=r"camera 'c': R_CW: expected a 3x3 rotation matrix"):
        Camera(**{**good, "R_CW": 2 * np.eye(3)})
    with pytest.raises(ValueError, match=r"camera 'c': K: expected a 3x3 intrinsic matrix"):
        Camera(**{**good, "K": np.zeros((3, 3))})
    with pytest.raises(ValueError, match=r"camera 'c': K: skew K\[0,1\] = 0.5 is not supported"):
        Camera(**{**good, "K": np.array([[1.0, 0.5, 0], [0, 1, 0], [0, 0, 1]])})
    with pytest.raises(ValueError, match="camera names must be unique"):
        CameraRig((Camera(**good), Camera(**good)))
    assert Camera(**{**good, "distortion": np.ones(4)}).distortion.tolist() == [1, 1, 1, 1, 0]


def test_undistort_is_nan_beyond_the_distortions_fold():
    """With k1 < 0 the radial distortion r (1 + k1 r^2) peaks at r = 1 / sqrt(-3 k1) (its fold):
    a distorted radius beyond that peak has no inverse; one inside it inverts exactly."""
    k1 = -0.3
    cam = Camera("c", np.diag([1000.0, 1000.0, 1.0]) + np.array([[0, 0, 500.0], [0, 0, 400.0], [0, 0, 0]]),
                 np.array([k1, 0.0, 0.0, 0.0, 0.0]), np.eye(3), np.zeros(3), (1000, 800))
    r_fold = 1.0 / np.sqrt(-3.0 * k1)
    peak = r_fold * (1.0 + k1 * r_fold**2)  # the largest distorted radius
    inside, beyond = 0.9 * peak, 1.05 * peak
    xy = cam.undistort(np.array([[500.0 + 1000.0 * inside, 400.0], [500.0 + 1000.0 * beyond, 400.0]]))
    r = xy[0, 0]
    assert abs(r * (1.0 + k1 * r**2) - inside) < 1e-12 and r < r_fold
    assert np.all(np.isnan(xy[1]))
