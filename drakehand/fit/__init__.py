"""The end-to-end fit: joint-angle trajectories, scales and marker offsets from 2D keypoints.

One problem definition (:mod:`drakehand.fit.problem`) lowered to Ceres (the fast default,
:mod:`drakehand.fit.ceres_lowering`) and to a Drake ``MathematicalProgram`` for SNOPT / IPOPT and
user extensions (:mod:`drakehand.fit.program_lowering`); :func:`drakehand.fit.solve.fit_end_to_end`
is the entry point.
"""
