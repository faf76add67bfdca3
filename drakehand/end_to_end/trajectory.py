"""Trajectory parameterisations: coordinates of every frame as a sparse linear function of
trajectory variables, q_f = sum_j weight[f, j] * V[index[f, j]].

- :func:`per_frame`: one variable vector per frame (the identity);
- :func:`bspline`: a clamped uniform cubic B-spline (Drake ``BsplineBasis``, order 4) with a knot
  every ``spacing`` frames; bounds on the control points keep the whole curve inside them (convex
  hull property), so joint limits stay exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TrajectoryBasis:
    """Attributes:
        index: (F, w) variable indices per frame (increasing along w).
        weight: (F, w) their weights (rows sum to 1).
        n_variables: number of variable vectors.
        spacing: frames per variable (1 for per-frame), used to scale the smoothness term.
    """

    index: np.ndarray
    weight: np.ndarray
    n_variables: int
    spacing: float

    @property
    def n_frames(self) -> int:
        return self.index.shape[0]

    @property
    def is_per_frame(self) -> bool:
        """True when the variables are the frames' coordinates (the identity)."""
        return self.index.shape[1] == 1 and self.n_variables == self.n_frames

    @property
    def bandwidth(self) -> int:
        """Largest index distance coupled by a frame or by the second differences (>= 2)."""
        return max(int(np.max(self.index[:, -1] - self.index[:, 0])), 2)

    def evaluate(self, V: np.ndarray) -> np.ndarray:
        """(n_variables, n) -> (F, n) coordinates."""
        return np.einsum("fw,fwn->fn", self.weight, V[self.index])

    def fit(self, q: np.ndarray) -> np.ndarray:
        """Least-squares variables (n_variables, n) reproducing (F, n) coordinates."""
        if self.is_per_frame:
            return np.array(q, float)
        B = np.zeros((self.n_frames, self.n_variables))
        np.add.at(B, (np.arange(self.n_frames)[:, None], self.index), self.weight)
        return np.linalg.lstsq(B, q, rcond=None)[0]


def per_frame(n_frames: int) -> TrajectoryBasis:
    return TrajectoryBasis(np.arange(n_frames)[:, None], np.ones((n_frames, 1)), n_frames, 1.0)


def bspline(n_frames: int, spacing: int) -> TrajectoryBasis:
    """Cubic B-spline over frame numbers 0 .. F-1 with a knot every ``spacing`` frames."""
    from pydrake.math import BsplineBasis, KnotVectorType

    if spacing < 1:
        raise ValueError(f"knot_spacing_frames: expected >= 1, got {spacing}")
    n_basis = max(4, int(np.ceil((n_frames - 1) / spacing)) + 3)
    basis = BsplineBasis(4, n_basis, KnotVectorType.kClampedUniform, 0.0, float(max(n_frames - 1, 1)))
    index = np.empty((n_frames, 4), int)
    weight = np.empty((n_frames, 4))
    for f in range(n_frames):
        active = basis.ComputeActiveBasisFunctionIndices(float(f))
        index[f] = active
        weight[f] = [basis.EvaluateBasisFunctionI(i, float(f)) for i in active]
    return TrajectoryBasis(index, weight, n_basis, (n_frames - 1) / max(n_basis - 3, 1))
