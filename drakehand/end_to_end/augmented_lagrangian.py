"""The end-to-end ``MathematicalProgram`` as the user extended it, solved by an augmented
Lagrangian around the structured Levenberg-Marquardt (solver "al").

The program of :func:`~drakehand.end_to_end.program_lowering.build_program` is read back: its own
costs (reprojection per frame, smoothness, priors) are the problem's residuals, solved with the
structure of :mod:`~drakehand.end_to_end.lm_solver`; every bounding box (joint limits, held
parameters, the user's) becomes the exact box of that solver; what the user added through
Drake's API is taken as it is:

- costs: ``QuadraticCost`` (its Hessian, made positive semi-definite if it is not) and
  ``LinearCost`` exactly; any other cost by its AutoDiff gradient, with a Hessian from central
  differences of that gradient (projected onto the positive semi-definite cone);
- constraints (linear, or nonlinear evaluated with AutoDiff or the user's own gradients),
  lower <= c(x) <= upper, by the Powell-Hestenes-Rockafellar augmented Lagrangian: an equality
  row adds lambda h + mu h^2 / 2 (h = c - bound), an inequality row
  (max(0, lambda + mu h)^2 - lambda^2) / (2 mu) with h = c - upper or lower - c; the inner problem
  is solved by the structured LM with the Gauss-Newton Hessian mu J^T J of the active rows (the
  constraints' own curvature left out: on the benchmark's constraints that converged in fewer
  iterations than a partitioned SR1 estimate of it or its exact value by differences); then
  lambda <- lambda + mu h (inequalities: clipped at 0), and mu grows 10-fold when the violation
  did not fall to a quarter (and is above the tolerance). Inner solves are inexact (relative
  tolerance 1e-4, tightened 10-fold per update, never looser than the violation) until the
  constraints hold; each starts from the previous one's damping. Every LM step gets a
  second-order correction (``_UserTerms.correct_step``): per frame, the least change of the
  frame's coordinates that puts the nonlinear constraints back on their linearisation. Without
  it, a step along the constraints' tangent leaves an O(h^2) violation that the large penalty
  charges at fourth order, and LM crawled (76 LM iterations, 12 x the unconstrained fit's time
  at 450 frames with a fingertip contact; 16 and 2.3 x with it). A frame constraint's frames are
  evaluated, linearised and corrected in one batch.

Terms may couple the coordinates of frames up to the trajectory's bandwidth (2) apart and the
shared scales and offsets; new decision variables, cone and matrix constraints are refused with
a one-line error (solve those programs with SNOPT or IPOPT). The result has the KKT residuals.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.solvers import (
    BoundingBoxConstraint,
    LinearComplementarityConstraint,
    LinearConstraint,
    LinearMatrixInequalityConstraint,
    PositiveSemidefiniteConstraint,
)
from scipy.sparse import coo_matrix
from scipy.sparse.linalg import lsqr

from drakehand.end_to_end.linearization import ExtraTerms, FrameTermModels, TermModel, VariableRefs, objective_gradient
from drakehand.end_to_end.lm_solver import Bounds, solve_lm
from drakehand.end_to_end.outcome import SolverOutcome
from drakehand.end_to_end.program_lowering import EndToEndProgram
from drakehand.end_to_end.program_result import ProgramResult

#: The largest scaled gradient of the Lagrangian (``kkt["stationarity_scaled"]``) of a converged
#: solve (one variable alone could still lower the objective by s^2 / 2 of it). Without it an LM
#: that a huge penalty damps stops short and says converged (3 frames, 2 LM iterations per update:
#: 7.7e-5 above the optimum at 0.13). Converged: LM 7e-5 to 1.7e-4, "al" 9e-6 to 6e-5 (450 frames).
STATIONARITY_TOLERANCE = 1e-3

_REFUSED = (PositiveSemidefiniteConstraint, LinearMatrixInequalityConstraint, LinearComplementarityConstraint)


@dataclass
class _Layout:
    """Program variables <-> the solver's: q_index per recording (n, n_q), y_index (m,) program
    indices; refs (num_vars,) where each program variable lives."""

    q_index: list
    y_index: np.ndarray
    refs: VariableRefs
    bandwidth: int

    def gather(self, V: list, y: np.ndarray) -> np.ndarray:
        x = np.empty(len(self.refs.index))
        for index, v in zip(self.q_index, V):
            x[index] = v
        x[self.y_index] = y
        return x

    def scatter(self, x: np.ndarray) -> tuple[list, np.ndarray]:
        return [x[index] for index in self.q_index], x[self.y_index]


@dataclass
class _Term:
    """One user binding: its evaluator, program variable indices, where they live, kind
    ("quadratic", "linear", "cost", "linear_constraint", "constraint") and bounds."""

    evaluator: object
    index: np.ndarray
    at: VariableRefs
    kind: str
    description: str
    lower: np.ndarray | None = None
    upper: np.ndarray | None = None
    A: np.ndarray | None = None
    family: tuple | None = None  # (FrameConstraint, its variables' program indices (F, k), frame)

    def values(self, x: np.ndarray, jacobian: bool = True):
        """Constraint rows c (rows,) and d c / d x (rows, k), or the cost's value and gradient (k,)."""
        if self.family is not None:  # every frame of a frame constraint in one call
            constraint, index, f = self.family
            c, J = constraint.evaluate_all(x, index)
            return c[f], J[f]
        xb = x[self.index]
        if self.kind == "quadratic":
            Q, b = self.evaluator.Q(), self.evaluator.b()
            return 0.5 * xb @ Q @ xb + b @ xb + self.evaluator.c(), Q @ xb + b
        if self.kind == "linear":
            a = self.evaluator.a()
            return float(a @ xb + self.evaluator.b()), a
        if self.kind == "linear_constraint":
            return self.A @ xb, self.A
        if not jacobian:
            out = np.asarray(self.evaluator.Eval(xb), float).ravel()
            return (float(out[0]), None) if self.kind == "cost" else (out, None)
        out = np.atleast_1d(self.evaluator.Eval(InitializeAutoDiff(xb)))
        value = ExtractValue(out).ravel()
        J = ExtractGradient(out).reshape(len(value), -1)
        if J.shape[1] != len(xb):  # constant rows carry no derivatives
            J = np.zeros((len(value), len(xb)))
        return (float(value[0]), J[0]) if self.kind == "cost" else (value, J)

    def hessian(self, x: np.ndarray) -> np.ndarray:
        """A cost's Hessian (k, k), positive semi-definite."""
        if self.kind == "quadratic":
            H = self.evaluator.Q()
            return H if self.evaluator.is_convex() else _psd(H)
        if self.kind == "linear":
            return np.zeros((len(self.index), len(self.index)))
        H = np.empty((len(self.index), len(self.index)))
        x = x.copy()
        for i, j in enumerate(self.index):  # central differences of the AutoDiff gradient
            h = 1e-6 * max(1.0, abs(x[j]))
            x[j] += h
            up = self.values(x)[1]
            x[j] -= 2 * h
            down = self.values(x)[1]
            x[j] += h
            H[:, i] = (up - down) / (2 * h)
        return _psd(0.5 * (H + H.T))


