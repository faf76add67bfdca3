"""Structured Levenberg-Marquardt for :class:`EndToEndProblem` (the default solver).

The same residuals as the Ceres and MathematicalProgram lowerings, solved with the structure of
the problem in mind:

- the Gauss-Newton model uses Ceres' treatment of robust losses (for Huber and Cauchy, whose
  rho'' <= 0, the residuals and Jacobians are scaled by sqrt(rho')), and the exact robust cost
  decides whether a step is accepted;
- the Hessian of the frames of a recording is block penta-diagonal (per-frame blocks, coupled by
  the second differences); grouping frames in pairs makes it block tri-diagonal, factorised by a
  block Cholesky recursion with dense LAPACK calls;
- the shared scales and offsets are solved by a Schur complement over all recordings;
- bounds are exact: variables at a bound whose gradient points outward are held for the step, and
  steps are projected onto the box.

The kinematics of all frames is evaluated in one batch per linearisation.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import cho_factor, cho_solve
from scipy.linalg.lapack import dpotrf, dtrtrs

from drakehand.fit.problem import EndToEndProblem

N_Q = 34


@dataclass(frozen=True)
class LMOutcome:
    q: list  # per recording (F, 34)
    scales: np.ndarray
    offsets: np.ndarray
    converged: bool
    status: str
    iterations: int
    initial_cost: float  # the objective (sum of squared residuals)
    final_cost: float
    seconds: float
    message: str
    history: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)  # seconds in linearisation, linear solves, costs


@dataclass
class _Linearization:
    """Normal-equation pieces at the current point (H, g of 0.5 * objective)."""

    H_frames: list  # per recording (F, 34, 34) reprojection part
    g_frames: list  # per recording (F, 34) reprojection + smoothness gradient
    H_qy: list  # per recording (F, 34, m)
    H_yy: np.ndarray  # (m, m)
    g_y: np.ndarray  # (m,)


def solve_lm(problem: EndToEndProblem, q0: list[np.ndarray], scales0: np.ndarray,
             offsets0: np.ndarray, *, hold_coordinates: np.ndarray | None = None,
             verbose: bool = False) -> LMOutcome:
    """Solve from (q0 per recording (F, 34), scales0 (6,), offsets0 (n_markers, 3)).

    Args:
        hold_coordinates: indices of coordinates kept at their initial values (e.g. the hand
            while the arm is placed, in a coarse-to-fine start).
    """
    config, model = problem.config, problem.model
    start = time.perf_counter()
    bounds = problem.bounds()
    q_lo, q_hi = bounds["q"]
    if hold_coordinates is not None and len(hold_coordinates):
        held = np.zeros(N_Q, bool)
        held[np.asarray(hold_coordinates)] = True
        q_lo = [np.where(held, np.clip(q, q_lo, q_hi), q_lo) for q in q0]
        q_hi = [np.where(held, np.clip(q, bounds["q"][0], q_hi), q_hi) for q in q0]
    else:
        q_lo = [np.broadcast_to(q_lo, np.shape(q)) for q in q0]
        q_hi = [np.broadcast_to(q_hi, np.shape(q)) for q in q0]
    G, M = len(model.scale_group_names), model.n_markers
    y_lo = np.r_[bounds["scales"][0], bounds["offsets"][0]]
    y_hi = np.r_[bounds["scales"][1], bounds["offsets"][1]]
    y_free_base = np.r_[np.full(G, config.fit_scales), np.full(3 * M, config.fit_offsets)]
    Q = [np.clip(np.asarray(q, float), lo, hi) for q, lo, hi in zip(q0, q_lo, q_hi)]
    y = np.clip(np.r_[scales0, np.ravel(offsets0)], y_lo, y_hi)
    y = np.where(y_free_base, y, np.r_[scales0, np.ravel(offsets0)])
    w_smooth = problem.smoothness_weight_vector()
    P = [_second_difference_gram(len(q)) for q in Q]

    timings = {"linearize": 0.0, "linear_solve": 0.0, "cost_evaluation": 0.0}

    def timed(key, fun, *args):
        t0 = time.perf_counter()
        out = fun(*args)
        timings[key] += time.perf_counter() - t0
        return out

    cost = timed("cost_evaluation", _objective, problem, Q, y, G)
    initial = cost
    history = [cost]
    damping, nu = 1e-4, 2.0
    status, message, converged = "NO_CONVERGENCE", "iteration limit reached", False
    iterations = 0
    lin = timed("linearize", _linearize, problem, Q, y, G, w_smooth)
    for iterations in range(1, config.max_iterations + 1):
        free_q = [_free(q, g, lo, hi) for q, g, lo, hi in zip(Q, lin.g_frames, q_lo, q_hi)]
        free_y = y_free_base & _free(y, lin.g_y, y_lo, y_hi)
        gradient_norm = max(max(np.abs(np.where(f, g, 0)).max(initial=0) for f, g in zip(free_q, lin.g_frames)),
                            np.abs(np.where(free_y, lin.g_y, 0)).max(initial=0))
        if gradient_norm < 1e-12:
            status, message, converged = "CONVERGENCE", "gradient tolerance reached", True
            break
        while True:
            dQ, dy = timed("linear_solve", _solve_step, lin, P, w_smooth, free_q, free_y, damping)
            Q_new = [np.clip(q + d, lo, hi) for q, d, lo, hi in zip(Q, dQ, q_lo, q_hi)]
            y_new = np.where(y_free_base, np.clip(y + dy, y_lo, y_hi), y)
            steps = [qn - q for qn, q in zip(Q_new, Q)]
            step_y = y_new - y
            predicted = 2.0 * _predicted_decrease(lin, P, w_smooth, steps, step_y)
            new_cost = timed("cost_evaluation", _objective, problem, Q_new, y_new, G)
            ratio = (cost - new_cost) / predicted if predicted > 0 else -1.0
            if verbose:
                print(f"{iterations:4d} cost {cost:.8e} -> {new_cost:.8e} ratio {ratio:+.3f} "
                      f"damping {damping:.2e}")
            if ratio > 1e-3:
                relative = (cost - new_cost) / max(cost, 1e-300)
                step_size = max(max(np.abs(s).max(initial=0) for s in steps), np.abs(step_y).max(initial=0))
                Q, y, cost = Q_new, y_new, new_cost
                history.append(cost)
                damping *= max(1.0 / 3.0, 1.0 - (2.0 * ratio - 1.0) ** 3)
                nu = 2.0
                break
            damping *= nu
            nu *= 2.0
            if damping > 1e16:
                relative, step_size = 0.0, 0.0
                break
        if damping > 1e16:
            status, message, converged = "CONVERGENCE", "no further decrease possible (damping limit)", True
            break
        if relative < config.function_tolerance:
            status, message, converged = "CONVERGENCE", (
                f"function tolerance reached (|cost change| / cost = {relative:.2e})"), True
            break
        if step_size < 1e-12:
            status, message, converged = "CONVERGENCE", "parameter tolerance reached", True
            break
        lin = timed("linearize", _linearize, problem, Q, y, G, w_smooth)
    return LMOutcome(Q, y[:G].copy(), y[G:].reshape(M, 3).copy(), converged, status, iterations,
                     initial, cost, time.perf_counter() - start, message, history, timings)


# -------------------------------------------------------------------------------------------------
def _objective(problem: EndToEndProblem, Q, y, G) -> float:
    return problem.cost(Q, y[:G], y[G:].reshape(-1, 3))


def _free(v, g, lo, hi, tolerance=1e-12):
    return ~(((v <= lo + tolerance) & (g > 0)) | ((v >= hi - tolerance) & (g < 0)))


def _second_difference_gram(F: int) -> np.ndarray:
    """The three diagonals (3, F) of D2^T D2 for the (F-2, F) second-difference matrix D2:
    row 0 the diagonal, row k the k-th off-diagonal (entry f couples f and f + k)."""
    out = np.zeros((3, F))
    for f in range(F - 2):  # residual q_f - 2 q_{f+1} + q_{f+2}
        c = (1.0, -2.0, 1.0)
        for a in range(3):
            out[0, f + a] += c[a] ** 2
            for b in range(a + 1, 3):
                out[b - a, f + a] += c[a] * c[b]
    return out


def _linearize(problem: EndToEndProblem, Q, y, G, w_smooth) -> _Linearization:
    model = problem.model
    M = model.n_markers
    m = G + 3 * M
    scales, offsets = y[:G], y[G:].reshape(M, 3)
    marker = problem.marker_index
    H_frames, g_frames, H_qy = [], [], []
    H_yy = np.zeros((m, m))
    g_y = np.zeros(m)
    for r, q in enumerate(Q):
        batch = problem.reprojection(r, q, scales, offsets)
        res, A = batch.irls_form()  # (F, C, K, 2), (F, C, K, 2, 3)
        F, K = q.shape[0], len(marker)
        # per keypoint, summed over cameras and u/v: A^T A (F, K, 3, 3) and A^T r (F, K, 3)
        A_k = A.transpose(0, 2, 1, 3, 4).reshape(F, K, -1, 3)  # (F, K, 2C, 3)
        AtA = A_k.transpose(0, 1, 3, 2) @ A_k
        b = (A_k.transpose(0, 1, 3, 2) @ res.transpose(0, 2, 1, 3).reshape(F, K, -1, 1))[..., 0]
        dq, ds, R = batch.dp_dq, batch.dp_ds, batch.R_WB
        T = AtA @ dq  # (F, K, 3, 34)
        H_f = dq.reshape(F, 3 * K, N_Q).transpose(0, 2, 1) @ T.reshape(F, 3 * K, N_Q)
        g_f = (dq.reshape(F, 3 * K, N_Q).transpose(0, 2, 1) @ b.reshape(F, 3 * K, 1))[..., 0]
        # smoothness gradient: D2^T W^2 D2 q
        if F > 2:
            e = w_smooth * (q[:-2] - 2.0 * q[1:-1] + q[2:])
            gs = np.zeros_like(q)
            gs[:-2] += w_smooth * e
            gs[1:-1] -= 2.0 * w_smooth * e
            gs[2:] += w_smooth * e
            g_f = g_f + gs
        Hqy = np.zeros((F, N_Q, m))
        Hqy[:, :, :G] = T.reshape(F, 3 * K, N_Q).transpose(0, 2, 1) @ ds.reshape(F, 3 * K, G)
        TR = T.transpose(0, 1, 3, 2) @ R  # (F, K, 34, 3): dq^T AtA R per keypoint
        for k, mk in enumerate(marker):
            Hqy[:, :, G + 3 * mk:G + 3 * mk + 3] += TR[:, k]
        Ts = AtA @ ds  # (F, K, 3, 6)
        H_yy[:G, :G] += ds.reshape(-1, G).T @ Ts.reshape(-1, G)
        SR = (Ts.transpose(0, 1, 3, 2) @ R).sum(axis=0)  # (K, 6, 3) summed over frames
        RAR = (R.transpose(0, 1, 3, 2) @ AtA @ R).sum(axis=0)  # (K, 3, 3)
        gs_y = np.einsum("fkis,fki->s", ds, b, optimize=True)
        gd_y = (R.transpose(0, 1, 3, 2) @ b[..., None])[..., 0].sum(axis=0)  # (K, 3)
        g_y[:G] += gs_y
        for k, mk in enumerate(marker):
            cols = slice(G + 3 * mk, G + 3 * mk + 3)
            H_yy[:G, cols] += SR[k]
            H_yy[cols, :G] += SR[k].T
            H_yy[cols, cols] += RAR[k]
            g_y[cols] += gd_y[k]
        H_frames.append(H_f)
        g_frames.append(g_f)
        H_qy.append(Hqy)
    # priors (linear): residual = W_p (y - y0)
    c = problem.config
    prior_w = np.r_[np.full(G, c.scale_prior_weight), np.full(3 * M, c.offset_prior_weight)]
    prior_center = np.r_[np.ones(G), np.zeros(3 * M)]
    H_yy[np.diag_indices(m)] += prior_w
    g_y += prior_w * (y - prior_center)
    return _Linearization(H_frames, g_frames, H_qy, H_yy, g_y)


def _pair_blocks(H_f: np.ndarray, Pdiag: np.ndarray, w2: np.ndarray, free: np.ndarray,
                 damping: float):
    """Block tri-diagonal form with 2-frame blocks: D (N, 68, 68), E (N, 68, 68) (E[i] couples
    block i with i - 1), and the free mask (N, 68); a dummy frame pads odd lengths."""
    F = H_f.shape[0]
    Fp = F + (F % 2)
    N = Fp // 2
    H = np.zeros((Fp, N_Q, N_Q))
    H[:F] = H_f
    p0 = np.zeros(Fp)
    p1 = np.zeros(Fp)
    p2 = np.zeros(Fp)
    p0[:F], p1[:F], p2[:F] = Pdiag
    fr = np.zeros((Fp, N_Q), bool)
    fr[:F] = free
    # damping on the free diagonal (Marquardt: relative to the diagonal, clamped)
    diag = np.einsum("fii->fi", H) + p0[:, None] * w2
    H[:, np.arange(N_Q), np.arange(N_Q)] += damping * np.clip(diag, 1e-6, 1e32)
    D = np.zeros((N, 2 * N_Q, 2 * N_Q))
    E = np.zeros((N, 2 * N_Q, 2 * N_Q))
    idx = np.arange(N_Q)
    D[:, :N_Q, :N_Q] = H[0::2]
    D[:, N_Q:, N_Q:] = H[1::2]
    D[:, idx, idx] += (p0[0::2, None] * w2)
    D[:, N_Q + idx, N_Q + idx] += (p0[1::2, None] * w2)
    D[:, N_Q + idx, idx] += p1[0::2, None] * w2  # frames (2i+1, 2i)
    D[:, idx, N_Q + idx] += p1[0::2, None] * w2
    # E[i]: rows frames (2i, 2i+1), columns frames (2i-2, 2i-1)
    E[1:, idx, N_Q + idx] = p1[1:-1:2, None] * w2  # (2i, 2i-1): p1 at 2i-1
    E[1:, idx, idx] = p2[0:-2:2, None] * w2  # (2i, 2i-2): p2 at 2i-2
    E[1:, N_Q + idx, N_Q + idx] = p2[1:-2:2, None] * w2  # (2i+1, 2i-1): p2 at 2i-1
    free2 = fr.reshape(N, 2 * N_Q)
    fixed = ~free2
    D = np.where(fixed[:, :, None] | fixed[:, None, :], 0.0, D)
    D[:, np.arange(2 * N_Q), np.arange(2 * N_Q)] += fixed
    E = np.where(fixed[:, :, None], 0.0, E)
    E[1:] = np.where(fixed[:-1][:, None, :], 0.0, E[1:])
    return D, E, free2, Fp


def _block_tridiagonal_solve(D: np.ndarray, E: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Solve the SPD block tri-diagonal system (diagonal blocks D, sub-diagonal blocks E) for
    right-hand sides B (N, b, k) by a block Cholesky recursion (LAPACK potrf / trtrs)."""
    N = D.shape[0]
    L = [None] * N
    C = [None] * N
    Y = np.empty_like(B)
    for i in range(N):
        A = D[i]
        if i > 0:
            C[i] = _trsolve(L[i - 1], E[i].T).T  # C_i = E_i L_{i-1}^{-T}
            A = A - C[i] @ C[i].T
        L[i], info = dpotrf(A, lower=1, clean=1)
        if info != 0:
            raise np.linalg.LinAlgError(f"block {i}: matrix not positive definite (potrf info {info})")
        Y[i] = _trsolve(L[i], B[i] if i == 0 else B[i] - C[i] @ Y[i - 1])
    X = np.empty_like(B)
    for i in range(N - 1, -1, -1):
        X[i] = _trsolve(L[i], Y[i] if i == N - 1 else Y[i] - C[i + 1].T @ X[i + 1], trans=1)
    return X


