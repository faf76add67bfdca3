"""Structured Levenberg-Marquardt for :class:`EndToEndProblem` (the default solver): the outer loop.

The same residuals as the Ceres and MathematicalProgram lowerings, solved with the structure of
the problem in mind:

- the Gauss-Newton model (:mod:`~drakehand.end_to_end.linearization`) uses Ceres' treatment of
  robust losses (for Huber and Cauchy, whose rho'' <= 0, the residuals and Jacobians are scaled by
  sqrt(rho')), and the exact robust cost decides whether a step is accepted;
- the step (:mod:`~drakehand.end_to_end.step_system`) factors each recording's block banded
  trajectory Hessian by a block Cholesky recursion and solves the shared scales and offsets by a
  Schur complement over all recordings; with two arms it decouples the arms from the thorax and
  runs preconditioned conjugate gradients;
- bounds are exact: variables at a bound whose gradient points outward are held for the step, and
  steps are projected onto the box; when the projection leaves no predicted decrease, the
  variables it clipped are moved to their bounds and held, and the others solved again (at most
  three times per step);
- the free set, the gain ratio's acceptance and Nielsen's damping update are those of every least
  squares of the package (``drakehand.base.bounded_lm``).

One iteration: the free sets at the current linearisation, :func:`_damped_step` (steps at growing
damping until one is accepted, or the Newton decrement says the point is optimal), the stop test
(:func:`_stop_reason`), the next linearisation.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from drakehand.base.bounded_lm import ACCEPTED_RATIO, NielsenDamping, free_mask, gain_ratio
from drakehand.end_to_end.linearization import (
    ExtraTerms,
    Linearization,
    hessian_product,
    linearize,
    objective,
    predicted_decrease,
    step_blocks,
)
from drakehand.end_to_end.outcome import SolverOutcome
from drakehand.end_to_end.problem import EndToEndProblem
from drakehand.end_to_end.step_system import solve_step

REFINEMENTS = 3  # active-set refinements of a step the projection spoiled


@dataclass(frozen=True)
class Bounds:
    """The box of the variables in the solver's layout: per recording (n, n_coordinates) lower
    and upper trajectory bounds, and (n_scale_groups + 3 n_markers,) shared bounds (scales, then
    the offsets marker by marker)."""

    v_lower: list
    v_upper: list
    y_lower: np.ndarray
    y_upper: np.ndarray


@dataclass
class _Box:
    """The variables' box and the start inside it: per recording V, v_lo, v_hi (n, n_q); the shared
    y, y_lo, y_hi (m,) and y_fitted (m,) (False: held at its start whatever its bounds)."""

    V: list
    v_lo: list
    v_hi: list
    y: np.ndarray
    y_lo: np.ndarray
    y_hi: np.ndarray
    y_fitted: np.ndarray

    def project(self, dV: list, dy: np.ndarray) -> tuple:
        """(V + dV, y + dy) clipped to the box, and whether the clip changed the step."""
        V_new = [np.clip(v + d, lo, hi) for v, d, lo, hi in zip(self.V, dV, self.v_lo, self.v_hi)]
        y_new = np.where(self.y_fitted, np.clip(self.y + dy, self.y_lo, self.y_hi), self.y)
        clipped = not (all(np.array_equal(vn, v + d) for vn, v, d in zip(V_new, self.V, dV))
                       and np.array_equal(y_new, np.where(self.y_fitted, self.y + dy, self.y)))
        return V_new, y_new, clipped

    def free_sets(self, lin: Linearization) -> tuple:
        """Per recording (n, n_q) and (m,): the variables a step may move at ``lin``'s gradient."""
        free_v = [free_mask(v, g, lo, hi) for v, g, lo, hi in zip(self.V, lin.g_vars, self.v_lo, self.v_hi)]
        return free_v, self.y_fitted & free_mask(self.y, lin.g_y, self.y_lo, self.y_hi)


class _Profile:
    """Seconds and calls per phase (linearize, linear_solve, cost_evaluation), in total and per
    iteration (the first entry: the start; an iteration's linearisation is the one at its accepted
    point, for the next step)."""

    PHASES = ("linearize", "linear_solve", "cost_evaluation")

    def __init__(self):
        self.totals = dict.fromkeys(self.PHASES, 0.0)
        self.per_iteration = []
        self.next_iteration()

    def next_iteration(self) -> None:
        self.per_iteration.append({**dict.fromkeys(self.PHASES, 0.0), **{f"{k}_calls": 0 for k in self.PHASES}})

    def timed(self, phase: str, fun, *args):
        t0 = time.perf_counter()
        out = fun(*args)
        seconds = time.perf_counter() - t0
        self.totals[phase] += seconds
        self.per_iteration[-1][phase] += seconds
        self.per_iteration[-1][f"{phase}_calls"] += 1
        return out