def _psd(H: np.ndarray) -> np.ndarray:
    w, U = np.linalg.eigh(H)
    return (U * np.maximum(w, 0.0)) @ U.T


@dataclass
class _ConstraintGroup:
    """Constraint terms evaluated together: every frame of one frame constraint (one call of its
    function), or one other constraint. ``terms`` (B,) their positions in the user's constraint
    list, bounds (B, rows), multipliers of the upper / lower bound rows (B, rows) (>= 0; equality
    rows in ``lam_upper``); ``at`` the first term's variables, ``frames`` (B,) each term's frame
    when its coordinates lie in one frame (else None)."""

    terms: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    at: VariableRefs
    frames: np.ndarray | None
    evaluate: object  # x -> (c (B, rows), J (B, rows, k))
    index: np.ndarray  # (B, k) program indices of each term's variables
    nonlinear: bool
    lam_upper: np.ndarray = None
    lam_lower: np.ndarray = None

    def __post_init__(self):
        self.lam_upper, self.lam_lower = np.zeros_like(self.lower), np.zeros_like(self.lower)

    def set_multipliers(self, lam: np.ndarray) -> None:
        """From signed multipliers (B, rows) (``ProgramResult.multipliers``' sign: > 0 holds the
        upper bound, < 0 the lower)."""
        equal = self.lower == self.upper
        self.lam_upper = np.where(equal, lam, np.maximum(lam, 0.0))
        self.lam_lower = np.where(equal, 0.0, np.maximum(-lam, 0.0))


def _constraint_groups(constraints: list) -> list:
    families: dict = {}
    groups = []
    for i, t in enumerate(constraints):
        if t.family is not None:
            families.setdefault(id(t.family[0]), []).append(i)
            continue
        q = t.at.recording >= 0
        frames = np.array([t.at.frame[q][0]]) if q.any() and np.ptp(t.at.frame[q]) == 0 else None
        groups.append(_ConstraintGroup(np.array([i]), t.lower[None], t.upper[None], t.at, frames,
                                       lambda x, t=t: tuple(a[None] for a in t.values(x)), t.index[None],
                                       t.kind == "constraint"))
    for members in families.values():
        terms = [constraints[i] for i in members]
        constraint, index, _ = terms[0].family
        rows = np.array([t.family[2] for t in terms])
        q = terms[0].at.recording >= 0
        single = q.any() and all(np.ptp(t.at.frame[q]) == 0 for t in terms)
        groups.append(_ConstraintGroup(
            np.array(members), np.stack([t.lower for t in terms]), np.stack([t.upper for t in terms]),
            terms[0].at, np.array([t.at.frame[q][0] for t in terms]) if single else None,
            lambda x, constraint=constraint, index=index, rows=rows: tuple(
                a[rows] for a in constraint.evaluate_all(x, index)), index[rows], True))
    return groups