def _trsolve(L: np.ndarray, B: np.ndarray, trans: int = 0) -> np.ndarray:
    x, info = dtrtrs(L, B, lower=1, trans=trans)
    if info != 0:
        raise np.linalg.LinAlgError(f"singular triangular factor (trtrs info {info})")
    return x


def _solve_step(lin: _Linearization, P, w_smooth, free_q, free_y, damping):
    m = lin.H_yy.shape[0]
    w2 = w_smooth**2
    S = lin.H_yy.copy()
    S[np.diag_indices(m)] += damping * np.clip(np.diag(lin.H_yy), 1e-6, 1e32)
    rhs_y = -lin.g_y.copy()
    solved = []
    for H_f, g_f, Hqy, Pd, free in zip(lin.H_frames, lin.g_frames, lin.H_qy, P, free_q):
        F = H_f.shape[0]
        D, E, free2, Fp = _pair_blocks(H_f, Pd, w2, free, damping)
        N = Fp // 2
        Bq = np.zeros((Fp, N_Q, 1 + m))
        Bq[:F, :, 0] = np.where(free, g_f, 0.0)
        Bq[:F, :, 1:] = np.where(free[..., None] & free_y[None, None, :], Hqy, 0.0)
        X = _block_tridiagonal_solve(D, E, Bq.reshape(N, 2 * N_Q, 1 + m)).reshape(Fp, N_Q, 1 + m)[:F]
        Hqy_masked = Bq[:F, :, 1:].reshape(F * N_Q, m)
        X2 = X.reshape(F * N_Q, 1 + m)
        S -= Hqy_masked.T @ X2[:, 1:]
        rhs_y += Hqy_masked.T @ X2[:, 0]
        solved.append(X)
    fixed_y = ~free_y
    S = np.where(fixed_y[:, None] | fixed_y[None, :], 0.0, S)
    S[np.diag_indices(m)] += fixed_y
    rhs_y = np.where(free_y, rhs_y, 0.0)
    dy = cho_solve(cho_factor(S), rhs_y) if m else np.zeros(0)
    dy = np.where(free_y, dy, 0.0)
    dQ = [np.where(free, -X[:, :, 0] - X[:, :, 1:] @ dy, 0.0) for X, free in zip(solved, free_q)]
    return dQ, dy


def _predicted_decrease(lin: _Linearization, P, w_smooth, steps, step_y) -> float:
    """-(g^T d + 0.5 d^T H d) of the undamped model for the (projected) step."""
    w2 = w_smooth**2
    total = float(lin.g_y @ step_y + 0.5 * step_y @ lin.H_yy @ step_y)
    for H_f, g_f, Hqy, Pd, d in zip(lin.H_frames, lin.g_frames, lin.H_qy, P, steps):
        total += float(np.sum(g_f * d))
        quad = float(np.sum(d * (H_f @ d[..., None])[..., 0]))
        # smoothness quadratic d^T (P kron W^2) d with P's three diagonals
        quad += np.sum(Pd[0][:, None] * w2 * d * d)
        quad += 2.0 * np.sum(Pd[1][:-1, None] * w2 * d[:-1] * d[1:])
        quad += 2.0 * np.sum(Pd[2][:-2, None] * w2 * d[:-2] * d[2:])
        quad += 2.0 * float(d.ravel() @ (Hqy.reshape(-1, Hqy.shape[-1]) @ step_y))
        total += 0.5 * quad
    return -total
