"""The end-to-end method: joint-angle trajectories, scales and marker offsets fitted directly to
the 2D keypoints of all cameras and recordings of a participant (:func:`fit_end_to_end`).

One problem definition (:mod:`drakehand.end_to_end.problem`), solved by the structured
Levenberg-Marquardt solver (the default), lowered to Ceres (:mod:`drakehand.end_to_end.ceres_lowering`,
the optional ``ceres`` extra) and to a Drake ``MathematicalProgram`` for SNOPT / IPOPT and user
extensions (:mod:`drakehand.end_to_end.program_lowering`, solved by
:func:`~drakehand.end_to_end.program_solver.solve_program` with "lm", "al", SNOPT or IPOPT). Every
solver returns a :class:`drakehand.end_to_end.outcome.SolverOutcome`.

The structured LM, in the order a fit runs it:

- :mod:`~drakehand.end_to_end.lm_solver`: the outer loop (the box, damped steps with their
  active-set refinement, the stop test), with the rules of ``drakehand.base.bounded_lm``;
- :mod:`~drakehand.end_to_end.linearization`: the Gauss-Newton model at a point, and the terms a
  caller adds (:class:`~drakehand.end_to_end.linearization.ExtraTerms`);
- :mod:`~drakehand.end_to_end.step_system`: the damped step (:func:`~drakehand.end_to_end.step_system.
  solve_step`, :class:`~drakehand.end_to_end.step_system.StepSystem`, which the Laplace covariance of
  :mod:`~drakehand.end_to_end.uncertainty` reads too);
- :mod:`~drakehand.end_to_end.block_tridiagonal`: the trajectories' block tri-diagonal factorisation.
"""

from drakehand.end_to_end.fit import fit_end_to_end
from drakehand.end_to_end.problem import SOLVERS, EndToEndConfig, EndToEndProblem

__all__ = ["EndToEndConfig", "EndToEndProblem", "SOLVERS", "fit_end_to_end"]