def _penalty_rows(lower, upper, c, lam_u, lam_l, mu: float):
    """Per row (any shape, all alike): the augmented Lagrangian's value, d/dc and d2/dc2."""
    equal = lower == upper
    h = np.where(equal, c - np.where(equal, upper, 0.0), 0.0)
    value = np.where(equal, lam_u * h + 0.5 * mu * h**2, 0.0)
    slope = np.where(equal, lam_u + mu * h, 0.0)
    curvature = np.where(equal, mu, 0.0)
    for sign, bound, lam in ((1.0, upper, lam_u), (-1.0, lower, lam_l)):
        rows = ~equal & np.isfinite(bound)
        h = np.where(rows, sign * (c - np.where(rows, bound, 0.0)), 0.0)
        shifted = np.where(rows, np.maximum(0.0, lam + mu * h), 0.0)
        value += np.where(rows, (shifted**2 - lam**2) / (2 * mu), 0.0)
        slope += sign * shifted
        curvature += np.where(shifted > 0, mu, 0.0)
    return value, slope, curvature


class _UserTerms(ExtraTerms):
    """The user's costs and the augmented Lagrangian of the user's constraints, at multipliers
    (per constraint group) and penalty ``mu``; the frames of a frame constraint are evaluated and
    linearised in one batch."""

    def __init__(self, layout: _Layout, costs: list, constraints: list, penalty: float):
        self.layout, self.costs, self.constraints, self.penalty = layout, costs, constraints, penalty
        self.groups = _constraint_groups(constraints)
        self._linearized = (None, [])

    def cost(self, V: list, y: np.ndarray) -> float:
        x = self.layout.gather(V, y)
        total = sum(t.values(x, jacobian=False)[0] for t in self.costs)
        for g, c in zip(self.groups, self.constraint_values(x)):
            total += float(_penalty_rows(g.lower, g.upper, c, g.lam_upper, g.lam_lower, self.penalty)[0].sum())
        return float(total)

    def linearize(self, V: list, y: np.ndarray) -> list:
        x = self.layout.gather(V, y)
        out = [TermModel(t.at, t.values(x)[1], t.hessian(x)) for t in self.costs]
        pieces = []
        for g in self.groups:
            c, J = g.evaluate(x)
            _, slope, curvature = _penalty_rows(g.lower, g.upper, c, g.lam_upper, g.lam_lower, self.penalty)
            live = np.flatnonzero(np.any(slope != 0, axis=1) | np.any(curvature != 0, axis=1))
            if not len(live):
                continue
            # Gauss-Newton: mu J^T J of the active rows
            gradient = np.einsum("brk,br->bk", J[live], slope[live])
            hessian = np.einsum("brk,br,brl->bkl", J[live], curvature[live], J[live])
            if g.frames is not None:
                out.append(FrameTermModels(g.at, g.frames[live], gradient, hessian))
            else:
                out += [TermModel(self.constraints[g.terms[b]].at, gradient[k], hessian[k]) for k, b in enumerate(live)]
            pieces.append((g, live, c[live], J[live], curvature[live] > 0))
        self._linearized = (x, pieces)
        return out

    def correct_step(self, V, y, V_new, y_new, H_frames, free):
        """The second-order correction of a step: each frame's coordinates move by the least
        change in the metric of the frame's Gauss-Newton block W that puts the active rows of
        the nonlinear constraints within that frame back where the linearisation predicted
        them, d = -W^-1 A^T (A W^-1 A^T)^-1 e (A the rows' Jacobian on the frame's free
        coordinates, e = c(x_new) - c(x) - J (x_new - x)). Without it, a step along the
        constraints' tangent leaves a second-order violation that the penalty (large near
        convergence) charges at fourth order, and LM crawls."""
        x0, pieces = self._linearized
        pieces = [p for p in pieces if p[0].nonlinear and p[0].frames is not None]
        if not pieces:
            return None
        x1 = self.layout.gather(V_new, y_new)
        stacks: dict = {}  # recording -> [(frames (B,), columns (k_q,), A (B, rows, k_q), e (B, rows))]
        for g, live, c, J, active in pieces:
            q = np.flatnonzero(g.at.recording >= 0)
            index = g.index[live]
            e = g.evaluate(x1)[0][live] - c - np.einsum("brk,bk->br", J, x1[index] - x0[index])
            A = np.where(active[:, :, None], J[:, :, q], 0.0)
            stacks.setdefault(int(g.at.recording[q[0]]), []).append((g.frames[live], g.at.index[q], A,
                                                                     np.where(active, e, 0.0)))
        V_out = [v.copy() for v in V_new]
        for r, parts in stacks.items():
            n, n_q = V_new[r].shape
            counts = np.zeros(n, int)
            placed = []
            for frames, cols, A, e in parts:  # the rows of every piece, stacked per frame
                start = counts[frames].copy()
                counts[frames] += A.shape[1]
                placed.append((frames, cols, A, e, start))
            frames_all = np.flatnonzero(counts)
            where = np.full(n, -1)
            where[frames_all] = np.arange(len(frames_all))
            R = int(counts.max())
            A_all = np.zeros((len(frames_all), R, n_q))
            e_all = np.zeros((len(frames_all), R))
            for frames, cols, A, e, start in placed:
                b = where[frames]
                rows = start[:, None] + np.arange(A.shape[1])
                np.add.at(A_all, (b[:, None, None], rows[:, :, None], cols[None, None, :]), A)
                e_all[b[:, None], rows] = e
            held = ~free[r][frames_all]
            A_all = np.where(held[:, None, :], 0.0, A_all)
            W = H_frames[r][0][frames_all].copy()
            diagonal = np.einsum("bii->bi", W)
            W[:, np.arange(n_q), np.arange(n_q)] += 1e-9 * np.maximum(diagonal, 1e-12)
            W = np.where(held[:, :, None] | held[:, None, :], 0.0, W)
            W[:, np.arange(n_q), np.arange(n_q)] += held
            WA = np.linalg.solve(W, A_all.transpose(0, 2, 1))  # (B, n_q, R)
            S = A_all @ WA
            empty = ~np.any(A_all != 0.0, axis=2)  # rows no free coordinate moves (or padding)
            S[:, np.arange(R), np.arange(R)] += np.where(empty, 1.0, 0.0)
            try:
                multipliers = np.linalg.solve(S, np.where(empty, 0.0, e_all)[:, :, None])
            except np.linalg.LinAlgError:
                continue
            V_out[r][frames_all] -= (WA @ multipliers)[:, :, 0]
        return V_out

    def constraint_values(self, x: np.ndarray) -> list:
        """Per constraint group, its rows' values c (B, rows) at the program's variables x."""
        return [g.evaluate(x)[0] for g in self.groups]

    def row_violations(self, values: list) -> list:
        """Per user constraint (in the program's order), (rows,) max(c - upper, lower - c, 0)
        (the constraints' units)."""
        return self._per_constraint([np.maximum(np.maximum(c - g.upper, g.lower - c), 0.0)
                                     for g, c in zip(self.groups, values)])

    def _per_constraint(self, per_group: list) -> list:
        """Per group arrays (B, rows) -> per user constraint (rows,), in the program's order."""
        out = [None] * len(self.constraints)
        for g, values in zip(self.groups, per_group):
            for b, i in enumerate(g.terms):
                out[i] = values[b]
        return out

    def infeasibility(self, values: list) -> float:
        """max over rows of |h| (equalities) and |max(h, -lambda / mu)| (inequalities): zero
        exactly at a feasible point where every row with a multiplier is active."""
        worst = 0.0
        for g, c in zip(self.groups, values):
            equal = g.lower == g.upper
            rows = [np.abs(c - g.upper)[equal]]
            for h, lam, bound in ((c - g.upper, g.lam_upper, g.upper), (g.lower - c, g.lam_lower, g.lower)):
                finite = ~equal & np.isfinite(bound)
                rows.append(np.abs(np.maximum(h[finite], -lam[finite] / self.penalty)))
            worst = max(worst, float(np.concatenate(rows).max(initial=0.0)))
        return worst

    def update_multipliers(self, values: list) -> None:
        mu = self.penalty
        for g, c in zip(self.groups, values):
            equal = g.lower == g.upper
            with np.errstate(invalid="ignore"):
                up = g.lam_upper + mu * (c - g.upper)
                up = np.where(equal, up, np.maximum(0.0, up))
                low = np.maximum(0.0, g.lam_lower + mu * (g.lower - c))
            g.lam_upper = np.where(np.isfinite(g.upper), up, 0.0)
            g.lam_lower = np.where(~equal & np.isfinite(g.lower), low, 0.0)

    def least_squares_multipliers(self, x: np.ndarray, gradient: np.ndarray, free: np.ndarray,
                                  active_within: float) -> None:
        """Set the multipliers to the least-squares solution of gradient + J^T lambda = 0 on the
        ``free`` variables (x, gradient (num_vars,): the objective's without the constraints),
        over the rows that hold (equalities, inequalities within ``active_within`` of a bound or
        with a multiplier); an inequality's multiplier of the wrong sign is 0, the other rows' 0."""
        pieces, start = [], 0
        for g in self.groups:
            c, J = g.evaluate(x)
            equal = g.lower == g.upper
            at_upper = ~equal & ((np.abs(c - g.upper) <= active_within) | (g.lam_upper > 0))
            at_lower = ~equal & ~at_upper & ((np.abs(c - g.lower) <= active_within) | (g.lam_lower > 0))
            b, r = np.nonzero(equal | at_upper | at_lower)
            pieces.append((g, b, r, J[b, r], equal[b, r], at_upper[b, r], start))
            start += len(b)
        if not start:
            return
        rows = np.concatenate([np.repeat(np.arange(len(b)) + s0, g.index.shape[1]) for g, b, *_, s0 in pieces])
        cols = np.concatenate([g.index[b].ravel() for g, b, *_ in pieces])
        values = np.concatenate([J.ravel() for _, _, _, J, *_ in pieces])
        values = np.where(free[cols], values, 0.0)
        A = coo_matrix((values, (cols, rows)), shape=(len(x), start)).tocsr()  # J^T on the free variables
        lam = lsqr(A, -np.where(free, gradient, 0.0), atol=1e-14, btol=1e-14, iter_lim=10 * start)[0]
        for g, b, r, _, equal, upper, s0 in pieces:
            value = lam[s0:s0 + len(b)]
            signed = np.zeros_like(g.lower)  # rows that do not hold, and wrong signs: 0
            signed[b, r] = np.where(equal, value, np.where(upper, np.maximum(value, 0.0), np.minimum(value, 0.0)))
            g.set_multipliers(signed)

    def multipliers(self) -> list:
        """Per user constraint (in the program's order), (rows,) lambda_upper - lambda_lower."""
        return self._per_constraint([g.lam_upper - g.lam_lower for g in self.groups])

    def complementarity(self, values: list) -> float:
        """max |lambda x distance to the bound it holds| over inequality rows."""
        worst = 0.0
        for g, c in zip(self.groups, values):
            lam = g.lam_upper - g.lam_lower
            holding = (g.lower != g.upper) & (lam != 0)
            gap = np.where(holding, np.where(lam > 0, g.upper - c, c - g.lower), 0.0)  # finite where it holds
            worst = max(worst, float(np.abs(lam * gap).max(initial=0.0)))
        return worst


