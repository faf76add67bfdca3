"""Compiled kernels of the robust reprojection term: one pass over every (frame, keypoint, camera)
observation gives the term's value and, per keypoint, its Gauss-Newton normal terms.

For an observation with pixel error e (2,), weight w (confidence / number of observations) and
projection Jacobian J = d uv / d p_W (2, 3), the term is w rho(|e|^2) and its Gauss-Newton model
(the one of ``ReprojectionBatch.irls_form``) contributes w rho' J^T J to the keypoint's (3, 3)
matrix and w rho' J^T e to its (3,) vector; summed over the cameras they are all the linearisation
needs from the cameras (the kinematic Jacobians multiply them per keypoint).

The projection is the one of :mod:`drakehand.camera` (OpenCV's pinhole with k1, k2, p1, p2, k3). An
observation is used where its weight is > 0 and the point is more than ``MIN_DEPTH_M`` in front of
the camera (:meth:`drakehand.camera.Camera.in_front`).

The arithmetic is a few hundred operations per observation on numbers that stay in registers;
written with NumPy it is dozens of passes over (cameras, frames, keypoints) arrays (six times
slower), so the pass is a small Cython extension, ``_reprojection_kernel``, compiled when the
package is built.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drakehand.camera import CameraRig
from drakehand.end_to_end import _reprojection_kernel
from drakehand.end_to_end.losses import LOSSES, RobustLoss

MIN_DEPTH_M = 1e-6


@dataclass(frozen=True)
class RigArrays:
    """A rig's cameras as arrays (C cameras).

    Attributes:
        R_CW: (C, 3, 3) rotations world -> camera.   p_CW: (C, 3) translations (m).
        intrinsics: (C, 4) fx, fy, cx, cy (pixels).   distortion: (C, 5) k1, k2, p1, p2, k3.
    """

    R_CW: np.ndarray
    p_CW: np.ndarray
    intrinsics: np.ndarray
    distortion: np.ndarray

    @classmethod
    def of(cls, rig: CameraRig) -> "RigArrays":
        cams = rig.cameras
        return cls(np.ascontiguousarray([c.R_CW for c in cams], float),
                   np.ascontiguousarray([c.p_CW for c in cams], float),
                   np.ascontiguousarray([[c.K[0, 0], c.K[1, 1], c.K[0, 2], c.K[1, 2]] for c in cams], float),
                   np.ascontiguousarray([c.distortion for c in cams], float))


def reprojection_cost(rig: RigArrays, p_W: np.ndarray, uv: np.ndarray, weight: np.ndarray,
                      loss: RobustLoss) -> float:
    """sum w rho(|e|^2) over the used observations.

    Args:
        p_W: (F, K, 3) keypoint positions (m).   uv: (C, F, K, 2) observed pixels (any value
        where unobserved).   weight: (C, F, K) w (0: not used).
    """
    return _run(rig, p_W, uv, weight, loss, None, None)


def normal_terms(rig: RigArrays, p_W: np.ndarray, uv: np.ndarray, weight: np.ndarray,
                 loss: RobustLoss) -> tuple[float, np.ndarray, np.ndarray]:
    """The cost (as :func:`reprojection_cost`), then per keypoint sum_c w rho' J^T J (F, K, 3, 3)
    and sum_c w rho' J^T e (F, K, 3), J = d uv / d p_W in pixels per metre; arguments as there."""
    F, K = p_W.shape[:2]
    JtJ, Jte = np.zeros((F, K, 3, 3)), np.zeros((F, K, 3))
    return _run(rig, p_W, uv, weight, loss, JtJ, Jte), JtJ, Jte


def _run(rig, p_W, uv, weight, loss, JtJ, Jte) -> float:
    C, F, K = weight.shape
    if p_W.shape != (F, K, 3) or uv.shape != (C, F, K, 2) or rig.R_CW.shape[0] != C:
        raise ValueError(f"reprojection kernel: shapes p_W {p_W.shape}, uv {uv.shape}, weight {weight.shape} "
                         f"and {rig.R_CW.shape[0]} cameras do not match")
    with_terms = JtJ is not None
    if not with_terms:
        JtJ, Jte = np.zeros((0, 0, 3, 3)), np.zeros((0, 0, 3))
    return _reprojection_kernel.reprojection_pass(np.ascontiguousarray(p_W, float), np.ascontiguousarray(uv, float),
                             np.ascontiguousarray(weight, float), rig.R_CW, rig.p_CW, rig.intrinsics,
                             rig.distortion, LOSSES.index(loss.kind), float(loss.scale_px), MIN_DEPTH_M,
                             with_terms, JtJ, Jte)


def add_offset_columns(T: np.ndarray, R_WB: np.ndarray, rows: np.ndarray, columns: np.ndarray, H: np.ndarray) -> None:
    """H[f, rows[i], columns[k] + b] += (T[f, k]^T R_WB[f, k])[i, b], in place: a keypoint's block
    of the coordinate-offset Hessian dq^T (w rho' J^T J) R_WB from T = (w rho' J^T J) dq.

    Args:
        T: (F, K, 3, n).   R_WB: (F, K, 3, 3) d p / d offset.   rows: (n,) rows of H.
        columns: (K,) each keypoint's first offset column.   H: (F, n_rows, n_columns), C-ordered.
    """
    F, K, _, n = T.shape
    rows, columns = np.asarray(rows, np.intp), np.asarray(columns, np.intp)
    if (R_WB.shape != (F, K, 3, 3) or rows.shape != (n,) or columns.shape != (K,) or H.shape[0] != F
            or not H.flags.c_contiguous or (n and not 0 <= rows.min() <= rows.max() < H.shape[1])
            or (K and not 0 <= columns.min() <= columns.max() + 2 < H.shape[2])):
        raise ValueError(f"add_offset_columns: T {T.shape}, R_WB {R_WB.shape}, rows {rows.shape}, columns "
                         f"{columns.shape} and H {H.shape} do not match")
    _reprojection_kernel.add_offset_columns(np.ascontiguousarray(T, float), np.ascontiguousarray(R_WB, float),
                                            np.ascontiguousarray(rows), np.ascontiguousarray(columns), H)
