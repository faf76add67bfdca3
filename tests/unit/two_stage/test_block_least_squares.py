"""Bounded block LM against scipy's least-squares solvers on the same problems."""

import numpy as np
import pytest
from scipy.optimize import least_squares, lsq_linear

from drakehand.two_stage import block_least_squares as bls


def test_independent_bounded_linear_problems_match_lsq_linear():
    rng = np.random.default_rng(0)
    F, R, n = 20, 12, 5
    A = rng.normal(size=(F, R, n))
    b = rng.normal(size=(F, R))
    lower, upper = -0.2 * np.ones(n), 0.3 * np.ones(n)

    def residuals(x, y, frames):
        return np.einsum("frn,fn->fr", A[frames], x) - b[frames], A[frames], None

    result = bls.solve(residuals, np.zeros((F, n)), lower, upper)
    assert result.converged.all()
    for f in range(F):
        expected = lsq_linear(A[f], b[f], bounds=(lower, upper), tol=1e-14).x
        np.testing.assert_allclose(result.x[f], expected, atol=1e-7)
    assert np.all(result.x >= lower) and np.all(result.x <= upper)
    assert np.any(np.isclose(result.x, lower)) and np.any(np.isclose(result.x, upper))  # active bounds


def rosenbrock_residuals(x, y, frames):
    r = np.stack([10 * (x[:, 1] - x[:, 0] ** 2), 1 - x[:, 0]], axis=1)
    J = np.zeros((len(x), 2, 2))
    J[:, 0, 0], J[:, 0, 1], J[:, 1, 0] = -20 * x[:, 0], 10.0, -1.0
    return r, J, None


def test_nonlinear_independent_problems_with_bounds():
    x0 = np.array([[-1.2, 1.0], [2.0, 2.0], [0.5, -0.5]])
    upper = np.array([[2.0, 2.0], [0.8, 2.0], [2.0, 2.0]])  # frame 1: x0 <= 0.8 is active
    result = bls.solve(rosenbrock_residuals, x0, -2.0, upper)
    for f in range(3):
        def fun(x):
            r, _, _ = rosenbrock_residuals(x[None], None, None)
            return r[0]
        expected = least_squares(fun, np.clip(x0[f], -2, upper[f]), bounds=(-2, upper[f]),
                                 xtol=1e-15, ftol=1e-15, gtol=1e-15).x
        np.testing.assert_allclose(result.x[f], expected, atol=1e-6)
    np.testing.assert_allclose(result.x[0], [1.0, 1.0], atol=1e-6)
    assert result.x[1, 0] == pytest.approx(0.8)


def test_shared_parameters_with_prior_match_scipy_on_the_stacked_problem():
    rng = np.random.default_rng(1)
    F, R, n, m = 6, 8, 3, 2
    A = rng.normal(size=(F, R, n))
    B = rng.normal(size=(F, R, m))
    b = rng.normal(size=(F, R))

    def residuals(x, y, frames):  # nonlinear in y
        r = np.einsum("frn,fn->fr", A, x) + np.einsum("frm,m->fr", B, np.sin(y)) - b
        return r, A, B * np.cos(y)[None, None, :]

    def prior(y):
        return 0.5 * y, 0.5 * np.eye(m)

    lower_x, upper_x = -0.5, 0.5
    result = bls.solve(residuals, np.zeros((F, n)), lower_x, upper_x, y0=np.zeros(m),
                       y_lower=[-1.0, 0.1], y_upper=[1.0, 1.0], prior=prior,
                       options=bls.LMOptions(max_iterations=200, function_tolerance=1e-15))

    def stacked(z):
        x, y = z[:F * n].reshape(F, n), z[F * n:]
        r, _, _ = residuals(x, y, None)
        return np.r_[r.ravel(), prior(y)[0]]

    lo = np.r_[np.full(F * n, lower_x), [-1.0, 0.1]]
    hi = np.r_[np.full(F * n, upper_x), [1.0, 1.0]]
    expected = least_squares(stacked, np.clip(np.zeros(F * n + m), lo, hi), bounds=(lo, hi),
                             xtol=1e-15, ftol=1e-15, gtol=1e-15)
    np.testing.assert_allclose(result.y, expected.x[F * n:], atol=1e-6)
    np.testing.assert_allclose(result.x.ravel(), expected.x[:F * n], atol=1e-6)
    assert result.total_cost == pytest.approx(expected.cost, rel=1e-9)