class _Lagrangian(ExtraTerms):
    """The user's costs plus sum lambda c (for the KKT residual)."""

    def __init__(self, terms: _UserTerms):
        self.terms = terms

    def cost(self, V, y) -> float:
        return 0.0

    def linearize(self, V, y) -> list:
        x = self.terms.layout.gather(V, y)
        out = [TermModel(t.at, t.values(x)[1], np.zeros((len(t.index),) * 2)) for t in self.terms.costs]
        for t, lam in zip(self.terms.constraints, self.terms.multipliers()):
            out.append(TermModel(t.at, t.values(x)[1].T @ lam, np.zeros((len(t.index),) * 2)))
        return out


def solve_augmented_lagrangian(program: EndToEndProgram, *, constraint_tolerance: float = 1e-8,
                               max_outer_iterations: int = 30, inner_tolerance: float | None = None,
                               max_iterations: int | None = None, initial_penalty: float | None = None,
                               verbose: bool = False) -> ProgramResult:
    """Solve the program from its initial guess (``program.set_initial_guess``).

    Args:
        constraint_tolerance: the largest violation accepted (the constraints' units, e.g. m).
        max_outer_iterations: multiplier updates.
        inner_tolerance: the structured LM's relative function tolerance in the inner solves
            once the constraints hold (looser before); default 1e-8, without user constraints
            the config's.
            At 450 frames 1e-8 ends within 1e-7 of the cost 1e-12 reaches (contact 5e-9,
            aperture 9e-8, on_surface 3e-7) in 13-14 LM iterations instead of 16-25 at 1e-10
            (``tools/bench_program.py``); the stop also needs the Lagrangian's scaled gradient
            below ``STATIONARITY_TOLERANCE``.
        max_iterations: LM iterations per inner solve (default: the config's).
        initial_penalty: instead of 2 max(f0, 1) / sum(violations^2) (clipped to 1e2..1e12). A
            large one makes the LM crawl: the fingertip on the ball's surface at 450 frames took
            100 LM iterations from 1e2, 442 from 1e4 and 1197 (unfinished) from 1e5.

    Raises:
        ValueError: for what the structured solver cannot take (new decision variables, cone or
            matrix constraints, terms over frames further apart than the bandwidth), or no
            initial guess.
    """
    prog, problem = program.prog, program.problem
    layout = _layout(program)
    costs, constraints = _user_terms(program, layout)
    bounds, lower, upper = _box(program, layout)
    x0 = prog.GetInitialGuess(prog.decision_variables())
    if not np.all(np.isfinite(x0)):
        missing = [prog.decision_variable(i).get_name() for i in np.flatnonzero(~np.isfinite(x0))[:3]]
        raise ValueError(f"program: no initial guess for {', '.join(missing)}, ... (set_initial_guess)")
    V, y = layout.scatter(np.clip(x0, lower, upper))
    G = problem.model.n_scale_groups
    user_costs = _UserTerms(layout, costs, [], 1.0)

    def objective(V, y) -> float:  # the program's: the problem's plus the user's costs
        return problem.cost(V, y[:G], y[G:].reshape(-1, 3)) + user_costs.cost(V, y)

    f0 = objective(V, y)
    terms = _UserTerms(layout, costs, constraints, 1.0)
    values = terms.constraint_values(layout.gather(V, y))
    infeasible = terms.infeasibility(values)
    squares = sum(float(np.sum(v**2)) for v in terms.row_violations(values))
    terms.penalty = float(np.clip(2.0 * max(f0, 1.0) / max(squares, 1e-12), 1e2, 1e12)) if initial_penalty is None \
        else float(initial_penalty)
    total_iterations, seconds, history, outer = 0, 0.0, [], 0
    inner, checked = None, None
    if inner_tolerance is None:
        inner_tolerance = 1e-8 if constraints else problem.config.function_tolerance
    tolerance = inner_tolerance
    for outer in range(1, max_outer_iterations + 1):
        if constraints:  # inexact inner solves while far from feasible, then the full tolerance
            tolerance = inner_tolerance if infeasible <= constraint_tolerance else max(
                inner_tolerance, min(1e-4 * 0.1 ** (outer - 1), infeasible))
        inner = solve_lm(problem, V, y[:G], y[G:].reshape(-1, 3), terms=terms, bounds=bounds,
                         function_tolerance=tolerance,
                         initial_damping=1e-4 if inner is None else float(np.clip(inner.details["damping"], 1e-9,
                                                                                  1e-4)),
                         max_iterations=max_iterations, verbose=verbose)
        total_iterations += inner.iterations
        seconds += inner.seconds
        V, y = inner.q, np.r_[inner.scales, inner.offsets.ravel()]
        values = terms.constraint_values(layout.gather(V, y))
        previous, infeasible = infeasible, terms.infeasibility(values)
        history.append(inner.final_cost)
        if verbose:
            print(f"outer {outer}: infeasibility {infeasible:.3e}, penalty {terms.penalty:.2e}, "
                  f"{inner.iterations} LM iterations, {inner.message}")
        if not constraints:
            break
        terms.update_multipliers(values)
        if terms.infeasibility(values) <= constraint_tolerance and inner.converged and tolerance <= inner_tolerance:
            final = objective(V, y)
            checked = (V, y, *_stationarity(problem, V, y, _Lagrangian(terms), user_costs, bounds, final))
            if checked[3] <= STATIONARITY_TOLERANCE:
                break
            # feasible, not stationary: the first-order update stalled (h ~ 0 under a large penalty)
            g_v, g_y, _, _ = objective_gradient(problem, V, y, user_costs)
            x = layout.gather(V, y)
            free = (lower < upper) & (x > lower + 1e-12) & (x < upper - 1e-12)
            terms.least_squares_multipliers(x, layout.gather(g_v, g_y), free, 10 * constraint_tolerance)
            checked = (V, y, *_stationarity(problem, V, y, _Lagrangian(terms), user_costs, bounds, final))
            if checked[3] <= STATIONARITY_TOLERANCE:
                break
            continue
        if infeasible > max(0.25 * previous, constraint_tolerance):
            terms.penalty *= 10.0
    x = layout.gather(V, y)
    per_constraint = [float(v.max(initial=0.0)) for v in terms.row_violations(values)]
    violation = max(per_constraint, default=0.0)
    final = objective(V, y)
    if checked is not None and checked[0] is V and checked[1] is y:  # computed at this point
        stationarity, scaled = checked[2:]
    else:
        stationarity, scaled = _stationarity(problem, V, y, _Lagrangian(terms), user_costs, bounds, final)
    kkt = _kkt(terms, values, stationarity, scaled)
    # feasible: within the tolerance and no multiplier the penalty still moves a row by more (unless
    # the multipliers were set at this point, by least squares, which the stationarity checks)
    settled = checked is not None and checked[0] is V and checked[1] is y
    feasible = (violation if settled else terms.infeasibility(values)) <= constraint_tolerance
    stationary = scaled <= STATIONARITY_TOLERANCE
    converged = bool(inner.converged and feasible and stationary)
    if converged:
        status = "CONVERGENCE"
        message = (f"{inner.message}; constraint violation {violation:.1e} <= {constraint_tolerance:.0e}"
                   if constraints else inner.message)
    elif not feasible:
        status = "INFEASIBLE_OR_NOT_CONVERGED"
        message = (f"constraint violation {violation:.1e} > {constraint_tolerance:.0e} after {outer} "
                   f"multiplier updates (penalty {terms.penalty:.1e})")
    elif not stationary:
        status = "NO_CONVERGENCE"
        message = (f"not stationary: the Lagrangian's scaled gradient {scaled:.1e} > {STATIONARITY_TOLERANCE:.0e} "
                   f"(inner solve: {inner.message})")
    else:
        status, message = inner.status, f"inner solve: {inner.message}"
    outcome = SolverOutcome("al", [problem.coordinates(r, v) for r, v in enumerate(V)], y[:G].copy(),
                            y[G:].reshape(-1, 3).copy(), converged, status, total_iterations, f0, final,
                            seconds, message, history,
                            details={"outer_iterations": outer, "penalty": terms.penalty, "kkt": kkt,
                                     "max_violation_per_constraint": per_constraint})
    index = {prog.decision_variable(i).get_id(): i for i in range(prog.num_vars())}
    return ProgramResult(outcome, x, terms.multipliers(), _index=index)