@dataclass
class _StepOutcome:
    """What one iteration's damped steps ended with: ``accepted`` (the box moved to the new point),
    ``decrement`` (the Newton decrement / cost when it stopped the fit, else None), the cost at the
    box's point, the accepted step's relative decrease and largest component (0 when none was
    accepted), and whether the damping passed its limit."""

    accepted: bool
    decrement: float | None
    cost: float
    relative: float
    step_size: float
    exhausted: bool = False


def solve_lm(problem: EndToEndProblem, q0: list[np.ndarray], scales0: np.ndarray,
             offsets0: np.ndarray, *, hold_coordinates: np.ndarray | None = None,
             terms: ExtraTerms | None = None, bounds: Bounds | None = None,
             function_tolerance: float | None = None, initial_damping: float = 1e-4,
             max_iterations: int | None = None, verbose: bool = False) -> SolverOutcome:
    """Solve from q0 (per recording (F, n_coordinates)), scales0 (n_scale_groups,) and offsets0
    (n_markers, 3).

    Args:
        hold_coordinates: indices of coordinates kept at their initial values in every recording
            (e.g. the hand while the arm is placed, in a coarse-to-fine start), on top of the
            problem's own ``held`` coordinates and ``held_scales``.
        terms: more terms of the objective (e.g. a program's user costs and constraint penalties,
            ``augmented_lagrangian``); per-frame variables only.
        bounds: the box of every variable instead of the problem's (limits, held coordinates and
            the config's fixed scales / offsets); equal bounds hold a variable.
        function_tolerance: instead of the config's.
        initial_damping: the first step's damping, relative to the Hessian's diagonal (a solve
            continuing from an earlier one's point starts from that one's final damping,
            ``details["damping"]``).
        max_iterations: instead of the config's.

    ``details["per_iteration"]``: the profile, per iteration (the first entry: the start), of the
    seconds spent linearising, solving for steps and evaluating the cost, and how many times each ran.

    Returns:
        the outcome; ``q`` are the coordinates of every frame (for B-splines: the curve).
    """
    config, model = problem.config, problem.model
    tolerance = config.function_tolerance if function_tolerance is None else function_tolerance
    start = time.perf_counter()
    G, M, n_q = model.n_scale_groups, model.n_markers, model.n_coordinates
    if terms is None:
        blocks = step_blocks(problem)
    else:  # the terms may couple any coordinates of a frame: one exact block
        if not all(b.is_per_frame for b in problem.bases):
            raise ValueError("extra terms need per-frame trajectory variables (trajectory 'per_frame')")
        blocks = [(np.arange(n_q), np.zeros(0, int), np.arange(G + 3 * M))]
    box = _start_box(problem, q0, scales0, offsets0, hold_coordinates, bounds)
    profile = _Profile()
    cost = profile.timed("cost_evaluation", objective, problem, box.V, box.y, G, terms)
    initial, history = cost, [cost]
    damping = NielsenDamping(initial_damping)
    status, message, converged = "NO_CONVERGENCE", "iteration limit reached", False
    iterations = 0
    lin = profile.timed("linearize", linearize, problem, box.V, box.y, G, terms)
    workspace = {}  # the step factorisation's arrays, reused from step to step
    for iterations in range(1, (config.max_iterations if max_iterations is None else max_iterations) + 1):
        profile.next_iteration()
        free_v, free_y = box.free_sets(lin)
        if _projected_gradient_norm(lin, free_v, free_y) < 1e-12:
            status, message, converged = "CONVERGENCE", "gradient tolerance reached", True
            break
        step = _damped_step(problem, lin, box, free_v, free_y, cost, damping, tolerance, blocks, terms, workspace,
                            profile, iterations, verbose)
        cost = step.cost
        if step.accepted:
            history.append(cost)
        reason = _stop_reason(step, tolerance)
        if reason is not None:
            status, message, converged = "CONVERGENCE", reason, True
            break
        lin = profile.timed("linearize", linearize, problem, box.V, box.y, G, terms, lin)
    q = [problem.coordinates(r, v) for r, v in enumerate(box.V)]
    return SolverOutcome("lm", q, box.y[:G].copy(), box.y[G:].reshape(M, 3).copy(), converged, status,
                         iterations, initial, cost, time.perf_counter() - start, message, history,
                         profile.totals, {"damping": damping.value(), "per_iteration": profile.per_iteration})