def test_the_shared_covariance_is_the_dense_gauss_newton_inverse():
    """r_f = A_f x_f + B_f y - b_f, prior r_p = P y - c: the covariance of y is sigma^2 times the
    (y, y) block of the inverse of the stacked J^T J, sigma^2 the residuals' mean square per
    degree of freedom; a held per-frame variable and a held shared one drop out."""
    rng = np.random.default_rng(4)
    F, n, m, R = 5, 3, 2, 6
    A, B, b = rng.normal(size=(F, R, n)), rng.normal(size=(F, R, m)), rng.normal(size=(F, R))
    P, c = rng.normal(size=(1, m)), rng.normal(size=1)

    def residuals(x, y, frames):
        return np.einsum("brn,bn->br", A[frames], x) + B[frames] @ y - b[frames], A[frames], B[frames]

    def prior(y):
        return P @ y - c, P

    x_free = np.ones((F, n), bool)
    x_free[2, 1] = False
    y_free = np.array([True, True])
    x, y = rng.normal(size=(F, n)), rng.normal(size=m)
    covariance, sigma2 = bls.shared_covariance(residuals, x, y, x_free, y_free, prior)
    J = np.zeros((F * R + 1, F * n + m))
    for f in range(F):
        J[f * R:(f + 1) * R, f * n:(f + 1) * n] = A[f]
        J[f * R:(f + 1) * R, F * n:] = B[f]
    J[F * R:, F * n:] = P
    keep = np.r_[x_free.ravel(), y_free]
    r = np.r_[(np.einsum("brn,bn->br", A, x) + B @ y - b).ravel(), P @ y - c]
    expected_sigma2 = float(r @ r) / (len(r) - keep.sum())
    dense = np.linalg.inv(J[:, keep].T @ J[:, keep])[-m:, -m:] * expected_sigma2
    assert sigma2 == pytest.approx(expected_sigma2)
    np.testing.assert_allclose(covariance, dense, rtol=1e-10)
    held, _ = bls.shared_covariance(residuals, x, y, x_free, np.array([True, False]), prior)
    assert held[1, 1] == 0.0 and held[0, 0] < covariance[0, 0]


def dense_damped_step(Hxx, Hxy, Hyy, gx, gy, free_x, free_y, damping):
    """The damped normal equations assembled densely on the free variables and solved by numpy."""
    F, n = gx.shape
    m = gy.size
    H = np.zeros((F * n + m, F * n + m))
    for f in range(F):
        H[f * n:(f + 1) * n, f * n:(f + 1) * n] = Hxx[f]
        H[f * n:(f + 1) * n, F * n:] = Hxy[f]
        H[F * n:, f * n:(f + 1) * n] = Hxy[f].T
    H[F * n:, F * n:] = Hyy
    A = H + damping * np.diag(np.maximum(np.diag(H), 1e-12))
    keep = np.r_[free_x.ravel(), free_y]
    x = np.zeros(F * n + m)
    x[keep] = np.linalg.solve(A[np.ix_(keep, keep)], -np.r_[gx.ravel(), gy][keep])
    return x[:F * n].reshape(F, n), x[F * n:]


@pytest.mark.parametrize("indefinite_frame", [False, True])
def test_the_schur_step_is_the_dense_damped_solution(indefinite_frame):
    """The per-frame Cholesky elimination (and its LU fallback when a frame's block is not positive
    definite) give the dense solve's step, held variables staying put; and the same factors solve
    another right-hand side."""
    rng = np.random.default_rng(4)
    F, n, m, rows = 7, 5, 4, 9
    Jx, Jy = rng.normal(size=(F, rows, n)), rng.normal(size=(F, rows, m))
    Hxx, Hxy = Jx.transpose(0, 2, 1) @ Jx, Jx.transpose(0, 2, 1) @ Jy
    Hyy = np.einsum("fri,frj->ij", Jy, Jy) + np.eye(m)
    if indefinite_frame:  # (not a Gauss-Newton block: only the LU path solves it)
        Hxx[3] = -Hxx[3] - 10.0 * np.eye(n)
    gx, gy = rng.normal(size=(F, n)), rng.normal(size=m)
    free_x, free_y = rng.random((F, n)) > 0.2, np.array([True, False, True, True])
    step = bls._SchurStep(Hxx, Hxy, Hyy, gx, gy, free_x, free_y, 1e-2)
    dx_ref, dy_ref = dense_damped_step(Hxx, Hxy, Hyy, gx, gy, free_x, free_y, 1e-2)
    np.testing.assert_allclose(step.dx, dx_ref, atol=1e-10)
    np.testing.assert_allclose(step.dy, dy_ref, atol=1e-10)
    assert np.all(step.dx[~free_x] == 0) and step.dy[1] == 0
    gx2, gy2 = rng.normal(size=(F, n)), rng.normal(size=m)
    dx2, dy2 = step.solve(gx2, gy2)
    dx2_ref, dy2_ref = dense_damped_step(Hxx, Hxy, Hyy, gx2, gy2, free_x, free_y, 1e-2)
    np.testing.assert_allclose(dx2, dx2_ref, atol=1e-10)
    np.testing.assert_allclose(dy2, dy2_ref, atol=1e-10)