def kkt_residuals(program: EndToEndProgram, x: np.ndarray, multipliers: list) -> dict:
    """The KKT residuals (as ``ProgramResult.kkt``) of the program at x (num_vars,), with
    ``multipliers`` per user constraint (``ProgramResult.multipliers``' order and sign), e.g. of a
    solution another solver found. Raises ValueError for programs solver "al" cannot read."""
    problem = program.problem
    layout = _layout(program)
    costs, constraints = _user_terms(program, layout)
    bounds, lower, upper = _box(program, layout)
    terms = _UserTerms(layout, costs, constraints, 1.0)
    for g in terms.groups:
        g.set_multipliers(np.stack([np.asarray(multipliers[i], float).reshape(g.lower.shape[1:]) for i in g.terms]))
    x = np.clip(np.asarray(x, float), lower, upper)
    V, y = layout.scatter(x)
    G = problem.model.n_scale_groups
    user_costs = _UserTerms(layout, costs, [], 1.0)
    objective = problem.cost(V, y[:G], y[G:].reshape(-1, 3)) + user_costs.cost(V, y)
    return _kkt(terms, terms.constraint_values(x),
                *_stationarity(problem, V, y, _Lagrangian(terms), user_costs, bounds, objective))


def _kkt(terms: _UserTerms, values: list, stationarity: float, scaled: float) -> dict:
    """``ProgramResult.kkt`` from the stationarity and the constraints' values per group."""
    return {"stationarity": stationarity, "stationarity_scaled": scaled,
            "primal": max((float(v.max(initial=0.0)) for v in terms.row_violations(values)), default=0.0),
            "complementarity": terms.complementarity(values)}


