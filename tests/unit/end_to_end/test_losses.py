"""Robust losses: derivatives and the square-root factor against finite differences."""

import numpy as np
import pytest

from drakehand.end_to_end.losses import RobustLoss


@pytest.mark.parametrize("kind", ["huber", "cauchy", "none"])
def test_derivatives_and_sqrt_factor(kind):
    loss = RobustLoss(kind, 5.0)
    s = np.r_[1e-3, np.linspace(0.5, 400, 60)]
    s = s[np.abs(s - 25.0) > 1e-3]  # away from Huber's kink
    rho, drho = loss.rho(s)
    h = 1e-6 * np.maximum(s, 1)
    numeric = (loss.rho(s + h)[0] - loss.rho(s - h)[0]) / (2 * h)
    np.testing.assert_allclose(drho, numeric, rtol=1e-6)
    g, dg = loss.sqrt_factor(s)
    np.testing.assert_allclose(g**2 * s, rho, rtol=1e-12)
    numeric = (loss.sqrt_factor(s + h)[0] - loss.sqrt_factor(s - h)[0]) / (2 * h)
    np.testing.assert_allclose(dg, numeric, rtol=1e-5, atol=1e-12)
    assert loss.sqrt_factor(np.zeros(1))[0][0] == 1.0


def test_huber_is_linear_beyond_its_scale():
    loss = RobustLoss("huber", 10.0)
    rho, _ = loss.rho(np.array([100.0, 400.0, 1600.0]))  # |r| = 10, 20, 40 px
    np.testing.assert_allclose(rho, [100.0, 300.0, 700.0])
    with pytest.raises(ValueError, match="robust loss kind: expected one of"):
        RobustLoss("tukey", 1.0)