def rosenbrock_frames(F: int):
    """Rosenbrock's curved valley with a shared variable: per frame r_f = (10 (x_f - y^2),
    (1 - y) / sqrt(F)), minimum x = y = 1 (cost 0)."""
    def residuals(x, y, frames):
        r = np.stack([10.0 * (x[:, 0] - y[0] ** 2), np.full(len(x), (1.0 - y[0]) / np.sqrt(F))], axis=1)
        Jx = np.zeros((len(x), 2, 1))
        Jx[:, 0, 0] = 10.0
        Jy = np.zeros((len(x), 2, 1))
        Jy[:, 0, 0] = -20.0 * y[0]
        Jy[:, 1, 0] = -1.0 / np.sqrt(F)
        return r, Jx, Jy
    return residuals


def test_geodesic_acceleration_follows_a_curved_valley_in_fewer_iterations():
    """From Rosenbrock's start (y = -1.2, x = 1) both reach the minimum; the accelerated steps,
    bending with the valley, take fewer iterations."""
    F = 3
    x0, lower, upper = np.ones((F, 1)), np.full(1, -10.0), np.full(1, 10.0)
    runs = {}
    for alpha in (0.0, 0.75):
        options = bls.LMOptions(max_iterations=500, function_tolerance=1e-14, acceleration=alpha)
        runs[alpha] = bls.solve(rosenbrock_frames(F), x0, lower, upper, y0=np.array([-1.2]), options=options)
    for result in runs.values():
        np.testing.assert_allclose(result.y, [1.0], atol=1e-5)
        np.testing.assert_allclose(result.x, 1.0, atol=1e-5)
        assert result.total_cost < 1e-10
    assert runs[0.75].iterations[0] < runs[0.0].iterations[0], (runs[0.75].iterations[0], runs[0.0].iterations[0])


def test_the_per_frame_damped_solve_is_numpys_including_a_block_that_is_not_positive_definite():
    rng = np.random.default_rng(8)
    J = rng.normal(size=(6, 8, 4))
    H, g = J.transpose(0, 2, 1) @ J, rng.normal(size=(6, 4))
    H[2] = -H[2]  # (Cholesky fails there: LU)
    free = rng.random((6, 4)) > 0.2
    damping = np.full(6, 1e-2)
    A = H + damping[:, None, None] * np.einsum("fii->fi", np.maximum(H, 1e-12))[:, :, None] * np.eye(4)
    A = np.where(~free[:, :, None] | ~free[:, None, :], 0.0, A) + np.eye(4) * ~free[:, :, None]
    expected = np.linalg.solve(A, np.where(free, -g, 0.0)[..., None])[..., 0]
    np.testing.assert_allclose(bls._damped_solve(H, g, free, damping), expected, atol=1e-12)


def densified(jacobian, m):
    """The GroupedJacobian's dense (B, R, m) array, built entry by entry."""
    F, K, p, q = jacobian.own.shape
    m_d = jacobian.dense.shape[-1]
    dense = np.zeros((F, K * p, m))
    dense[:, :, :m_d] = jacobian.dense
    for k, start in enumerate(jacobian.own_columns):
        for i in range(p):
            dense[:, k * p + i, start:start + q] = jacobian.own[:, k, i]
    return dense