def _stationarity(problem, V, y, lagrangian, curvature_terms, bounds: Bounds, objective: float):
    """(max |g_i|, max |g_i| / sqrt(H_ii objective)) over the variables not held at a bound, g the
    gradient of the problem's objective plus ``lagrangian``, H the Gauss-Newton Hessian with
    ``curvature_terms`` (the second: the square root of twice the relative decrease a step of
    variable i alone could still make)."""
    g_v, g_y, d_v, d_y = objective_gradient(problem, V, y, lagrangian)  # its Hessians are zero
    if curvature_terms.costs:  # the user's costs' curvature too
        _, _, d_v, d_y = objective_gradient(problem, V, y, curvature_terms)
    absolute = scaled = 0.0
    for g, d, v, lo, hi in [*zip(g_v, d_v, V, bounds.v_lower, bounds.v_upper),
                            (g_y, d_y, y, bounds.y_lower, bounds.y_upper)]:
        held = (lo >= hi) | ((v <= lo + 1e-12) & (g > 0)) | ((v >= hi - 1e-12) & (g < 0))
        g = np.abs(np.where(held, 0.0, g))
        absolute = max(absolute, float(g.max(initial=0.0)))
        scaled = max(scaled, float((g / np.sqrt(np.maximum(d, 1e-300) * max(objective, 1e-300))).max(initial=0.0)))
    return absolute, scaled


