"""Constraints written once for many frames of the end-to-end program.

A frame constraint is a vectorised function of the same variables in every frame (e.g. a frame's
coordinates, the scales and some offsets), lower <= c(X_f) <= upper. It enters the program as one
ordinary Drake constraint binding per frame (SNOPT and IPOPT see them as any other, with the
function's exact gradients), and solver "al" (``augmented_lagrangian``) evaluates all frames of it in one
call. :func:`add_marker_distance` is one: the distance of a marker to a point per frame (a fingertip
on a ball's surface) or to another marker (a pinch).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from pydrake.autodiffutils import AutoDiffXd, ExtractGradient, ExtractValue

from drakehand.end_to_end.program_lowering import EndToEndProgram

FrameFunction = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
"""(X (B, k) the variables of B frames, frames (B,) their positions in the constraint's frame
list) -> values (B, rows), Jacobians (B, rows, k)."""


@dataclass
class FrameConstraint:
    """One frame constraint of a program: its function, variables (F, k) per frame, bounds
    (F, rows) and the per-frame bindings (described "<name>[<frame>]")."""

    name: str
    function: FrameFunction
    variables: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    bindings: list = field(default_factory=list)
    _cache: tuple = field(default=(None, None), repr=False)

    def evaluate_all(self, x: np.ndarray, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Values (F, rows) and Jacobians (F, rows, k) at the program's variables x (num_vars,),
        ``index`` (F, k) the constraint's variables' indices; kept for the same (unchanged) x."""
        key, value = self._cache
        if key is x:
            return value
        value = self.function(x[index], np.arange(len(index)))
        self._cache = (x, value)
        return value


def add_frame_constraint(program: EndToEndProgram, name: str, function: FrameFunction, variables: np.ndarray,
                         lower, upper) -> FrameConstraint:
    """Add lower <= function(X_f) <= upper for every row f of ``variables`` (F, k) (decision
    variables, the same kind in every row), one binding per frame, described "<name>[f]"; the
    bounds are (rows,) for every frame or (F, rows) per frame.

    Raises:
        ValueError: if the name is taken or the bounds do not match the function's rows.
    """
    if name in program.frame_constraints:
        raise ValueError(f"frame constraint {name!r}: the program has one of that name already")
    variables = np.asarray(variables, dtype=object)
    F = len(variables)
    lower, upper = (np.asarray(b, float).reshape(F, -1) if np.ndim(b) == 2 else
                    np.tile(np.atleast_1d(np.asarray(b, float)), (F, 1)) for b in (lower, upper))
    constraint = FrameConstraint(name, function, variables, lower, upper)
    for f, row in enumerate(variables):
        binding = program.prog.AddConstraint(_one_frame(function, f), lower[f], upper[f], row)
        binding.evaluator().set_description(f"{name}[{f}]")
        constraint.bindings.append(binding)
    program.frame_constraints[name] = constraint
    return constraint


def _one_frame(function: FrameFunction, f: int):
    def evaluate(x):
        if x.dtype == object:  # AutoDiffXd: chain the function's Jacobian through x's derivatives
            value, J = function(ExtractValue(x).reshape(1, -1), np.array([f]))
            dx = ExtractGradient(x)
            return np.array([AutoDiffXd(v, g @ dx) for v, g in zip(value[0], J[0])])
        return function(np.asarray(x, float).reshape(1, -1), np.array([f]))[0][0]
    return evaluate


def add_marker_distance(program: EndToEndProgram, marker: str, *, points: np.ndarray | None = None,
                        other: str | None = None, frames=None, recording: int = 0, lower, upper,
                        name: str | None = None) -> FrameConstraint:
    """lower <= |p_marker - target| <= upper (m; scalars, or (len(frames),) per frame) in the
    given frames (default all) of a recording, the target a point per frame (``points``
    (len(frames), 3), m, world) or a second marker (``other``). Depends on the frame's
    coordinates, the scales and the markers' offsets."""
    if (points is None) == (other is None):
        raise ValueError("add_marker_distance: give points or other, not both")
    model = program.problem.model
    q = program.q[recording]
    frames = np.arange(q.shape[0]) if frames is None else np.asarray(frames, int)
    markers = [marker] if other is None else [marker, other]
    index = model.marker_index(markers)
    if points is not None:
        points = np.asarray(points, float)
        if points.shape != (len(frames), 3):
            raise ValueError(f"add_marker_distance: points: expected shape ({len(frames)}, 3), got {points.shape}")
    n_q, G = model.n_coordinates, model.n_scale_groups
    offsets = program.offsets[index].reshape(len(index), 3)
    variables = np.array([np.r_[q[f], program.scales, offsets.ravel()] for f in frames], dtype=object)

    def distance(X, rows):
        o = np.zeros((model.n_markers, 3))
        o[index] = X[0, n_q + G:].reshape(-1, 3)
        kin = model.marker_kinematics(X[:, :n_q], X[0, n_q:n_q + G], o, markers=markers)
        target = points[rows] if points is not None else kin.positions[:, 1]
        d = kin.positions[:, 0] - target
        length = np.linalg.norm(d, axis=1)
        u = d / np.maximum(length, 1e-12)[:, None]
        dq = kin.d_coordinates[:, 0] - (0 if points is not None else kin.d_coordinates[:, 1])
        ds = kin.d_scales[:, 0] - (0 if points is not None else kin.d_scales[:, 1])
        do = [np.einsum("bi,bij->bj", u, kin.d_offsets[:, 0])]
        if points is None:
            do.append(-np.einsum("bi,bij->bj", u, kin.d_offsets[:, 1]))
        J = np.concatenate([np.einsum("bi,bin->bn", u, dq), np.einsum("bi,bin->bn", u, ds)] + do, axis=1)
        return length[:, None], J[:, None, :]

    label = name or f"distance {marker}-{other or 'point'}"
    bounds = [np.reshape(b, (-1, 1)) if np.ndim(b) == 1 else [b] for b in (lower, upper)]
    return add_frame_constraint(program, label, distance, variables, *bounds)
