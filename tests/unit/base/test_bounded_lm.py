"""The bounded LM rules every least squares of the package shares, against hand-computed cases."""

import numpy as np
import pytest

from drakehand.base import bounded_lm
from drakehand.base.bounded_lm import DAMPING_FLOOR, DAMPING_LIMIT, NielsenDamping, free_mask, gain_ratio
from drakehand.end_to_end import lm_solver
from drakehand.two_stage import block_least_squares


def test_the_free_set_holds_variables_pushed_through_a_bound_and_equal_bounds():
    v = np.array([0.0, 0.0, 1.0, 1.0, 0.5, 2.0, 2.0])
    g = np.array([1.0, -1.0, -1.0, 1.0, 3.0, 0.0, 1.0])
    lower = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 2.0, 2.0])
    upper = np.array([1.0, 1.0, 1.0, 1.0, 1.0, 2.0, 2.0])
    # at lower, descent -g leaves the box: held; at lower, -g points inside: free; at upper likewise;
    # inside: free; equal bounds: held whatever the gradient
    np.testing.assert_array_equal(free_mask(v, g, lower, upper), [False, True, False, True, True, False, False])
    np.testing.assert_array_equal(bounded_lm.projected_gradient(v, g, lower, upper), [0, -1, 0, 1, 3, 0, 0])


def test_the_gain_ratio_and_a_step_the_model_does_not_predict():
    assert gain_ratio(10.0, 8.0, 4.0) == pytest.approx(0.5)
    assert gain_ratio(10.0, 8.0, 0.0) == -1.0 and gain_ratio(10.0, 8.0, -1.0) == -1.0
    np.testing.assert_allclose(gain_ratio([10.0, 10.0, 3.0], [9.0, 11.0, 1.0], [2.0, 1.0, 0.0]), [0.5, -1.0, -1.0])
    assert bounded_lm.model_decrease(-3.0, 2.0) == pytest.approx(2.0)  # -(g.d + d H d / 2)


def test_nielsens_update_by_hand():
    d = NielsenDamping(1.0)
    d.accept(1.0)  # a perfect model: divided by 3
    assert d.value() == pytest.approx(1.0 / 3.0)
    d.accept(0.75)  # 1 - (2 * 0.75 - 1)^3 = 0.875
    assert d.value() == pytest.approx(0.875 / 3.0)
    d.accept(0.5)  # 1 - 0 = 1: unchanged
    assert d.value() == pytest.approx(0.875 / 3.0)
    d.refuse()
    d.refuse()
    d.refuse()  # times 2, 4, 8
    assert d.value() == pytest.approx(64 * 0.875 / 3.0)
    d.accept(2.0)  # a ratio above 1 counts as 1, and nu starts again from 2
    d.refuse()
    assert d.value() == pytest.approx(2 * 64 * 0.875 / 9.0)
    tiny = NielsenDamping(1e-12)
    tiny.accept(1.0)
    assert tiny.value() == DAMPING_FLOOR
    assert not d.exhausted()
    big = NielsenDamping(DAMPING_LIMIT)
    big.refuse()
    assert big.exhausted()


def test_per_problem_dampings_side_by_side():
    d = NielsenDamping(np.full(4, 1.0))
    d.accept(np.array([1.0, 0.75]), where=np.array([0, 2]))
    d.refuse(where=np.array([1, 3]))
    d.refuse(where=np.array([3]))
    np.testing.assert_allclose(d.damping, [1.0 / 3.0, 2.0, 0.875, 8.0])
    np.testing.assert_array_equal(d.exhausted(), [False] * 4)


def test_both_methods_least_squares_use_these_rules():
    for module in (lm_solver, block_least_squares):
        assert module.NielsenDamping is NielsenDamping
        assert module.gain_ratio is gain_ratio
        assert module.free_mask is free_mask
        assert module.ACCEPTED_RATIO is bounded_lm.ACCEPTED_RATIO
