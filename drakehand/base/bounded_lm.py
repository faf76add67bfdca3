"""The rules of a bounded Levenberg-Marquardt iteration, shared by every least squares of the package:
the two-stage scaling and inverse kinematics (``drakehand.two_stage.block_least_squares``) and the
end-to-end fit (``drakehand.end_to_end.lm_solver``). Each solver brings its own structure (how the
damped normal equations are solved, how H d is made); these are the rules they agree on:

- the free set: a variable at a bound whose gradient pushes it outward is held for the step, and so
  is one whose bounds are equal (:func:`free_mask`);
- the quadratic model's predicted decrease -(g^T d + d^T H d / 2) for a step d (:func:`model_decrease`);
- the gain ratio rho = actual / predicted decrease, and acceptance when rho > ``ACCEPTED_RATIO``
  (a step the model does not predict to decrease is refused: rho = -1) (:func:`gain_ratio`);
- Nielsen's damping update (relative to the Hessian's diagonal): after an accepted step
  damping * max(1/3, 1 - (2 rho - 1)^3); after a refused one damping * nu with nu doubling from 2
  (:class:`NielsenDamping`); past ``DAMPING_LIMIT`` no decrease is possible and the solver stops.

References:
    H. B. Nielsen, "Damping parameter in Marquardt's method", IMM-REP-1999-05, DTU (1999).
    K. Madsen, H. B. Nielsen, O. Tingleff, "Methods for non-linear least squares problems", DTU (2004).
"""

from __future__ import annotations

import numpy as np

ACCEPTED_RATIO = 1e-3  # a step is accepted when its actual / predicted decrease exceeds this
DAMPING_LIMIT = 1e16  # relative to the Hessian's diagonal: no decrease possible past it
DAMPING_FLOOR = 1e-12  # the smallest damping an accepted step leaves


def free_mask(v: np.ndarray, g: np.ndarray, lower: np.ndarray, upper: np.ndarray,
              tolerance: float = 1e-12) -> np.ndarray:
    """The variables a step may move (bool, v's shape): not held (lower < upper), and not at a bound
    the gradient g pushes them through (a descent step would leave the box there)."""
    return ~(((v <= lower + tolerance) & (g > 0)) | ((v >= upper - tolerance) & (g < 0)) | (lower >= upper))


def projected_gradient(v: np.ndarray, g: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """g on the free variables, 0 on the held ones (its max-norm is the first-order optimality measure)."""
    return np.where(free_mask(v, g, lower, upper), g, 0.0)


def model_decrease(g_dot_d, d_H_d):
    """The quadratic model's predicted decrease -(g^T d + d^T H d / 2) (scalars, or arrays per problem)."""
    return -(g_dot_d + 0.5 * d_H_d)


def gain_ratio(cost, new_cost, predicted):
    """rho = (cost - new_cost) / predicted, and -1 where the model predicts no decrease (scalars, or
    arrays per problem); a step is accepted where rho > ``ACCEPTED_RATIO``."""
    cost, new_cost, predicted = np.asarray(cost, float), np.asarray(new_cost, float), np.asarray(predicted, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(predicted > 0, (cost - new_cost) / np.where(predicted > 0, predicted, 1.0), -1.0)
    return float(ratio) if ratio.ndim == 0 else ratio


class NielsenDamping:
    """The damping of one problem, or of many side by side (arrays): :meth:`accept` and
    :meth:`refuse` update it, :meth:`exhausted` says where it passed ``DAMPING_LIMIT``."""

    def __init__(self, initial):
        self.damping = np.array(initial, float)
        self.nu = np.full(self.damping.shape, 2.0)

    def accept(self, ratio, where=None) -> None:
        """After an accepted step of gain ratio ``ratio`` (of the problems ``where``, default all)."""
        factor = np.maximum(1.0 / 3.0, 1.0 - (2.0 * np.minimum(ratio, 1.0) - 1.0) ** 3)
        new = np.maximum(self.damping * factor if where is None else self.damping[where] * factor, DAMPING_FLOOR)
        if where is None:
            self.damping, self.nu = np.asarray(new, float), np.full(self.damping.shape, 2.0)
        else:
            self.damping[where], self.nu[where] = new, 2.0

    def refuse(self, where=None) -> None:
        """After a refused step (of the problems ``where``, default all)."""
        if where is None:
            self.damping, self.nu = self.damping * self.nu, self.nu * 2.0
        else:
            self.damping[where] *= self.nu[where]
            self.nu[where] *= 2.0

    def exhausted(self):
        """damping > ``DAMPING_LIMIT`` (bool, or per problem)."""
        out = self.damping > DAMPING_LIMIT
        return bool(out) if out.ndim == 0 else out

    def value(self) -> float:
        """The damping of a single problem."""
        return float(self.damping)
