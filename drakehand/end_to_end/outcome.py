"""What every end-to-end solver returns: the structured LM, Ceres and the MathematicalProgram
solvers (SNOPT, IPOPT) all report the same :class:`SolverOutcome`, so callers treat them alike."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class SolverOutcome:
    """A solve of an :class:`~drakehand.end_to_end.problem.EndToEndProblem`.

    Attributes:
        solver: "lm", "ceres", "snopt", "ipopt" or "al".
        q: per recording, (F, n_coordinates) coordinates of every frame (rad, m).
        scales: (n_scale_groups,).   offsets: (n_markers, 3) m.
        converged: the solver met its own tolerance.
        status: the solver's status word (e.g. "CONVERGENCE", "NO_CONVERGENCE", "kSolutionFound").
        iterations: iterations taken (-1 when the solver does not say).
        initial_cost, final_cost: the objective (sum of squared residuals) at start and end.
        seconds: wall time of the solve.
        message: the solver's explanation of how it stopped.
        history: the objective after every accepted step (where the solver reports it).
        timings: seconds per phase (e.g. linearisation, linear solves, cost evaluations).
        details: solver-specific extras (e.g. Ceres' cache misses).
    """

    solver: str
    q: list
    scales: np.ndarray
    offsets: np.ndarray
    converged: bool
    status: str
    iterations: int
    initial_cost: float
    final_cost: float
    seconds: float
    message: str
    history: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    details: dict = field(default_factory=dict)
