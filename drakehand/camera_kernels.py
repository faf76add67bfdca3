"""Compiled passes over every (camera, frame, keypoint) observation of a calibrated rig: the robust
reprojection cost, its Gauss-Newton normal terms per keypoint, and each view's pixel error.

For an observation with pixel error e (2,), weight w and projection Jacobian J = d uv / d p_W
(2, 3), the cost term is w rho(|e|^2) with a robust loss rho ("huber", "cauchy" or "none" for
rho(s) = s, scale delta in px); its Gauss-Newton model (the one of
``drakehand.end_to_end.problem.ReprojectionBatch.irls_form``) contributes w rho' J^T J to the
keypoint's (3, 3) matrix and w rho' J^T e to its (3,) vector. Summed over the cameras they are all
a least-squares solver needs from the cameras: the end-to-end fit multiplies them by the kinematic
Jacobians, the triangulation solves them per point.

The projection is the one of :mod:`drakehand.camera` (OpenCV's pinhole with k1, k2, p1, p2, k3). An
observation is used where its weight is > 0 and the point is more than ``MIN_DEPTH_M`` in front of
the camera (:meth:`drakehand.camera.Camera.in_front`).

The arithmetic is a few hundred operations per observation on numbers that stay in registers;
written with NumPy it is dozens of passes over (cameras, frames, keypoints) arrays (six times
slower), so the passes are a small Cython extension, ``_camera_kernel``, compiled when the package
is built.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drakehand import _camera_kernel
from drakehand.base.options import check_choice
from drakehand.camera import CameraRig

MIN_DEPTH_M = 1e-6
LOSS_CODES = {"huber": 0, "cauchy": 1, "none": 2}  # (the kernel's)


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
                      loss: str = "none", scale_px: float = 1.0) -> float:
    """sum w rho(|e|^2) over the used observations.

    Args:
        p_W: (F, K, 3) keypoint positions (m).   uv: (C, F, K, 2) observed pixels (any value
        where the weight is 0).   weight: (C, F, K) w (0: not used).
        loss: the robust loss's kind, ``scale_px`` its scale delta.
    """
    return _run(rig, p_W, uv, weight, loss, scale_px, None, None)


def normal_terms(rig: RigArrays, p_W: np.ndarray, uv: np.ndarray, weight: np.ndarray,
                 loss: str = "none", scale_px: float = 1.0) -> tuple[float, np.ndarray, np.ndarray]:
    """The cost (as :func:`reprojection_cost`), then per keypoint sum_c w rho' J^T J (F, K, 3, 3)
    and sum_c w rho' J^T e (F, K, 3), J = d uv / d p_W in pixels per metre; arguments as there."""
    F, K = p_W.shape[:2]
    JtJ, Jte = np.zeros((F, K, 3, 3)), np.zeros((F, K, 3))
    return _run(rig, p_W, uv, weight, loss, scale_px, JtJ, Jte), JtJ, Jte


def view_errors(rig: RigArrays, p_W: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(C, F, K) |project_c(p) - uv| (px) of every view; NaN where the point or the observation is
    not finite or the point is not in front of the camera. p_W (F, K, 3) m, uv (C, F, K, 2)."""
    C = rig.R_CW.shape[0]
    F, K = p_W.shape[:2]
    _check(rig, p_W, uv, (C, F, K))
    out = np.empty((C, F, K))
    _camera_kernel.view_errors(np.ascontiguousarray(p_W, float), np.asarray(uv, float), rig.R_CW, rig.p_CW,
                               rig.intrinsics, rig.distortion, MIN_DEPTH_M, out)
    return out


def _check(rig: RigArrays, p_W: np.ndarray, uv: np.ndarray, weight_shape: tuple) -> None:
    C, F, K = weight_shape
    if p_W.shape != (F, K, 3) or uv.shape != (C, F, K, 2) or rig.R_CW.shape[0] != C:
        raise ValueError(f"camera kernel: shapes p_W {p_W.shape}, uv {uv.shape}, weight {weight_shape} "
                         f"and {rig.R_CW.shape[0]} cameras do not match")


def _run(rig, p_W, uv, weight, loss, scale_px, JtJ, Jte) -> float:
    _check(rig, p_W, uv, weight.shape)
    check_choice("robust loss kind", loss, LOSS_CODES)
    with_terms = JtJ is not None
    if not with_terms:
        JtJ, Jte = np.zeros((0, 0, 3, 3)), np.zeros((0, 0, 3))
    return _camera_kernel.reprojection_pass(np.ascontiguousarray(p_W, float), np.asarray(uv, float),
                                            np.ascontiguousarray(weight, float), rig.R_CW, rig.p_CW, rig.intrinsics,
                                            rig.distortion, LOSS_CODES[loss], float(scale_px), MIN_DEPTH_M,
                                            with_terms, JtJ, Jte)

