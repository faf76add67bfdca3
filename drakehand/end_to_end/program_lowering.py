"""Lowering of :class:`EndToEndProblem` to a Drake ``MathematicalProgram``.

Decision variables are named after recordings, frames and coordinates (``P01_asl_b_1.q[12].pro_sup``),
``scale[fingers]`` and ``offset[index_tip][1]``. Costs: the reprojection term in runs of consecutive
frames (``frames_per_cost``; one Python cost per run returning the analytic gradient computed from
batched double kinematics, no AutoDiff plant); ``QuadraticCost`` for the smoothness and the
priors. Joint limits and parameter bounds are ``BoundingBoxConstraint``s. The program is returned
for users to inspect, extend with their own costs and constraints, and solve with SNOPT or IPOPT.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydrake.autodiffutils import AutoDiffXd, ExtractGradient, ExtractValue
from pydrake.solvers import MathematicalProgram, MathematicalProgramResult

from drakehand.end_to_end.linearization import objective_gradient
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


def build_program(problem: EndToEndProblem, *, start: tuple | None = None,
                  frames_per_cost: int = 16) -> EndToEndProgram:
    """The MathematicalProgram of ``problem`` (objective = the problem's sum of squares).

    Args:
        start: (q per recording (F, n_coordinates), scales (n_scale_groups,), offsets
            (n_markers, 3)): the initial guess, at which what the config does not fit (scales,
            offsets) and the problem's held coordinates and scales are fixed (equal bounds).
            Without it every variable is free and there is no initial guess.
        frames_per_cost: consecutive frames per reprojection cost binding. One frame per binding
            gives the finest structure; runs of frames evaluate the kinematics batched, which
            makes each evaluation by SNOPT / IPOPT several times faster (``tools/bench_program.py``).
    """
    if start is not None:
        return _held_program(problem, *start, frames_per_cost=frames_per_cost)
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


def _held_program(problem: EndToEndProblem, q0: list[np.ndarray], scales0: np.ndarray,
                  offsets0: np.ndarray, *, frames_per_cost: int) -> EndToEndProgram:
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