def _start_box(problem: EndToEndProblem, q0: list, scales0: np.ndarray, offsets0: np.ndarray,
               hold_coordinates: np.ndarray | None, bounds: Bounds | None) -> _Box:
    """The box (the problem's, or ``bounds``) with the held coordinates' bounds at their start, and
    the start (the trajectory variables fitted to q0) clipped into it."""
    if bounds is None:
        box = problem.bounds()
        lo_q, hi_q = box["q"]
        V = [np.clip(basis.fit(np.clip(np.asarray(q, float), lo_q, hi_q)), lo_q, hi_q)
             for basis, q in zip(problem.bases, q0)]
        v_lo = [np.broadcast_to(lo_q, v.shape).copy() for v in V]
        v_hi = [np.broadcast_to(hi_q, v.shape).copy() for v in V]
        for r, (v, lo, hi) in enumerate(zip(V, v_lo, v_hi)):
            held = problem.held[r].copy()
            if hold_coordinates is not None and len(hold_coordinates):
                held[np.asarray(hold_coordinates)] = True
            lo[:, held] = hi[:, held] = v[:, held]
        y_lo = np.r_[box["scales"][0], box["offsets"][0]]
        y_hi = np.r_[box["scales"][1], box["offsets"][1]]
        y_fitted = problem.fitted_shared
        y0 = np.r_[scales0, np.ravel(offsets0)]
        return _Box(V, v_lo, v_hi, np.where(y_fitted, np.clip(y0, y_lo, y_hi), y0), y_lo, y_hi, y_fitted)
    v_lo = [np.array(a, float) for a in bounds.v_lower]
    v_hi = [np.array(a, float) for a in bounds.v_upper]
    y_lo, y_hi = np.asarray(bounds.y_lower, float), np.asarray(bounds.y_upper, float)
    V = [np.clip(basis.fit(np.asarray(q, float)), lo, hi) for basis, q, lo, hi in zip(problem.bases, q0, v_lo, v_hi)]
    if hold_coordinates is not None and len(hold_coordinates):
        for v, lo, hi in zip(V, v_lo, v_hi):
            lo[:, hold_coordinates] = hi[:, hold_coordinates] = v[:, hold_coordinates]
    return _Box(V, v_lo, v_hi, np.clip(np.r_[scales0, np.ravel(offsets0)], y_lo, y_hi), y_lo, y_hi, y_lo < y_hi)


def _projected_gradient_norm(lin: Linearization, free_v: list, free_y: np.ndarray) -> float:
    """max |g| over the free variables."""
    return max(max(np.abs(np.where(f, g, 0)).max(initial=0) for f, g in zip(free_v, lin.g_vars)),
               np.abs(np.where(free_y, lin.g_y, 0)).max(initial=0))


def _damped_step(problem: EndToEndProblem, lin: Linearization, box: _Box, free_v: list, free_y: np.ndarray,
                 cost: float, damping: NielsenDamping, tolerance: float, blocks: list, terms: ExtraTerms | None,
                 workspace: dict, profile: _Profile, iteration: int, verbose: bool) -> _StepOutcome:
    """Steps from the box's point at growing damping until one is accepted (the box moves there),
    the (nearly undamped) Newton decrement is below the tolerance, or the damping limit is passed
    (``damping`` is updated in place).

    A step the projection onto the box spoils (no predicted decrease) is refined: the variables it
    clipped go to their bounds and are held, the others are solved again for the model there
    (g + H d_bound), at the same damping."""
    G = problem.model.n_scale_groups
    refinement = _ActiveSet(lin, box, free_v, free_y)
    first_attempt = True
    while True:
        dV, dy, decrease = profile.timed("linear_solve", solve_step, refinement.lin, refinement.free_v,
                                         refinement.free_y, damping.value(), blocks, workspace)
        own_model = refinement.lin is lin  # (the solve's model decrease is then this step's, before projection)
        dV, dy = refinement.with_bound_moves(dV, dy)
        V_new, y_new, clipped = box.project(dV, dy)
        steps, step_y = [vn - v for vn, v in zip(V_new, box.V)], y_new - box.y
        if first_attempt and damping.value() <= 1e-2:  # the Newton decrement test: the Gauss-Newton model
            # promises less than the tolerance for the step before projection
            newton = 2.0 * (decrease if own_model else predicted_decrease(lin, dV, dy))
            if 0.0 <= newton < tolerance * cost:
                return _StepOutcome(False, newton / max(cost, 1e-300), cost, 0.0, 0.0)
        first_attempt = False
        # (a step the box did not clip is the one the solve's decrease was computed for)
        predicted = 2.0 * (predicted_decrease(lin, steps, step_y) if clipped or not own_model else decrease)
        if predicted <= 0 and refinement.count < REFINEMENTS and refinement.hold_clipped(dV, dy, steps, step_y):
            continue
        if terms is not None:  # the terms' second-order correction of the step (its model's
            # decrease is still the one the ratio is measured against)
            corrected = terms.correct_step(box.V, box.y, V_new, y_new, lin.H_bands, refinement.free_v)
            if corrected is not None:
                V_new = [np.clip(v, lo, hi) for v, lo, hi in zip(corrected, box.v_lo, box.v_hi)]
        new_cost = profile.timed("cost_evaluation", objective, problem, V_new, y_new, G, terms)
        ratio = gain_ratio(cost, new_cost, predicted)
        if verbose:
            print(f"{iteration:4d} cost {cost:.8e} -> {new_cost:.8e} ratio {ratio:+.3f} damping {damping.value():.2e}")
        if ratio > ACCEPTED_RATIO:
            relative = (cost - new_cost) / max(cost, 1e-300)
            step_size = max(max(np.abs(s).max(initial=0) for s in steps), np.abs(step_y).max(initial=0))
            box.V, box.y = V_new, y_new
            damping.accept(ratio)
            return _StepOutcome(True, None, new_cost, relative, step_size)
        damping.refuse()
        if refinement.count:  # a larger damping shortens the step: start again from the free set
            refinement.restart()
        if damping.exhausted():
            return _StepOutcome(False, None, cost, 0.0, 0.0, exhausted=True)