def grouped_jacobian(rng, F=4, K=5, p=3, q=3, m_d=2, unseen=2):
    """A GroupedJacobian of random values (K groups' own columns after m_d, with ``unseen`` groups
    of columns no row sees) and its dense array."""
    dense_part, own = rng.normal(size=(F, K * p, m_d)), rng.normal(size=(F, K, p, q))
    order = rng.permutation(K + unseen)[:K]  # the groups' column blocks, in any order
    jacobian = bls.GroupedJacobian(dense_part, own, m_d + q * order)
    m = m_d + q * (K + unseen)
    return jacobian, densified(jacobian, m), m


def test_a_grouped_jacobian_gives_the_dense_ones_normal_equations():
    rng = np.random.default_rng(8)
    jacobian, dense, m = grouped_jacobian(rng)
    F, R, _ = dense.shape
    Jx, r = rng.normal(size=(F, R, 4)), rng.normal(size=(F, R))
    for got, expected in zip(bls._normal_products(r, Jx, jacobian, m), bls._normal_products(r, Jx, dense, m)):
        np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12)
    free = rng.random(m) < 0.6
    np.testing.assert_array_equal(densified(jacobian.masked(free), m), dense * free)
    jacobian.own[1, 2] = 0.0
    jacobian.dense[1, 6:9] = 0.0
    np.testing.assert_array_equal(jacobian.row_nonzero(), np.any(densified(jacobian, m) != 0, axis=2))
    with pytest.raises(ValueError, match="own columns"):  # (two groups on the same columns)
        bls.GroupedJacobian(jacobian.dense, jacobian.own, np.r_[jacobian.own_columns[:-1], jacobian.own_columns[0]])
    with pytest.raises(ValueError, match="own columns"):  # (on a scale's column)
        bls.GroupedJacobian(jacobian.dense, jacobian.own, np.r_[jacobian.own_columns[:-1], 1])
    with pytest.raises(ValueError, match="beyond"):
        bls._normal_products(r, Jx, jacobian, int(jacobian.columns().max()))


def test_a_grouped_jacobians_solve_and_covariance_are_the_dense_ones():
    """The same problem with d r / d y given grouped and dense: the same solution and covariance."""
    rng = np.random.default_rng(9)
    jacobian, dense, m = grouped_jacobian(rng, F=6)
    F, R, _ = dense.shape
    n = 3
    A, b = rng.normal(size=(F, R, n)), rng.normal(size=(F, R))

    def residuals(grouped):
        def evaluate(x, y, frames):
            scale = 1.0 + 0.1 * np.sin(y)  # (a nonlinear dependence on y, elementwise in its columns)
            d_scale = 0.1 * np.cos(y)
            r = np.einsum("brn,bn->br", A[frames], np.sin(x)) + dense[frames] @ scale - b[frames]
            Jx = A[frames] * np.cos(x)[:, None, :]
            if not grouped:
                return r, Jx, dense[frames] * d_scale
            g = bls.GroupedJacobian(jacobian.dense[frames], jacobian.own[frames], jacobian.own_columns)
            return r, Jx, bls.GroupedJacobian(g.dense * d_scale[:g.dense.shape[-1]],
                                              g.own * d_scale[g.columns()][None, :, None, :], g.own_columns)
        return evaluate

    def prior(y):
        return 0.3 * y, 0.3 * np.eye(m)

    runs = [bls.solve(residuals(grouped), np.zeros((F, n)), -1.0, 1.0, y0=np.zeros(m), y_lower=-2.0, y_upper=2.0,
                      prior=prior, options=bls.LMOptions(max_iterations=100, function_tolerance=1e-14))
            for grouped in (True, False)]
    np.testing.assert_allclose(runs[0].y, runs[1].y, atol=1e-9)
    np.testing.assert_allclose(runs[0].x, runs[1].x, atol=1e-9)
    assert runs[0].total_cost == pytest.approx(runs[1].total_cost, rel=1e-12)
    x_free, y_free = np.ones((F, n), bool), rng.random(m) < 0.8
    covariances = [bls.shared_covariance(residuals(grouped), runs[1].x, runs[1].y, x_free, y_free, prior)
                   for grouped in (True, False)]
    scale = np.abs(covariances[1][0]).max()
    np.testing.assert_allclose(covariances[0][0], covariances[1][0], rtol=1e-9, atol=1e-11 * scale)
    assert covariances[0][1] == pytest.approx(covariances[1][1], rel=1e-12)
