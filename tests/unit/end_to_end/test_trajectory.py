"""Trajectory bases: per-frame identity and cubic B-splines (against Drake's own evaluation)."""

import numpy as np
import pytest
from pydrake.math import BsplineBasis, KnotVectorType

from drakehand.end_to_end import trajectory
from drakehand.end_to_end.problem import EndToEndConfig


def test_per_frame_is_the_identity():
    basis = trajectory.per_frame(7)
    q = np.random.default_rng(0).normal(size=(7, 34))
    np.testing.assert_array_equal(basis.evaluate(q), q)
    np.testing.assert_array_equal(basis.fit(q), q)
    assert basis.bandwidth == 2


def test_bspline_matches_drake_and_reproduces_cubics():
    basis = trajectory.bspline(40, 3)
    drake = BsplineBasis(4, basis.n_variables, KnotVectorType.kClampedUniform, 0.0, 39.0)
    V = np.random.default_rng(1).normal(size=(basis.n_variables, 5))
    expected = np.stack([V.T @ drake.EvaluateLinearInControlPoints(float(f)).ravel() for f in range(40)])
    np.testing.assert_allclose(basis.evaluate(V), expected, atol=1e-12)
    np.testing.assert_allclose(basis.weight.sum(axis=1), 1.0)
    assert np.all(np.diff(basis.index, axis=1) == 1) and basis.bandwidth == 3
    t = np.arange(40.0)
    cubic = np.stack([1 + 0.1 * t - 0.01 * t**2 + 2e-4 * t**3, np.sin(0.0 * t)], axis=1)
    np.testing.assert_allclose(basis.evaluate(basis.fit(cubic)), cubic, atol=1e-9)
    # convex hull: control points inside bounds keep the curve inside them
    bounded = np.clip(V, -0.5, 0.5)
    assert np.all(np.abs(basis.evaluate(bounded)) <= 0.5 + 1e-12)


def test_bspline_needs_the_lm_solver():
    with pytest.raises(ValueError, match="trajectory 'bspline' is solved by solver 'lm' only"):
        EndToEndConfig(trajectory="bspline", solver="ceres")
    with pytest.raises(ValueError, match="knot_spacing_frames: expected >= 1"):
        trajectory.bspline(10, 0)
