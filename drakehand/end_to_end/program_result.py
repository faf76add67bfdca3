"""What solving an end-to-end ``MathematicalProgram`` returns, whichever solver ran ("lm", "al",
"snopt", "ipopt"): :class:`ProgramResult`, read the way Drake's ``MathematicalProgramResult`` is
(``is_success``, ``get_solution_result``, ``get_optimal_cost``, ``GetSolution``,
``get_solver_id``, ``get_solver_details``), with the KKT residuals of the solution."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from drakehand.end_to_end.outcome import SolverOutcome

ProgramSolverName = Literal["lm", "al", "snopt", "ipopt"]


@dataclass(frozen=True)
class ProgramResult:
    """The solution of an end-to-end program, in the manner of Drake's ``MathematicalProgramResult``.

    Attributes:
        outcome: the solve as every end-to-end solver reports it (q, scales, offsets, status, ...;
            ``final_cost`` is the program's objective: the problem's plus the user's costs).
        x: (num_vars,) the solution in the program's variable order.
        multipliers: per user constraint (in ``prog.GetAllConstraints()`` order, bounding boxes
            left out), (rows,) lambda with grad f + sum lambda grad c = 0 on the free variables:
            > 0 at an active upper bound, < 0 at an active lower bound.
        drake_result: SNOPT's or IPOPT's own ``MathematicalProgramResult`` (None for "lm", "al").
    """

    outcome: SolverOutcome
    x: np.ndarray
    multipliers: list
    drake_result: object = None
    _index: dict = field(repr=False, default_factory=dict)

    @property
    def kkt(self) -> dict:
        """The KKT residuals: "stationarity" (max |projected gradient of the Lagrangian|),
        "stationarity_scaled" (max |g_i| / sqrt(H_ii f): g that gradient, H the Gauss-Newton
        Hessian of the objective f without the constraints; dimensionless, about sqrt(2 x the
        relative decrease one variable's step could still make)), "primal" (max constraint
        violation, the constraints' units), "complementarity" (max |lambda h| of inequality
        rows). NaN where the program has terms they cannot be computed for (decision variables of
        the user's)."""
        return self.outcome.details["kkt"]

    @property
    def outer_iterations(self) -> int:
        """Multiplier updates (solver "al"; 0 for the others)."""
        return int(self.outcome.details.get("outer_iterations", 0))

    def is_success(self) -> bool:
        """The solver met its own tolerances (SNOPT: info 1, IPOPT: Solve_Succeeded, "lm" / "al":
        the function tolerance, the constraints within theirs and the Lagrangian's scaled gradient
        within ``augmented_lagrangian.STATIONARITY_TOLERANCE``)."""
        return bool(self.outcome.converged)

    def get_solution_result(self) -> str:
        """The solver's status word, e.g. "CONVERGENCE", "kIterationLimit"."""
        return self.outcome.status

    def get_optimal_cost(self) -> float:
        return float(self.outcome.final_cost)

    def get_solver_id(self) -> ProgramSolverName:
        return self.outcome.solver

    def get_solver_details(self):
        """SNOPT's / IPOPT's details (``info``, ``status``, multipliers) or, for "lm" and "al",
        a dict (outer iterations, penalty, the largest violation per constraint, ...)."""
        if self.drake_result is not None:
            return self.drake_result.get_solver_details()
        return self.outcome.details

    def get_x_val(self) -> np.ndarray:
        return self.x.copy()

    def GetSolution(self, variables):  # noqa: N802 (Drake's name)
        """The value of a decision variable or an array of them."""
        array = np.asarray(variables, dtype=object)
        flat = np.array([self.x[self._index[v.get_id()]] for v in array.ravel()])
        return flat.reshape(array.shape) if array.ndim else float(flat[0])
