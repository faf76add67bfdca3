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
