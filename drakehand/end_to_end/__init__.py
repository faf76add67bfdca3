"""The end-to-end method: joint-angle trajectories, scales and marker offsets fitted directly to
the 2D keypoints of all cameras and recordings of a participant (:func:`fit_end_to_end`).

One problem definition (:mod:`drakehand.end_to_end.problem`), solved by the structured
Levenberg-Marquardt solver (:mod:`drakehand.end_to_end.lm_solver`, the default), lowered to Ceres
(:mod:`drakehand.end_to_end.ceres_lowering`) and to a Drake ``MathematicalProgram`` for SNOPT /
IPOPT and user extensions (:mod:`drakehand.end_to_end.program_lowering`). Every solver returns a
:class:`drakehand.end_to_end.outcome.SolverOutcome`.
"""

from drakehand.end_to_end.fit import fit_end_to_end
from drakehand.end_to_end.problem import SOLVERS, EndToEndConfig, EndToEndProblem

__all__ = ["EndToEndConfig", "EndToEndProblem", "SOLVERS", "fit_end_to_end"]