def _layout(program: EndToEndProgram) -> _Layout:
    prog, problem = program.prog, program.problem
    model = problem.model
    G, M = model.n_scale_groups, model.n_markers
    n = prog.num_vars()
    recording, frame, index = np.full(n, -2), np.full(n, -1), np.full(n, -1)
    q_index = []
    for r, q in enumerate(program.q):
        at = np.asarray(prog.FindDecisionVariableIndices(q.ravel()), int).reshape(q.shape)
        q_index.append(at)
        recording[at] = r
        frame[at] = np.arange(q.shape[0])[:, None]
        index[at] = np.arange(q.shape[1])[None, :]
    y_index = np.asarray(prog.FindDecisionVariableIndices(np.r_[program.scales, program.offsets.ravel()]), int)
    recording[y_index] = -1
    index[y_index] = np.arange(G + 3 * M)
    unknown = np.flatnonzero(recording == -2)
    if len(unknown):
        names = ", ".join(prog.decision_variable(int(i)).get_name() for i in unknown[:3])
        raise ValueError(f"program: decision variables the end-to-end problem does not have ({names}"
                         f"{', ...' if len(unknown) > 3 else ''}): solver 'al' fits the problem's own "
                         "variables; solve with 'snopt' or 'ipopt'")
    bandwidth = min(b.bandwidth for b in problem.bases)
    return _Layout(q_index, y_index, VariableRefs(recording, frame, index), bandwidth)


