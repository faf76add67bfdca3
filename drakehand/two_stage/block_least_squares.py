"""Bounded Levenberg-Marquardt for least squares made of per-frame blocks and shared parameters.

Minimises  sum_f |r_f(x_f, y)|^2 + |r_p(y)|^2  over per-frame variables x_f (n,) and shared
variables y (m,), with box bounds on both. The normal equations are solved by eliminating the
per-frame blocks (Schur complement on y), so the cost is linear in the number of frames.

Without shared variables (m = 0) every frame is an independent problem with its own damping and
its own convergence test, and all frames are solved together in vectorised steps: this is how
per-frame inverse kinematics reaches thousands of frames per second.

Bounds are exact: variables at a bound whose gradient points outward are held fixed for the step
(an active set), and steps are projected onto the box, so the solution satisfies the bounds and the
first-order optimality conditions of the bounded problem. The free set, the acceptance of a step by
its gain ratio and Nielsen's damping update are those of every least squares of the package
(``drakehand.base.bounded_lm``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from drakehand.base.bounded_lm import (
    ACCEPTED_RATIO,
    NielsenDamping,
    free_mask,
    gain_ratio,
    model_decrease,
    projected_gradient,
)
from drakehand.two_stage import _schur_kernel


@dataclass(frozen=True)
class GroupedJacobian:
    """d r / d y (B, R, m) with the structure of keypoint residuals: every row on the first m_d
    shared variables (e.g. scales), and each group of p consecutive rows (a marker's axes) on q
    consecutive shared variables of its own (its offset), the groups' own columns disjoint and
    after the first m_d. Never stored densely: the normal equations' products skip the zeros.

    Attributes:
        dense: (B, R, m_d) the rows' derivatives by the first m_d shared variables.
        own: (B, K, p, q) group k's rows k p ... k p + p - 1 by its own columns; R = K p.
        own_columns: (K,) the first of group k's q columns (>= m_d).
    """

    dense: np.ndarray
    own: np.ndarray
    own_columns: np.ndarray

    def __post_init__(self):
        columns, m_d = self.columns(), self.dense.shape[-1]
        if columns.size and (columns.min() < m_d or len(np.unique(columns)) != columns.size):
            raise ValueError(f"GroupedJacobian: own columns {list(self.own_columns)} of width {self.own.shape[-1]} "
                             f"overlap or reach into the first {m_d}")

    def columns(self) -> np.ndarray:
        """(K, q) every group's own columns."""
        return np.asarray(self.own_columns, np.intp)[:, None] + np.arange(self.own.shape[-1])

    def masked(self, free: np.ndarray) -> GroupedJacobian:
        """The derivatives by the shared variables ``free`` (m,) only (the others' set to zero)."""
        m_d = self.dense.shape[-1]
        return GroupedJacobian(self.dense * free[:m_d], self.own * free[self.columns()][None, :, None, :],
                               self.own_columns)

    def row_nonzero(self) -> np.ndarray:
        """(B, R) True for rows with a nonzero derivative."""
        B, K, p, _ = self.own.shape
        return np.any(self.dense != 0, axis=2) | np.any(self.own != 0, axis=3).reshape(B, K * p)


FrameResiduals = Callable[[np.ndarray, np.ndarray, np.ndarray],
                          tuple[np.ndarray, np.ndarray, np.ndarray | GroupedJacobian | None]]
"""(x (B, n), y (m,), frames (B,)) -> r (B, R), d r/d x (B, R, n), d r/d y (B, R, m) (dense, or a
:class:`GroupedJacobian`) or None."""
PriorResiduals = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
"""y (m,) -> r (P,), d r / d y (P, m)."""
FrameValues = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""(x (B, n), y (m,), frames (B,)) -> r (B, R): a :data:`FrameResiduals`' residuals alone."""


@dataclass(frozen=True)
class LMOptions:
    """Attributes:
        max_iterations: per problem.
        function_tolerance: stop when the relative cost decrease of an accepted step is below it.
        gradient_tolerance: stop when the projected gradient's max-norm is below it.
        step_tolerance: stop when the step's max-norm is below it (variables' units).
        initial_damping: LM lambda (relative to the diagonal of J^T J).
        acceleration: with shared variables, the geodesic acceleration's limit alpha (0: none):
            each step v is corrected by a / 2, a = -(J^T J + damping)^{-1} J^T r'' with r'' the
            residuals' second directional derivative along v (a finite difference), and refused
            (more damping) when 2 |a| / |v| > alpha (Transtrum & Sethna, 2012). Along a curved
            valley (a finger's last joint against its markers' offsets) plain steps shrink to a
            crawl; the corrected ones follow its bend.
    """

    max_iterations: int = 100
    function_tolerance: float = 1e-10
    gradient_tolerance: float = 1e-10
    step_tolerance: float = 1e-10
    initial_damping: float = 1e-3
    acceleration: float = 0.0


@dataclass(frozen=True)
class LMResult:
    """Attributes:
        x: (F, n) per-frame solution.   y: (m,) shared solution.
        cost: (F,) per-frame cost 0.5 |r_f|^2 at the solution (plus the prior in ``total_cost``).
        iterations: (F,) iterations used (all equal when shared variables exist).
        converged: (F,) a tolerance was met before the iteration limit.
        total_cost: the whole objective 0.5 (sum |r_f|^2 + |r_p|^2).
    """

    x: np.ndarray
    y: np.ndarray
    cost: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    total_cost: float


def solve(residuals: FrameResiduals, x0: np.ndarray, x_lower: np.ndarray, x_upper: np.ndarray, *,
          y0: np.ndarray | None = None, y_lower: np.ndarray | None = None,
          y_upper: np.ndarray | None = None, prior: PriorResiduals | None = None,
          options: LMOptions = LMOptions(), values: FrameValues | None = None) -> LMResult:
    """Solve the bounded block least-squares problem from (x0 (F, n), y0 (m,)).

    Bounds broadcast against x0 / y0 (pass (n,) or (F, n)); x0, y0 are clipped into them.
    ``values``: the residuals alone, without their Jacobians, for the extra evaluation of
    ``options.acceleration`` (default: ``residuals``' first output).
    """
    x0 = np.asarray(x0, float)
    if x0.ndim != 2:
        raise ValueError(f"x0: expected shape (n_frames, n), got {x0.shape}")
    x_lower = np.broadcast_to(np.asarray(x_lower, float), x0.shape)
    x_upper = np.broadcast_to(np.asarray(x_upper, float), x0.shape)
    if np.any(x_lower > x_upper):
        raise ValueError("x bounds: expected lower <= upper")
    x = np.clip(x0, x_lower, x_upper)
    if y0 is None or np.size(y0) == 0:
        return _solve_independent(residuals, x, x_lower, x_upper, options)
    y0 = np.asarray(y0, float)
    y_lower = np.broadcast_to(-np.inf if y_lower is None else np.asarray(y_lower, float), y0.shape)
    y_upper = np.broadcast_to(np.inf if y_upper is None else np.asarray(y_upper, float), y0.shape)
    return _solve_shared(residuals, x, x_lower, x_upper, np.clip(y0, y_lower, y_upper), y_lower,
                         y_upper, prior, options, values)


def shared_covariance(residuals: FrameResiduals, x: np.ndarray, y: np.ndarray, x_free: np.ndarray,
                      y_free: np.ndarray, prior: PriorResiduals | None = None) -> tuple[np.ndarray, float]:
    """The Gauss-Newton covariance of the shared variables at a solution (x (F, n), y (m,)), the
    per-frame variables marginalised: sigma^2 S^-1 with S = sum_f (Jy^T Jy - Jy^T Jx (Jx^T Jx)^-1
    Jx^T Jy) + Jp^T Jp (the Schur complement of the normal equations) and sigma^2 = sum |r|^2 /
    (rows - free variables), the residuals' variance per row (unit weight). ``x_free`` (F, n),
    ``y_free`` (m,): the variables not held; held ones get variance 0, and a shared direction
    the residuals and prior leave open NaN. Returns ((m, m) covariance, sigma^2)."""
    F = len(x)
    r, Jx, Jy = residuals(x, y, np.arange(F))
    Jx = Jx * x_free[:, None, :]
    Jy = Jy.masked(y_free) if isinstance(Jy, GroupedJacobian) else Jy * y_free[None, None, :]
    A, C, Hyy, _, _ = _normal_products(r, Jx, Jy, len(y))
    A = A + np.eye(x.shape[1]) * ~x_free[:, :, None]
    # per-frame directions no residual moves (a coordinate without markers) carry nothing: pseudo-inverse
    S = Hyy - np.einsum("bki,bkj->ij", C, np.linalg.pinv(A, hermitian=True) @ C)
    moving = Jy.row_nonzero() if isinstance(Jy, GroupedJacobian) else np.any(Jy != 0, axis=2)
    rows = int(np.count_nonzero(np.any(Jx != 0, axis=2) | moving))
    squares = float(np.sum(r**2))
    if prior is not None:
        r_p, J_p = prior(y)
        J_p = J_p * y_free[None, :]
        S = S + J_p.T @ J_p
        rows += len(r_p)
        squares += float(np.sum(r_p**2))
    dof = rows - int(x_free.sum() + y_free.sum())
    sigma2 = squares / dof if dof > 0 else float("nan")
    S = np.where(y_free[:, None] & y_free[None, :], S, 0.0) + np.diag(~y_free)
    w, U = np.linalg.eigh(0.5 * (S + S.T))
    open_ = w <= 1e-10 * max(w.max(), 1e-300)
    covariance = (U * np.where(open_, 0.0, 1.0 / np.where(open_, 1.0, w))) @ U.T * sigma2
    weak = np.abs(U[:, open_]).max(axis=1, initial=0.0) > 1e-6
    covariance[weak, :] = covariance[:, weak] = np.nan
    covariance[~y_free, :] = covariance[:, ~y_free] = 0.0
    return covariance, sigma2


# -------------------------------------------------------------------------------------------------
def _damped_matrices(H, free, damping) -> np.ndarray:
    """(F, n, n) a new C-ordered H + damping * diag(H) per frame, with the fixed variables' (not
    ``free``) rows and columns zeroed and a unit diagonal."""
    A = np.array(H, dtype=float, order="C")
    n = A.shape[-1]
    diagonal = (..., np.arange(n), np.arange(n))
    A[diagonal] += (damping[..., None] if np.ndim(damping) else damping) * np.maximum(A[diagonal], 1e-12)
    fixed = ~free
    if fixed.any():
        np.copyto(A, 0.0, where=fixed[..., :, None] | fixed[..., None, :])
        A[diagonal] += fixed
    return A


def _damped_solve(H, g, free, damping):
    """Solve (H + damping * diag) step = -g on the free variables, per frame: H (F, n, n), g (F, n)."""
    factors = _damped_matrices(H, free, damping)  # (factored in place)
    rhs = np.where(free, -g, 0.0)
    # a Cholesky solve per frame (compiled); a frame whose damped block is not numerically positive
    # definite is solved by LU
    step = np.array(rhs, dtype=float, order="C")
    failed = np.zeros(len(factors), np.uint8)
    _schur_kernel.solve_positive_definite(factors, step, failed)
    if failed.any():
        lu = failed.astype(bool)
        A = _damped_matrices(H[lu], free[lu], damping[lu] if np.ndim(damping) else damping)
        step[lu] = np.linalg.solve(A, rhs[lu][..., None])[..., 0]
    return step


def _solve_independent(residuals, x, lower, upper, options) -> LMResult:
    F, n = x.shape
    all_frames = np.arange(F)
    r, J, _ = residuals(x, np.zeros(0), all_frames)
    cost = 0.5 * np.einsum("fr,fr->f", r, r)
    damping = NielsenDamping(np.full(F, options.initial_damping))
    iterations = np.zeros(F, int)
    converged = np.zeros(F, bool)
    active = np.ones(F, bool)
    for _ in range(options.max_iterations):
        idx = np.nonzero(active)[0]
        if idx.size == 0:
            break
        Ja, ra = (J, r) if idx.size == F else (J[idx], r[idx])  # (no copy while every frame is active)
        Jt = Ja.transpose(0, 2, 1)
        H = Jt @ Ja
        g = (Jt @ ra[..., None])[..., 0]
        pg = projected_gradient(x[idx], g, lower[idx], upper[idx])
        done = np.abs(pg).max(axis=1) <= options.gradient_tolerance
        converged[idx[done]] = True
        active[idx[done]] = False
        keep = ~done
        idx, H, g = idx[keep], H[keep], g[keep]
        if idx.size == 0:
            break
        free = free_mask(x[idx], g, lower[idx], upper[idx])
        step = _damped_solve(H, g, free, damping.damping[idx])
        trial = np.clip(x[idx] + step, lower[idx], upper[idx])
        r_t, J_t, _ = residuals(trial, np.zeros(0), idx)
        cost_t = 0.5 * np.sum(r_t * r_t, axis=1)
        iterations[idx] += 1
        d = trial - x[idx]  # (the projected step the model's decrease is measured for)
        predicted = model_decrease(np.sum(g * d, axis=1), np.einsum("fi,fij,fj->f", d, H, d))
        ratio = gain_ratio(cost[idx], cost_t, predicted)
        better = ratio > ACCEPTED_RATIO
        accepted = idx[better]
        decrease = (cost[accepted] - cost_t[better]) / np.maximum(cost[accepted], 1e-300)
        step_size = np.abs(trial[better] - x[accepted]).max(axis=1)
        if accepted.size == F:  # (every frame's trial taken: its arrays replace the old ones)
            x, r, J, cost = trial, r_t, J_t, cost_t
        else:
            x[accepted], r[accepted] = trial[better], r_t[better]
            J[accepted], cost[accepted] = J_t[better], cost_t[better]
        damping.accept(ratio[better], where=accepted)
        damping.refuse(where=idx[~better])
        small = (decrease < options.function_tolerance) | (step_size < options.step_tolerance)
        converged[accepted[small]] = True
        active[accepted[small]] = False
        stuck = idx[~better][damping.exhausted()[idx[~better]]]  # no descent possible: at a minimum
        converged[stuck] = True
        active[stuck] = False
        active &= iterations < options.max_iterations
    return LMResult(x, np.zeros(0), cost, iterations, converged, float(cost.sum()))


def _solve_shared(residuals, x, x_lower, x_upper, y, y_lower, y_upper, prior, options, values=None) -> LMResult:
    F, n = x.shape
    m = y.size
    frames = np.arange(F)

    def evaluate(x_, y_):
        r, Jx, Jy = residuals(x_, y_, frames)
        if prior is not None:
            rp, Jp = prior(y_)
        else:
            rp, Jp = np.zeros(0), np.zeros((0, m))
        return r, Jx, Jy, rp, Jp

    def total(r, rp):
        return 0.5 * (np.einsum("fr,fr->", r, r) + rp @ rp)

    def value(x_, y_):  # (r, r_prior) without the Jacobians
        r_ = values(x_, y_, frames) if values is not None else residuals(x_, y_, frames)[0]
        return r_, (prior(y_)[0] if prior is not None else np.zeros(0))

    r, Jx, Jy, rp, Jp = evaluate(x, y)
    cost = total(r, rp)
    damping = NielsenDamping(options.initial_damping)
    iterations = 0
    converged = False
    while iterations < options.max_iterations:
        iterations += 1
        Hxx, Hxy, Hyy, gx, gy = _normal_products(r, Jx, Jy, m)
        Hyy += Jp.T @ Jp
        gy += Jp.T @ rp
        free_x = free_mask(x, gx, x_lower, x_upper)
        free_y = free_mask(y, gy, y_lower, y_upper)
        pg = max(np.abs(np.where(free_x, gx, 0)).max(initial=0), np.abs(np.where(free_y, gy, 0)).max(initial=0))
        if pg <= options.gradient_tolerance:
            converged = True
            break
        while True:
            system = _SchurStep(Hxx, Hxy, Hyy, gx, gy, free_x, free_y, damping.value())
            dx, dy = system.dx, system.dy
            if options.acceleration > 0:
                a = _geodesic_acceleration(system, value, x, y, r, Jx, Jy, rp, Jp, x_lower, x_upper, y_lower,
                                           y_upper)
                if _too_curved(a, (dx, dy), Hxx, Hyy, options.acceleration):
                    damping.refuse()
                    if damping.exhausted():
                        decrease, step = 0.0, 0.0
                        break
                    continue
                dx, dy = dx + 0.5 * a[0], dy + 0.5 * a[1]
            x_t = np.clip(x + dx, x_lower, x_upper)
            y_t = np.clip(y + dy, y_lower, y_upper)
            r_t, Jx_t, Jy_t, rp_t, Jp_t = evaluate(x_t, y_t)
            cost_t = total(r_t, rp_t)
            ratio = gain_ratio(cost, cost_t, _predicted_decrease(Hxx, Hxy, Hyy, gx, gy, x_t - x, y_t - y))
            if ratio > ACCEPTED_RATIO:
                decrease = (cost - cost_t) / max(cost, 1e-300)
                step = max(np.abs(x_t - x).max(initial=0), np.abs(y_t - y).max(initial=0))
                x, y, r, Jx, Jy, rp, Jp, cost = x_t, y_t, r_t, Jx_t, Jy_t, rp_t, Jp_t, cost_t
                damping.accept(ratio)
                break
            damping.refuse()
            if damping.exhausted():
                decrease, step = 0.0, 0.0
                break
        if damping.exhausted() or decrease < options.function_tolerance or step < options.step_tolerance:
            converged = True
            break
    frame_cost = 0.5 * np.einsum("fr,fr->f", r, r)
    return LMResult(x, y, frame_cost, np.full(F, iterations), np.full(F, converged), float(cost))


def _normal_products(r: np.ndarray, Jx: np.ndarray, Jy, m: int):
    """J^T J and J^T r of the frames' residuals r (F, R) with Jx (F, R, n) and Jy (dense (F, R, m)
    or a :class:`GroupedJacobian`): Hxx (F, n, n), Hxy (F, n, m), Hyy (m, m), gx (F, n), gy (m,)."""
    Jxt = Jx.transpose(0, 2, 1)
    Hxx = Jxt @ Jx
    gx, gy = _gradient(r, Jx, Jy, m)
    if not isinstance(Jy, GroupedJacobian):
        Jy2 = Jy.reshape(-1, m)
        return Hxx, Jxt @ Jy, Jy2.T @ Jy2, gx, gy
    F, K, p, q = Jy.own.shape
    m_d, n = Jy.dense.shape[-1], Jx.shape[-1]
    columns = Jy.columns()
    own_r = Jy.own.transpose(0, 1, 3, 2)  # (F, K, q, p)
    dense_g = Jy.dense.reshape(F, K, p, m_d)
    Hxy = np.zeros((F, n, m))
    Hxy[:, :, :m_d] = Jxt @ Jy.dense
    Hxy[:, :, columns] = (Jx.reshape(F, K, p, n).transpose(0, 1, 3, 2) @ Jy.own).transpose(0, 2, 1, 3)
    D2 = Jy.dense.reshape(-1, m_d)
    Hyy = np.zeros((m, m))
    Hyy[:m_d, :m_d] = D2.T @ D2
    cross = (dense_g.transpose(0, 1, 3, 2) @ Jy.own).sum(axis=0)  # (K, m_d, q)
    Hyy[:m_d, columns] = cross.transpose(1, 0, 2)
    Hyy[columns, :m_d] = cross.transpose(0, 2, 1)
    Hyy[columns[:, :, None], columns[:, None, :]] = (own_r @ Jy.own).sum(axis=0)
    return Hxx, Hxy, Hyy, gx, gy


def _gradient(r: np.ndarray, Jx: np.ndarray, Jy, m: int):
    """J^T r of the frames' residuals r (F, R): gx (F, n), gy (m,) (Jy dense or grouped)."""
    gx = (Jx.transpose(0, 2, 1) @ r[..., None])[..., 0]
    if not isinstance(Jy, GroupedJacobian):
        return gx, Jy.reshape(-1, m).T @ r.reshape(-1)
    F, K, p, q = Jy.own.shape
    m_d = Jy.dense.shape[-1]
    columns = Jy.columns()
    if columns.size and columns.max() >= m:
        raise ValueError(f"GroupedJacobian: own columns {list(Jy.own_columns)} of width {q} reach beyond {m}")
    gy = np.zeros(m)
    gy[:m_d] = Jy.dense.reshape(-1, m_d).T @ r.reshape(-1)
    gy[columns] = (Jy.own.transpose(0, 1, 3, 2) @ r.reshape(F, K, p, 1))[..., 0].sum(axis=0)
    return gx, gy


def _jacobian_product(Jx: np.ndarray, Jy, dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """(F, R) J (dx (F, n), dy (m,)) of the frames' residuals (Jy dense or grouped)."""
    out = (Jx @ dx[..., None])[..., 0]
    if not isinstance(Jy, GroupedJacobian):
        return out + Jy @ dy
    F, K, p, q = Jy.own.shape
    out += Jy.dense @ dy[:Jy.dense.shape[-1]]
    out += (Jy.own @ dy[Jy.columns()][None, :, :, None])[..., 0].reshape(F, K * p)
    return out


def _geodesic_acceleration(system, value, x, y, r, Jx, Jy, rp, Jp, x_lower, x_upper, y_lower, y_upper):
    """(ax (F, n), ay (m,)) = -(J^T J + damping)^{-1} J^T r'' for the step (system.dx, system.dy), r''
    the residuals' second derivative along it by a finite difference over a tenth of it (the prior's
    included), solved by the step's own factors."""
    h = 0.1
    x_h = np.clip(x + h * system.dx, x_lower, x_upper)
    y_h = np.clip(y + h * system.dy, y_lower, y_upper)
    vx, vy = (x_h - x) / h, (y_h - y) / h
    r_h, rp_h = value(x_h, y_h)
    second = (2.0 / h) * ((r_h - r) / h - _jacobian_product(Jx, Jy, vx, vy))
    second_p = (2.0 / h) * ((rp_h - rp) / h - Jp @ vy)
    gx, gy = _gradient(second, Jx, Jy, y.size)
    return system.solve(gx, gy + Jp.T @ second_p)


def _too_curved(a, v, Hxx, Hyy, alpha: float) -> bool:
    """2 |a| / |v| > alpha, the norms scaled by the diagonal of J^T J (the damping's)."""
    d_x, d_y = np.einsum("fii->fi", Hxx), np.diag(Hyy)
    norm_a = np.sqrt(np.sum(d_x * a[0] ** 2) + np.sum(d_y * a[1] ** 2))
    norm_v = np.sqrt(np.sum(d_x * v[0] ** 2) + np.sum(d_y * v[1] ** 2))
    return not 2.0 * norm_a <= alpha * norm_v


def _predicted_decrease(Hxx, Hxy, Hyy, gx, gy, dx, dy) -> float:
    """-(g^T d + d^T H d / 2) of the undamped Gauss-Newton model for the step (dx (F, n), dy (m,))."""
    Hd_x = (Hxx @ dx[..., None])[..., 0] + Hxy @ dy
    Hd_y = np.einsum("fij,fi->j", Hxy, dx) + Hyy @ dy
    return float(model_decrease(np.sum(gx * dx) + gy @ dy, np.sum(dx * Hd_x) + dy @ Hd_y))


class _SchurStep:
    """The LM step for [Hxx Hxy; Hyx Hyy] + damping with block-diagonal Hxx, the x blocks
    eliminated: (dx (F, n), dy (m,)) for the gradient (gx, gy) it is made with, and :meth:`solve`
    for others by the same factors (the free variables only; the held ones' steps are zero)."""

    def __init__(self, Hxx, Hxy, Hyy, gx, gy, free_x, free_y, damping):
        m = Hyy.shape[0]
        Ayy = Hyy + damping * np.maximum(np.diag(Hyy), 1e-12) * np.eye(m)
        fixed_y = ~free_y
        Ayy = np.where(fixed_y[:, None] | fixed_y[None, :], 0.0, Ayy) + np.diag(fixed_y.astype(float))
        self.free_x, self.free_y = free_x, free_y
        ry = np.where(free_y, -gy, 0.0)
        # Eliminate x: S dy = ry - sum_f Byx_f Axx_f^-1 rx_f,  S = Ayy - sum_f Byx_f Axx_f^-1 Bxy_f,
        # by a Cholesky factor per frame (compiled, in the arrays' place): S = Ayy - sum W_f^T W_f
        # with W_f = L_f^-1 Bxy_f
        L, W, z = _damped_frame_blocks(Hxx, Hxy, gx, free_x, free_y, damping)
        S, rhs = np.array(Ayy, dtype=float, order="C"), np.array(ry, dtype=float)
        if _schur_kernel.eliminate(L, W, z, S, rhs) < 0:
            self._factors = (L, W, S)
            dy = np.linalg.solve(S, rhs)
            _schur_kernel.back_substitute(L, W, z, dy)
            self.dx, self.dy = z, np.where(free_y, dy, 0.0)
            return
        # (a frame's damped block not numerically positive definite: the same elimination by LU, on
        # the blocks made again, the factorisation having overwritten the first ones)
        Axx, Bxy, rx = _damped_frame_blocks(Hxx, Hxy, gx, free_x, free_y, damping)
        inv_B = np.linalg.solve(Axx, Bxy)  # (F, n, m)
        B_flat = Bxy.reshape(-1, m)  # the frames' sums as single matrix products (BLAS)
        S = Ayy - B_flat.T @ inv_B.reshape(-1, m)
        self._lu = (Axx, B_flat, inv_B, S)
        self._factors = None
        self.dx, self.dy = self._solve_lu(rx, ry)

    def _solve_lu(self, rx, ry):
        Axx, B_flat, inv_B, S = self._lu
        inv_r = np.linalg.solve(Axx, rx[..., None])[..., 0]  # (F, n)
        dy = np.linalg.solve(S, ry - B_flat.T @ inv_r.ravel())
        return inv_r - inv_B @ dy, np.where(self.free_y, dy, 0.0)

    def solve(self, gx: np.ndarray, gy: np.ndarray):
        """(dx, dy) = -(the damped system)^{-1} (gx (F, n), gy (m,)) on the free variables."""
        rx = np.array(np.where(self.free_x, -gx, 0.0), dtype=float, order="C")
        ry = np.where(self.free_y, -gy, 0.0)
        if self._factors is None:
            return self._solve_lu(rx, ry)
        L, W, S = self._factors
        rhs = np.array(ry, dtype=float)
        _schur_kernel.forward_substitute(L, W, rx, rhs)
        dy = np.linalg.solve(S, rhs)
        _schur_kernel.back_substitute(L, W, rx, dy)
        return rx, np.where(self.free_y, dy, 0.0)


def _damped_frame_blocks(Hxx, Hxy, gx, free_x, free_y, damping):
    """New C-ordered arrays of the step's frame blocks on the free variables: Axx (F, n, n) the
    damped Hxx with the held variables' rows and columns the identity's, Bxy (F, n, m) Hxy with
    the held rows and columns zero, rx (F, n) = -gx on the free variables (zero elsewhere)."""
    n = Hxx.shape[-1]
    diagonal = np.arange(n)
    Axx = np.array(Hxx, dtype=float, order="C")
    Axx[:, diagonal, diagonal] += damping * np.maximum(Axx[:, diagonal, diagonal], 1e-12)
    kept = free_x.astype(float)
    Axx *= kept[:, :, None]
    Axx *= kept[:, None, :]
    Axx[:, diagonal, diagonal] += 1.0 - kept
    Bxy = np.multiply(Hxy, kept[:, :, None], dtype=float)
    Bxy *= free_y
    return Axx, Bxy, np.where(free_x, -gx, 0.0)