class _ActiveSet:
    """The free sets of a step and its variables moved to their bounds and held by the refinements:
    ``lin`` the linearisation with the gradient shifted to the model at those moves; ``count`` the
    refinements made in this iteration (:meth:`restart` keeps it)."""

    def __init__(self, lin: Linearization, box: _Box, free_v: list, free_y: np.ndarray):
        self.base, self.box, self.free_v0, self.free_y0 = lin, box, free_v, free_y
        self.count = 0
        self.restart()

    def restart(self) -> None:
        """Back to the iteration's free sets and linearisation, no variable moved to its bound."""
        self.lin, self.free_v, self.free_y = self.base, self.free_v0, self.free_y0
        self.to_bound_v, self.to_bound_y = [np.zeros_like(v) for v in self.box.V], np.zeros_like(self.box.y)

    def with_bound_moves(self, dV: list, dy: np.ndarray) -> tuple:
        """A solve's step with the held variables' moves to their bounds."""
        return [d + b for d, b in zip(dV, self.to_bound_v)], dy + self.to_bound_y

    def hold_clipped(self, dV: list, dy: np.ndarray, steps: list, step_y: np.ndarray) -> bool:
        """Move the free variables the box clipped in the step (dV, dy) to their bounds (the
        projected ``steps``, ``step_y``) and hold them; False when it clipped none."""
        box = self.box
        clipped_v = [f & ((v + d < lo) | (v + d > hi)) for f, v, d, lo, hi in zip(self.free_v, box.V, dV, box.v_lo,
                                                                                     box.v_hi)]
        clipped_y = self.free_y & box.y_fitted & ((box.y + dy < box.y_lo) | (box.y + dy > box.y_hi))
        if not (any(c.any() for c in clipped_v) or clipped_y.any()):
            return False
        self.to_bound_v = [b + np.where(c, s - b, 0.0) for b, c, s in zip(self.to_bound_v, clipped_v, steps)]
        self.to_bound_y = self.to_bound_y + np.where(clipped_y, step_y - self.to_bound_y, 0.0)
        self.free_v = [f & ~c for f, c in zip(self.free_v, clipped_v)]
        self.free_y = self.free_y & ~clipped_y
        Hd_v, Hd_y = hessian_product(self.base, self.to_bound_v, self.to_bound_y)
        self.lin = replace(self.base, g_vars=[g + h for g, h in zip(self.base.g_vars, Hd_v)],
                           g_y=self.base.g_y + Hd_y)
        self.count += 1
        return True


def _stop_reason(step: _StepOutcome, tolerance: float) -> str | None:
    """Why the fit has converged after an iteration's step, or None to go on."""
    if step.decrement is not None:
        return f"function tolerance reached (predicted decrease / cost = {step.decrement:.2e})"
    if step.exhausted:
        return "no further decrease possible (damping limit)"
    if step.relative < tolerance:
        return f"function tolerance reached (|cost change| / cost = {step.relative:.2e})"
    if step.step_size < 1e-12:
        return "parameter tolerance reached"
    return None