def _binding_term(program: EndToEndProgram, layout: _Layout, binding, kind: str) -> _Term:
    index = np.asarray(program.prog.FindDecisionVariableIndices(binding.variables()), int)
    refs = layout.refs
    at = VariableRefs(refs.recording[index], refs.frame[index], refs.index[index])
    evaluator = binding.evaluator()
    description = evaluator.get_description() or type(evaluator).__name__
    q = at.recording >= 0
    if q.any():
        if len(np.unique(at.recording[q])) > 1:
            raise ValueError(f"program: {kind} '{description}' couples recordings; solver 'al' takes terms "
                             "within one recording (solve with 'snopt' or 'ipopt')")
        span = int(at.frame[q].max() - at.frame[q].min())
        if span > layout.bandwidth:
            raise ValueError(f"program: {kind} '{description}' couples frames {span} apart; solver 'al' takes "
                             f"terms over at most {layout.bandwidth + 1} consecutive frames (solve with 'snopt' "
                             "or 'ipopt')")
    return _Term(evaluator, index, at, kind, description)


def _user_terms(program: EndToEndProgram, layout: _Layout) -> tuple[list, list]:
    prog = program.prog
    own_generic, own_quadratic = program.own_costs
    generic, quadratic, linear = prog.generic_costs(), prog.quadratic_costs(), prog.linear_costs()
    if len(prog.GetAllCosts()) != len(generic) + len(quadratic) + len(linear):
        kinds = sorted({type(b.evaluator()).__name__ for b in prog.GetAllCosts()}
                       - {"QuadraticCost", "LinearCost"} - {type(b.evaluator()).__name__ for b in generic})
        raise ValueError(f"program: costs of kind {', '.join(kinds)} are not taken by solver 'al' (use quadratic, "
                         "linear or generic costs, or solve with 'snopt' or 'ipopt')")
    costs = [_binding_term(program, layout, b, "cost") for b in generic[own_generic:]]
    costs += [_binding_term(program, layout, b, "quadratic") for b in quadratic[own_quadratic:]]
    costs += [_binding_term(program, layout, b, "linear") for b in linear]
    constraints = []
    families = {}
    for constraint in program.frame_constraints.values():
        index = np.asarray(prog.FindDecisionVariableIndices(constraint.variables.ravel()), int).reshape(
            constraint.variables.shape)
        families.update({f"{constraint.name}[{f}]": (constraint, index, f) for f in range(len(index))})
    for binding in prog.GetAllConstraints():
        evaluator = binding.evaluator()
        if isinstance(evaluator, BoundingBoxConstraint):
            continue
        if isinstance(evaluator, _REFUSED):
            raise ValueError(f"program: {type(evaluator).__name__} '{evaluator.get_description()}' is not taken by "
                             "solver 'al' (solve with 'snopt' or 'ipopt')")
        linear_rows = isinstance(evaluator, LinearConstraint)
        term = _binding_term(program, layout, binding, "linear_constraint" if linear_rows else "constraint")
        term.lower = np.asarray(evaluator.lower_bound(), float)
        term.upper = np.asarray(evaluator.upper_bound(), float)
        if linear_rows:
            term.A = np.asarray(evaluator.GetDenseA(), float)
        term.family = families.get(evaluator.get_description())
        if term.family is not None and not np.array_equal(term.family[1][term.family[2]], term.index):
            raise ValueError(f"program: constraint '{term.description}' is not on its frame constraint's variables")
        constraints.append(term)
    return costs, constraints


def _box(program: EndToEndProgram, layout: _Layout) -> tuple[Bounds, np.ndarray, np.ndarray]:
    """Every bounding box intersected: the solver's Bounds and (num_vars,) lower, upper."""
    prog = program.prog
    lower, upper = np.full(prog.num_vars(), -np.inf), np.full(prog.num_vars(), np.inf)
    for binding in prog.bounding_box_constraints():
        index = np.asarray(prog.FindDecisionVariableIndices(binding.variables()), int)
        e = binding.evaluator()
        np.maximum.at(lower, index, np.asarray(e.lower_bound(), float))
        np.minimum.at(upper, index, np.asarray(e.upper_bound(), float))
    bad = np.flatnonzero(lower > upper)
    if len(bad):
        raise ValueError(f"program: bounding boxes of {prog.decision_variable(int(bad[0])).get_name()} do not "
                         f"intersect (lower {lower[bad[0]]:g} > upper {upper[bad[0]]:g})")
    v_lo, y_lo = layout.scatter(lower)
    v_hi, y_hi = layout.scatter(upper)
    return Bounds(v_lo, v_hi, y_lo, y_hi), lower, upper
