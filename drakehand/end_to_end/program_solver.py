"""Solving an end-to-end ``MathematicalProgram`` (:func:`solve_program`) with any of its solvers:

- "lm": the structured Levenberg-Marquardt, for programs without constraints of the user's (the
  user's costs are taken, see :mod:`~drakehand.end_to_end.augmented_lagrangian`);
- "al": the augmented Lagrangian around that LM, for the user's constraints;
- "snopt", "ipopt": Drake's solvers on the program as it stands, with the options below.

Every one returns a :class:`~drakehand.end_to_end.program_result.ProgramResult` (Drake's
``MathematicalProgramResult`` idiom, with KKT residuals computed the same way for all four).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
from pydrake.solvers import BoundingBoxConstraint, IpoptSolver, SnoptSolver, SolverOptions

from drakehand.base.options import check_choice
from drakehand.end_to_end.augmented_lagrangian import kkt_residuals, solve_augmented_lagrangian
from drakehand.end_to_end.outcome import SolverOutcome
from drakehand.end_to_end.problem import EndToEndProblem
from drakehand.end_to_end.program_lowering import EndToEndProgram, build_program, scale_variables
from drakehand.end_to_end.program_result import ProgramResult, ProgramSolverName

#: SNOPT keeps a dense quasi-Newton Hessian ("Hessian full memory") up to this many variables
#: (8 bytes x n^2: 200 MB at 5000), a limited-memory one above.
FULL_MEMORY_HESSIAN_UP_TO = 5000

#: IPOPT's quasi-Newton (Drake gives it no exact Hessian): its initial matrix from the latest
#: step's curvature, "scalar2", instead of a constant, and 50 pairs of the history instead of 6.
#: On a 3-frame program with a contact and an aperture constraint, IPOPT then meets ``tol`` 1e-8
#: in 5.6 s; by default it stops at 1000 iterations 2.3e-5 above the optimum (40 s).
IPOPT_QUASI_NEWTON = {"limited_memory_initialization": "scalar2", "limited_memory_max_history": 50}

#: SNOPT's exit codes (INFO), from the SNOPT 7 user's guide (section 8.6).
SNOPT_INFO = {1: "optimality conditions satisfied", 2: "feasible point found", 3: "requested accuracy could not be "
              "achieved", 11: "infeasible linear constraints", 12: "infeasible linear equalities",
              13: "nonlinear infeasibilities minimized", 14: "infeasibilities minimized",
              21: "unbounded objective", 22: "constraint violation limit reached", 31: "iteration limit reached",
              32: "major iteration limit reached", 33: "the superbasics limit is too small",
              41: "current point cannot be improved", 42: "singular basis",
              43: "cannot satisfy the general constraints", 44: "ill-conditioned null-space basis"}


def solve_program(program: EndToEndProgram, solver: ProgramSolverName = "al", *, max_iterations: int | None = None,
                  tolerance: float | None = None, constraint_tolerance: float = 1e-8, scaling: bool = True,
                  warm_start: bool = False, dense_hessian: bool | None = None, options: dict | None = None,
                  verbose: bool = False) -> ProgramResult:
    """Solve the program from its initial guess (``program.set_initial_guess``).

    Args:
        solver: "lm" (no user constraints), "al", "snopt" or "ipopt".
        max_iterations: "lm": LM iterations; "al": LM iterations per multiplier update (default:
            the problem's config); SNOPT: major iterations, IPOPT: iterations (default 1000).
        tolerance: "lm" / "al": the LM's relative function tolerance (default: the config's, and
            1e-8 once the user's constraints hold); SNOPT: major optimality tolerance, IPOPT:
            ``tol`` (default 1e-6).
        constraint_tolerance: the largest violation accepted (the constraints' units): "al"'s
            stop test, SNOPT's major feasibility tolerance, IPOPT's ``constr_viol_tol``.
        scaling: SNOPT: the variable scaling from the Gauss-Newton diagonal (``scale_variables``)
            unless the program has one.
        warm_start: IPOPT (which always has ``IPOPT_QUASI_NEWTON``): start the barrier parameter
            small and keep bound-active variables at their bounds (monotone barrier, tiny bound
            push), so a solution stays where it is.
        dense_hessian: SNOPT: a dense quasi-Newton Hessian (default: up to
            ``FULL_MEMORY_HESSIAN_UP_TO`` variables).
        options: SNOPT / IPOPT option name -> value, set last.

    Raises:
        ValueError: for an unknown solver, constraints given to "lm", or a program "lm" / "al"
            cannot read (decision variables of the user's, cone constraints: use SNOPT / IPOPT).
    """
    check_choice("solver", solver, ProgramSolverName)
    if solver in ("lm", "al"):
        if solver == "lm" and _user_constraints(program):
            raise ValueError("solver 'lm': the program has constraints of the user's; solve it with 'al', "
                             "'snopt' or 'ipopt'")
        inner = {} if tolerance is None else {"inner_tolerance": float(tolerance)}
        result = solve_augmented_lagrangian(program, constraint_tolerance=constraint_tolerance,
                                            max_iterations=max_iterations, verbose=verbose, **inner)
        if solver == "lm":
            result = dataclasses.replace(result, outcome=dataclasses.replace(result.outcome, solver="lm"))
        return result
    return _solve_with_drake(program, solver, max_iterations=1000 if max_iterations is None else max_iterations,
                             tolerance=1e-6 if tolerance is None else tolerance,
                             constraint_tolerance=constraint_tolerance, scaling=scaling, warm_start=warm_start,
                             dense_hessian=dense_hessian, options=options)


def _user_constraints(program: EndToEndProgram) -> list:
    """The program's constraint bindings other than bounding boxes."""
    return [b for b in program.prog.GetAllConstraints() if not isinstance(b.evaluator(), BoundingBoxConstraint)]


def _solve_with_drake(program: EndToEndProgram, solver: str, *, max_iterations: int, tolerance: float,
                      constraint_tolerance: float, scaling: bool, warm_start: bool, dense_hessian: bool | None,
                      options: dict | None) -> ProgramResult:
    prog = program.prog
    engine = SnoptSolver() if solver == "snopt" else IpoptSolver()
    solver_options = SolverOptions()
    sid = engine.solver_id()
    if solver == "snopt":
        solver_options.SetOption(sid, "Major iterations limit", int(max_iterations))
        solver_options.SetOption(sid, "Major optimality tolerance", float(tolerance))
        solver_options.SetOption(sid, "Major feasibility tolerance", float(constraint_tolerance))
        solver_options.SetOption(sid, "Iterations limit", int(max_iterations) * 1000)
        solver_options.SetOption(sid, "Superbasics limit", int(prog.num_vars()) + 1)
        if dense_hessian is None:
            dense_hessian = prog.num_vars() <= FULL_MEMORY_HESSIAN_UP_TO
        solver_options.SetOption(sid, "Hessian full memory" if dense_hessian else "Hessian limited memory", 1)
        if scaling and not prog.GetVariableScaling():
            scale_variables(program)
    else:
        solver_options.SetOption(sid, "max_iter", int(max_iterations))
        solver_options.SetOption(sid, "tol", float(tolerance))
        solver_options.SetOption(sid, "constr_viol_tol", float(constraint_tolerance))
        solver_options.SetOption(sid, "print_level", 0)
        for key, value in IPOPT_QUASI_NEWTON.items():
            solver_options.SetOption(sid, key, value)
        if warm_start:
            solver_options.SetOption(sid, "mu_strategy", "monotone")
            solver_options.SetOption(sid, "mu_init", 1e-8)
            solver_options.SetOption(sid, "bound_push", 1e-10)
            solver_options.SetOption(sid, "bound_frac", 1e-10)
    for key, value in (options or {}).items():
        solver_options.SetOption(sid, key, value)
    x0 = prog.GetInitialGuess(prog.decision_variables())
    start = time.perf_counter()
    result = engine.Solve(prog, None, solver_options)
    seconds = time.perf_counter() - start
    q, scales, offsets = program.solution(result)
    details = result.get_solver_details()
    status = str(result.get_solution_result()).split(".")[-1]
    if solver == "snopt":
        code = int(details.info)
        converged = code == 1
        message = f"SNOPT info {code}: {SNOPT_INFO.get(code, 'see the SNOPT user guide')}"
        if status == "kSolutionFound" and not converged:
            status = f"SNOPT_INFO_{code}"
    else:
        code = int(details.status)
        converged = code == 0
        message = f"IPOPT: {details.ConvertStatusToString()}"
        if status == "kSolverSpecificError":  # e.g. its wall-time limit: say which
            status = f"IPOPT_STATUS_{code}"
    x = np.asarray(result.get_x_val(), float)
    constraints = _user_constraints(program)
    multipliers = [-np.atleast_1d(np.asarray(result.GetDualSolution(b), float)) for b in constraints]
    try:
        kkt = kkt_residuals(program, x, multipliers)
    except ValueError:  # variables or terms of the user's that the residuals are not computed for
        violation = 0.0
        for b in constraints:
            c = result.EvalBinding(b)
            e = b.evaluator()
            violation = max(violation, float(np.max(np.maximum(np.maximum(c - e.upper_bound(), e.lower_bound() - c),
                                                               0.0), initial=0.0)))
        kkt = {"stationarity": np.nan, "stationarity_scaled": np.nan, "primal": violation,
               "complementarity": np.nan}
    initial = float(np.sum(prog.EvalBindings(prog.GetAllCosts(), x0)))  # the program's objective at the start
    outcome = SolverOutcome(solver, q, scales, offsets, converged, status, -1, initial,
                            float(result.get_optimal_cost()), seconds, message, details={"kkt": kkt})
    index = {prog.decision_variable(i).get_id(): i for i in range(prog.num_vars())}
    return ProgramResult(outcome, x, multipliers, result, index)


def solve_with_program(problem: EndToEndProblem, q0: list[np.ndarray], scales0: np.ndarray,
                       offsets0: np.ndarray, *, verbose: bool = False) -> SolverOutcome:
    """Solve the held program (:func:`~drakehand.end_to_end.program_lowering.build_program`)
    with the config's solver ("snopt" or "ipopt") from the given start. ``verbose`` is accepted for
    a common signature; the solvers print nothing."""
    config = problem.config
    program = build_program(problem, start=(q0, scales0, offsets0))  # its objective: the problem's cost
    return solve_program(program, config.solver, max_iterations=config.max_iterations).outcome


def solve_with_augmented_lagrangian(problem: EndToEndProblem, q0: list[np.ndarray], scales0: np.ndarray,
                                    offsets0: np.ndarray, *, verbose: bool = False) -> SolverOutcome:
    """Solver "al" of :func:`~drakehand.end_to_end.fit_end_to_end`: the held program
    (``build_program``) from the given start, as lowered (no user terms)."""
    program = build_program(problem, start=(q0, scales0, offsets0))
    return solve_augmented_lagrangian(program, verbose=verbose).outcome
