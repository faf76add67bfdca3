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
written with NumPy it is dozens of passes over (cameras, frames, keypoints) arrays, so it is
compiled with Numba instead (the compiled code is cached on disk).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from drakehand.camera import CameraRig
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
    return _kernel(np.ascontiguousarray(p_W, float), np.ascontiguousarray(uv, float),
                   np.ascontiguousarray(weight, float), rig.R_CW, rig.p_CW, rig.intrinsics, rig.distortion,
                   LOSSES.index(loss.kind), float(loss.scale_px), with_terms, JtJ, Jte)


@numba.njit(cache=True, nogil=True)
def _kernel(p_W, uv, weight, R, t, intrinsics, distortion, loss, delta, with_terms, JtJ, Jte):
    C, F, K = weight.shape
    d2 = delta * delta
    total = 0.0
    for f in range(F):
        for k in range(K):
            px, py, pz = p_W[f, k, 0], p_W[f, k, 1], p_W[f, k, 2]
            a00 = a01 = a02 = a11 = a12 = a22 = 0.0
            b0 = b1 = b2 = 0.0
            for c in range(C):
                w = weight[c, f, k]
                if not w > 0.0:
                    continue
                zc = R[c, 2, 0] * px + R[c, 2, 1] * py + R[c, 2, 2] * pz + t[c, 2]
                if not zc > MIN_DEPTH_M:
                    continue
                xc = R[c, 0, 0] * px + R[c, 0, 1] * py + R[c, 0, 2] * pz + t[c, 0]
                yc = R[c, 1, 0] * px + R[c, 1, 1] * py + R[c, 1, 2] * pz + t[c, 1]
                inv_z = 1.0 / zc
                x, y = xc * inv_z, yc * inv_z
                k1, k2, p1, p2, k3 = (distortion[c, 0], distortion[c, 1], distortion[c, 2], distortion[c, 3],
                                      distortion[c, 4])
                r2 = x * x + y * y
                radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
                xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
                yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
                fx, fy = intrinsics[c, 0], intrinsics[c, 1]
                ex = fx * xd + intrinsics[c, 2] - uv[c, f, k, 0]
                ey = fy * yd + intrinsics[c, 3] - uv[c, f, k, 1]
                s = ex * ex + ey * ey
                if loss == 0:  # huber
                    if s <= d2:
                        rho, drho = s, 1.0
                    else:
                        root = np.sqrt(s)
                        rho, drho = 2.0 * delta * root - d2, delta / root
                elif loss == 1:  # cauchy
                    rho, drho = d2 * np.log1p(s / d2), 1.0 / (1.0 + s / d2)
                else:
                    rho, drho = s, 1.0
                total += w * rho
                if not with_terms:
                    continue
                # J = diag(fx, fy) J_d [[1/z, 0, -x/z], [0, 1/z, -y/z]] R
                d_radial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
                j00 = fx * (radial + 2.0 * x * x * d_radial + 2.0 * p1 * y + 6.0 * p2 * x)
                j01 = fx * (2.0 * x * y * d_radial + 2.0 * p1 * x + 2.0 * p2 * y)
                j10 = fy * (2.0 * x * y * d_radial + 2.0 * p1 * x + 2.0 * p2 * y)
                j11 = fy * (radial + 2.0 * y * y * d_radial + 6.0 * p1 * y + 2.0 * p2 * x)
                c00, c01, c02 = j00 * inv_z, j01 * inv_z, -(j00 * x + j01 * y) * inv_z
                c10, c11, c12 = j10 * inv_z, j11 * inv_z, -(j10 * x + j11 * y) * inv_z
                u0 = c00 * R[c, 0, 0] + c01 * R[c, 1, 0] + c02 * R[c, 2, 0]
                u1 = c00 * R[c, 0, 1] + c01 * R[c, 1, 1] + c02 * R[c, 2, 1]
                u2 = c00 * R[c, 0, 2] + c01 * R[c, 1, 2] + c02 * R[c, 2, 2]
                v0 = c10 * R[c, 0, 0] + c11 * R[c, 1, 0] + c12 * R[c, 2, 0]
                v1 = c10 * R[c, 0, 1] + c11 * R[c, 1, 1] + c12 * R[c, 2, 1]
                v2 = c10 * R[c, 0, 2] + c11 * R[c, 1, 2] + c12 * R[c, 2, 2]
                g = w * drho
                a00 += g * (u0 * u0 + v0 * v0)
                a01 += g * (u0 * u1 + v0 * v1)
                a02 += g * (u0 * u2 + v0 * v2)
                a11 += g * (u1 * u1 + v1 * v1)
                a12 += g * (u1 * u2 + v1 * v2)
                a22 += g * (u2 * u2 + v2 * v2)
                b0 += g * (u0 * ex + v0 * ey)
                b1 += g * (u1 * ex + v1 * ey)
                b2 += g * (u2 * ex + v2 * ey)
            if with_terms:
                JtJ[f, k, 0, 0], JtJ[f, k, 0, 1], JtJ[f, k, 0, 2] = a00, a01, a02
                JtJ[f, k, 1, 0], JtJ[f, k, 1, 1], JtJ[f, k, 1, 2] = a01, a11, a12
                JtJ[f, k, 2, 0], JtJ[f, k, 2, 1], JtJ[f, k, 2, 2] = a02, a12, a22
                Jte[f, k, 0], Jte[f, k, 1], Jte[f, k, 2] = b0, b1, b2
    return total
