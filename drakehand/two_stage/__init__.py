"""The two-stage method: robust triangulation, filtering, scaling, then per-frame inverse
kinematics (:func:`fit_two_stage`).

- :mod:`drakehand.two_stage.triangulation`, :mod:`drakehand.two_stage.filtering`,
  :mod:`drakehand.two_stage.scaling`, :mod:`drakehand.two_stage.inverse_kinematics`: the stages;
- :mod:`drakehand.two_stage.block_least_squares`: the bounded Levenberg-Marquardt solver of frame
  blocks (and shared parameters) that scaling and IK use;
- :mod:`drakehand.two_stage.pipeline`: the stages in order, returning a ``Reconstruction``.
"""

from drakehand.two_stage.pipeline import TwoStageConfig, fit_two_stage

__all__ = ["TwoStageConfig", "fit_two_stage"]
