"""Lowering of :class:`EndToEndProblem` to a Drake ``MathematicalProgram``.

Decision variables are named after recordings, frames and coordinates (``P01_asl_b_1.q[12].pro_sup``),
``scale[fingers]`` and ``offset[index_tip][1]``. Costs: the reprojection term in runs of consecutive
frames (``frames_per_cost``; one Python cost per run returning the analytic gradient computed from
batched double kinematics, no AutoDiff plant); ``QuadraticCost`` for the smoothness and the
priors. Joint limits and parameter bounds are ``BoundingBoxConstraint``s. The program is returned
for users to inspect, extend with their own costs and constraints, and solve with SNOPT or IPOPT.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from pydrake.autodiffutils import AutoDiffXd, ExtractGradient, ExtractValue
from pydrake.solvers import (
    IpoptSolver,
    MathematicalProgram,
    MathematicalProgramResult,
    SnoptSolver,
    SolverOptions,
)

from drakehand.base.options import check_choice
from drakehand.end_to_end.linearization import objective_gradient
from drakehand.end_to_end.outcome import SolverOutcome
from drakehand.end_to_end.problem import EndToEndProblem


@dataclass
class EndToEndProgram:
    """The program and its variables.

    Attributes:
        prog: the MathematicalProgram.
        q: per recording, (F, n_coordinates) array of decision variables.
        scales: (n_scale_groups,) variables.   offsets: (n_markers, 3) variables.
        problem: the problem it lowers.
        own_costs: how many of ``prog.generic_costs()`` and of ``prog.quadratic_costs()`` are the
            problem's (the first ones); costs added later are the user's.
        frame_constraints: name -> the program's ``frame_constraints.FrameConstraint`` (constraints
            written once for many frames).
    """

    prog: MathematicalProgram
    q: list
    scales: np.ndarray
    offsets: np.ndarray
    problem: EndToEndProblem
    own_costs: tuple[int, int] = (0, 0)
    frame_constraints: dict = field(default_factory=dict)

    def set_initial_guess(self, q: list, scales: np.ndarray, offsets: np.ndarray) -> None:
        for variables, values in zip(self.q, q):
            self.prog.SetInitialGuess(variables, np.asarray(values))
        self.prog.SetInitialGuess(self.scales, np.asarray(scales))
        self.prog.SetInitialGuess(self.offsets, np.asarray(offsets))

    def solution(self, result: MathematicalProgramResult) -> tuple[list, np.ndarray, np.ndarray]:
        """(q per recording (F, n_coordinates), scales (n_scale_groups,), offsets (n_markers, 3))
        from a result."""
        return ([result.GetSolution(v) for v in self.q], result.GetSolution(self.scales),
                result.GetSolution(self.offsets))


def build_program(problem: EndToEndProblem, *, frames_per_cost: int = 16) -> EndToEndProgram:
    """The MathematicalProgram of ``problem`` (objective = the problem's sum of squares).

    ``frames_per_cost``: consecutive frames per reprojection cost binding. One frame per binding
    gives the finest structure; runs of frames evaluate the kinematics batched, which makes each
    evaluation by SNOPT / IPOPT several times faster (see ``tools/bench_program.py``)."""
    if frames_per_cost < 1:
        raise ValueError(f"frames_per_cost: expected a positive number of frames, got {frames_per_cost}")
    model, config = problem.model, problem.config
    prog = MathematicalProgram()
    q_vars = []
    for rec in problem.recordings:
        F = rec.keypoints.n_frames
        q = np.empty((F, model.n_coordinates), dtype=object)
        for f in range(F):
            q[f] = _named_variables(prog, [f"{rec.name}.q[{f}].{n}" for n in model.coordinate_names])
        q_vars.append(q)
    scales = _named_variables(prog, [f"scale[{g}]" for g in model.scale_group_names])
    offsets = np.array([_named_variables(prog, [f"offset[{m}][{i}]" for i in range(3)])
                        for m in model.marker_names])
    bounds = problem.bounds()
    lo, hi = bounds["q"]
    for r, q in enumerate(q_vars):
        for start in range(0, q.shape[0], frames_per_cost):
            frames = np.arange(start, min(start + frames_per_cost, q.shape[0]))
            cost = _ReprojectionCost(problem, r, frames)
            prog.AddCost(cost, vars=np.r_[q[frames].ravel(), scales, offsets.ravel()]).evaluator().set_description(
                f"reprojection {problem.recordings[r].name}[{frames[0]}:{frames[-1] + 1}]")
        for f in range(q.shape[0]):
            prog.AddBoundingBoxConstraint(lo, hi, q[f])
        _add_smoothness(prog, problem, q)
    s_lo, s_hi = bounds["scales"]
    d_lo, d_hi = bounds["offsets"]
    prog.AddBoundingBoxConstraint(s_lo, s_hi, scales)
    prog.AddBoundingBoxConstraint(d_lo, d_hi, offsets.ravel())
    A, b = problem.scale_prior_rows()  # |A s - b|^2 = s^T A^T A s - 2 b^T A s + b^T b
    if np.any(A):
        prog.AddQuadraticCost(2 * A.T @ A, -2 * A.T @ b, float(b @ b), scales).evaluator().set_description(
            "scale and ratio priors")
    if config.offset_prior_weight_px2_per_m2 > 0:
        n = offsets.size
        prog.AddQuadraticCost(2 * problem.offset_prior_matrix, np.zeros(n), 0.0,
                              offsets.ravel()).evaluator().set_description("offset prior")
    return EndToEndProgram(prog, q_vars, scales, offsets, problem,
                           (len(prog.generic_costs()), len(prog.quadratic_costs())))


def _named_variables(prog: MathematicalProgram, names: list[str]) -> np.ndarray:
    return np.array([prog.NewContinuousVariables(1, name)[0] for name in names], dtype=object)


def hold_shared_parameters(program: EndToEndProgram, scales: np.ndarray, offsets: np.ndarray,
                           *, hold_scales: bool, hold_offsets: bool) -> None:
    """Fix scales and/or offsets at the given values (equal bounds)."""
    if hold_scales:
        program.prog.AddBoundingBoxConstraint(scales, scales, program.scales)
    if hold_offsets:
        flat = np.ravel(offsets)
        program.prog.AddBoundingBoxConstraint(flat, flat, program.offsets.ravel())


def _add_smoothness(prog, problem: EndToEndProblem, q) -> None:
    F = q.shape[0]
    if F < 3 or problem.config.smoothness_weight == 0:
        return
    w = problem.smoothness_weight_vector()
    n = q.shape[1]
    A = np.hstack([np.diag(w), np.diag(-2 * w), np.diag(w)])  # (n, 3 n)
    Q = 2.0 * A.T @ A
    for f in range(1, F - 1):
        prog.AddQuadraticCost(Q, np.zeros(3 * n), 0.0, np.r_[q[f - 1], q[f], q[f + 1]],
                              is_convex=True).evaluator().set_description(f"smoothness [{f}]")


class _ReprojectionCost:
    """Python cost of consecutive frames of one recording: value and analytic gradient from
    batched double kinematics. Variables: the frames' coordinates (row by row), scales, offsets."""

    def __init__(self, problem: EndToEndProblem, r: int, frames: np.ndarray):
        self.problem, self.r, self.frames = problem, r, np.asarray(frames)
        self.n_q = problem.model.n_coordinates * len(self.frames)
        self.G = len(problem.model.scale_group_names)

    def value_and_gradient(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        q = x[:self.n_q].reshape(len(self.frames), -1)
        scales = x[self.n_q:self.n_q + self.G]
        offsets = x[self.n_q + self.G:].reshape(-1, 3)
        batch = self.problem.reprojection(self.r, q, scales, offsets, self.frames)
        per_point = batch.gradient_factor().sum(axis=1)  # (F, K, 3) d cost / d p
        g_q = np.einsum("fki,fkin->fn", per_point, batch.dp_dq)
        g_s = np.einsum("fki,fkin->n", per_point, batch.dp_ds)
        g_d = np.zeros_like(offsets)
        np.add.at(g_d, self.problem.marker_index, np.einsum("fki,fkij->kj", per_point, batch.R_WB))
        return batch.cost(), np.r_[g_q.ravel(), g_s, g_d.ravel()]

    def __call__(self, x):
        if x.dtype == object:  # AutoDiffXd: chain the analytic gradient through x's derivatives
            values = ExtractValue(x).ravel()
            value, gradient = self.value_and_gradient(values)
            return AutoDiffXd(value, gradient @ ExtractGradient(x))
        return self.value_and_gradient(np.asarray(x, float))[0]


def scale_variables(program: EndToEndProgram) -> tuple[list, np.ndarray]:
    """Set the program's variable scaling (``MathematicalProgram.SetVariableScaling``, used by
    SNOPT) from the diagonal of the objective's Gauss-Newton Hessian at the initial guess.

    Variable i gets s_i = sqrt(h / H_ii), h the median of the coordinates' H_ii, so that in the
    solver's variables x_i / s_i the Hessian's diagonal is h throughout: a joint angle the cameras
    barely see and a marker offset in metres move on the scale of the well-seen coordinates.
    H_ii is floored at 1e-6 h (a variable the objective does not see keeps s = 1000 at most).
    Returns the scaling, (q per recording (F, n_coordinates), shared (n_scale_groups + 3 n_markers,)).
    """
    prog, problem = program.prog, program.problem
    guess = lambda v: prog.GetInitialGuess(v)  # noqa: E731
    q = [guess(v) for v in program.q]
    y = np.r_[guess(program.scales), np.ravel(guess(program.offsets))]
    if not all(np.all(np.isfinite(v)) for v in q) or not np.all(np.isfinite(y)):
        raise ValueError("program: set an initial guess of every variable before scaling "
                         "(EndToEndProgram.set_initial_guess)")
    _, _, d_q, d_y = objective_gradient(problem, q, y)
    h = float(np.median(np.concatenate([d.ravel() for d in d_q])))
    scale = lambda d: np.sqrt(h / np.maximum(d, 1e-6 * h))  # noqa: E731
    s_q, s_y = [scale(d) for d in d_q], scale(d_y)
    for variables, s in zip(program.q, s_q):
        for v, value in zip(variables.ravel(), s.ravel()):
            prog.SetVariableScaling(v, float(value))
    for v, value in zip(np.r_[program.scales, program.offsets.ravel()], s_y):
        prog.SetVariableScaling(v, float(value))
    return s_q, s_y


#: SNOPT keeps a dense quasi-Newton Hessian ("Hessian full memory") up to this many variables
#: (8 bytes x n^2: 200 MB at 5000), a limited-memory one above.
FULL_MEMORY_HESSIAN_UP_TO = 5000

ProgramSolver = Literal["snopt", "ipopt"]


def solve_program(program: EndToEndProgram, *, solver: ProgramSolver = "snopt", max_iterations: int = 1000,
                  tolerance: float = 1e-6, warm_start: bool = False, scaling: bool = True,
                  dense_hessian: bool | None = None, options: dict | None = None
                  ) -> tuple[MathematicalProgramResult, float]:
    """Solve with SNOPT or IPOPT from the program's initial guess; returns (result, seconds).

    SNOPT: ``scaling`` sets the variable scaling from the Gauss-Newton diagonal
    (:func:`scale_variables`) unless the program already has one; ``dense_hessian`` keeps a dense
    quasi-Newton Hessian (default: up to ``FULL_MEMORY_HESSIAN_UP_TO`` variables). Both are
    measured in ``tools/bench_program.py``.
    IPOPT (Drake passes it no variable scaling): ``warm_start`` starts the barrier parameter
    small and keeps bound-active variables at their bounds (monotone barrier, tiny bound push), so
    a solution stays where it is; without it IPOPT first moves every variable away from its bounds.
    ``options`` (solver option name -> value) are set last, over these.
    """
    check_choice("solver", solver, ProgramSolver, note="solver 'al': program_solver.solve_augmented_lagrangian")
    engine = SnoptSolver() if solver == "snopt" else IpoptSolver()
    solver_options = SolverOptions()
    sid = engine.solver_id()
    if solver == "snopt":
        solver_options.SetOption(sid, "Major iterations limit", int(max_iterations))
        solver_options.SetOption(sid, "Major optimality tolerance", float(tolerance))
        solver_options.SetOption(sid, "Iterations limit", int(max_iterations) * 1000)
        solver_options.SetOption(sid, "Superbasics limit", int(program.prog.num_vars()) + 1)
        if dense_hessian is None:
            dense_hessian = program.prog.num_vars() <= FULL_MEMORY_HESSIAN_UP_TO
        solver_options.SetOption(sid, "Hessian full memory" if dense_hessian else "Hessian limited memory", 1)
        if scaling and not program.prog.GetVariableScaling():
            scale_variables(program)
    else:
        solver_options.SetOption(sid, "max_iter", int(max_iterations))
        solver_options.SetOption(sid, "tol", float(tolerance))
        solver_options.SetOption(sid, "print_level", 0)
        if warm_start:
            solver_options.SetOption(sid, "mu_strategy", "monotone")
            solver_options.SetOption(sid, "mu_init", 1e-8)
            solver_options.SetOption(sid, "bound_push", 1e-10)
            solver_options.SetOption(sid, "bound_frac", 1e-10)
    for key, value in (options or {}).items():
        solver_options.SetOption(sid, key, value)
    start = time.perf_counter()
    result = engine.Solve(program.prog, None, solver_options)
    return result, time.perf_counter() - start


def build_held_program(problem: EndToEndProblem, q0: list[np.ndarray], scales0: np.ndarray,
                       offsets0: np.ndarray, *, frames_per_cost: int = 16) -> EndToEndProgram:
    """The program with what the config does not fit and the problem's held coordinates and
    scales fixed (equal bounds) at the start (q0 per recording (F, n_coordinates), scales0
    (n_scale_groups,), offsets0 (n_markers, 3)), which is its initial guess."""
    config = problem.config
    program = build_program(problem, frames_per_cost=frames_per_cost)
    hold_shared_parameters(program, scales0, offsets0, hold_scales=not config.fit_scales,
                           hold_offsets=not config.fit_offsets)
    for variables, start, held in zip(program.q, q0, problem.held):
        if held.any():
            values = np.asarray(start)[:, held]
            program.prog.AddBoundingBoxConstraint(values.ravel(), values.ravel(), variables[:, held].ravel())
    if config.fit_scales and problem.held_scales.any():
        held = problem.held_scales
        program.prog.AddBoundingBoxConstraint(scales0[held], scales0[held], program.scales[held])
    program.set_initial_guess(q0, scales0, offsets0)
    return program


def solve_with_program(problem: EndToEndProblem, q0: list[np.ndarray], scales0: np.ndarray,
                       offsets0: np.ndarray, *, verbose: bool = False) -> SolverOutcome:
    """Solve the held program (:func:`build_held_program`) with the config's solver ("snopt" or
    "ipopt") from the given start. ``verbose`` is accepted for a common signature; the solvers
    print nothing."""
    config = problem.config
    program = build_held_program(problem, q0, scales0, offsets0)
    result, seconds = solve_program(program, solver=config.solver, max_iterations=config.max_iterations)
    q, scales, offsets = program.solution(result)
    status = str(result.get_solution_result()).split(".")[-1]
    return SolverOutcome(config.solver, q, scales, offsets, bool(result.is_success()), status, -1,
                         problem.cost(q0, scales0, offsets0), problem.cost(q, scales, offsets),
                         seconds, f"{config.solver}: {status}")
