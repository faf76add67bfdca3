"""Robust triangulation of 2D keypoints from all cameras.

Per point: confidence-weighted DLT over the cameras whose keypoint passes the confidence threshold,
then iterative exclusion of the worst camera while its reprojection error exceeds a pixel
threshold (never below ``min_cameras``), re-admission of excluded cameras that agree with the final
point, and a few Gauss-Newton steps on the weighted reprojection error. Each step runs on all points
at once, so the cost grows linearly with the number of cameras (no search over camera subsets).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drakehand.camera import CameraRig
from drakehand.keypoints import Keypoints2D


@dataclass(frozen=True)
class TriangulationConfig:
    """Attributes:
        min_confidence: keypoints below it are not used (the reference study: 0.25).
        reprojection_threshold_px: a camera whose reprojection error exceeds it is an outlier.
        min_cameras: fewest cameras a point may rest on (>= 2).
        weight_by_confidence: weight each camera's DLT rows and residuals by its confidence.
        refine_iterations: Gauss-Newton steps on the reprojection error (0 = plain DLT result).
    """

    min_confidence: float = 0.25
    reprojection_threshold_px: float = 15.0
    min_cameras: int = 2
    weight_by_confidence: bool = True
    refine_iterations: int = 3

    def __post_init__(self):
        if self.min_cameras < 2:
            raise ValueError(f"min_cameras: expected >= 2, got {self.min_cameras}")
        if not self.reprojection_threshold_px > 0:
            raise ValueError(f"reprojection_threshold_px: expected > 0, got {self.reprojection_threshold_px}")
        if not 0 <= self.min_confidence <= 1:
            raise ValueError(f"min_confidence: expected in [0, 1], got {self.min_confidence}")
        if self.refine_iterations < 0:
            raise ValueError(f"refine_iterations: expected >= 0, got {self.refine_iterations}")


@dataclass(frozen=True)
class Triangulation:
    """Triangulated keypoints with per-point diagnostics.

    Attributes:
        points: (F, K, 3) world positions (m); NaN where fewer than ``min_cameras`` cameras agree.
        cameras_used: (C, F, K) cameras the point rests on.
        camera_error_px: (C, F, K) reprojection error of every camera that saw the point (NaN
            elsewhere), used or not.
        reprojection_error_px: (F, K) mean reprojection error over the used cameras.
        keypoint_names, camera_names: labels.
        fps: frames per second.
    """

    points: np.ndarray
    cameras_used: np.ndarray
    camera_error_px: np.ndarray
    reprojection_error_px: np.ndarray
    keypoint_names: tuple[str, ...]
    camera_names: tuple[str, ...]
    fps: float

    @property
    def n_cameras_used(self) -> np.ndarray:
        """(F, K) number of cameras each point rests on."""
        return self.cameras_used.sum(axis=0)


def triangulate(rig: CameraRig, keypoints: Keypoints2D,
                config: TriangulationConfig = TriangulationConfig()) -> Triangulation:
    """Robustly triangulate every keypoint and frame (see the module docstring).

    Raises:
        ValueError: if the keypoints' cameras are not the rig's cameras in the same order.
    """
    if keypoints.camera_names != rig.names:
        raise ValueError(f"keypoints cameras {list(keypoints.camera_names)} differ from the rig's "
                         f"{list(rig.names)} (select or reorder them first)")
    C, F, K = keypoints.n_cameras, keypoints.n_frames, keypoints.n_keypoints
    uv = keypoints.uv.reshape(C, F * K, 2)
    confidence = keypoints.confidence.reshape(C, F * K)
    candidate = keypoints.observed(config.min_confidence).reshape(C, F * K)
    weight = confidence if config.weight_by_confidence else np.ones_like(confidence)
    used = candidate.copy()
    threshold = config.reprojection_threshold_px

    points = _dlt(rig, uv, weight * used)
    active = np.nonzero(used.sum(axis=0) > config.min_cameras)[0]
    for _ in range(C):
        if active.size == 0:
            break
        error = _camera_errors(rig, points[active], uv[:, active], used[:, active])
        worst = np.argmax(np.where(used[:, active], error, -np.inf), axis=0)
        worst_error = error[worst, np.arange(active.size)]
        drop = worst_error > threshold
        if not np.any(drop):
            break
        changed = active[drop]
        used[worst[drop], changed] = False
        points[changed] = _dlt(rig, uv[:, changed], (weight * used)[:, changed])
        active = changed[used[:, changed].sum(axis=0) > config.min_cameras]
    # Re-admit cameras that agree with the cleaned point, then refine on the final set.
    error = _camera_errors(rig, points, uv, candidate)
    readmit = candidate & ~used & (error <= threshold)
    if np.any(readmit):
        changed = np.nonzero(readmit.any(axis=0))[0]
        used |= readmit
        points[changed] = _dlt(rig, uv[:, changed], (weight * used)[:, changed])
    for _ in range(config.refine_iterations):
        points = _gauss_newton_step(rig, points, uv, weight * used)
    error = _camera_errors(rig, points, uv, candidate)
    # A point whose remaining cameras still disagree (e.g. two inconsistent views) is rejected.
    used &= error <= threshold
    valid = (used.sum(axis=0) >= config.min_cameras) & np.isfinite(points).all(axis=1)
    points[~valid] = np.nan
    used[:, ~valid] = False
    with np.errstate(invalid="ignore"):
        mean_error = np.where(valid, np.nansum(np.where(used, error, 0.0), axis=0) /
                              np.maximum(used.sum(axis=0), 1), np.nan)
    return Triangulation(
        points=points.reshape(F, K, 3), cameras_used=used.reshape(C, F, K),
        camera_error_px=error.reshape(C, F, K), reprojection_error_px=mean_error.reshape(F, K),
        keypoint_names=keypoints.keypoint_names, camera_names=keypoints.camera_names,
        fps=keypoints.fps)


def _dlt(rig: CameraRig, uv: np.ndarray, weights: np.ndarray) -> np.ndarray:
    return rig.triangulate_dlt(uv, weights)


def _camera_errors(rig: CameraRig, points: np.ndarray, uv: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(C, N) reprojection error (px) of each camera's keypoint; NaN where not masked or no point."""
    with np.errstate(invalid="ignore"):
        projected = rig.project(np.nan_to_num(points))
        error = np.linalg.norm(projected - uv, axis=-1)
        behind = ~rig.in_front(np.nan_to_num(points))
    error[~mask | behind | ~np.isfinite(points).all(axis=1)[None]] = np.nan
    return error


def _gauss_newton_step(rig: CameraRig, points: np.ndarray, uv: np.ndarray, weights: np.ndarray
                       ) -> np.ndarray:
    """One weighted Gauss-Newton step on sum_c w_c |project_c(X) - uv_c|^2 for every point."""
    ok = np.isfinite(points).all(axis=1)
    if not np.any(ok):
        return points
    X = points[ok]
    projected, J = rig.project_with_jacobian(X)  # (C, N, 2), (C, N, 2, 3)
    w = np.where(np.isfinite(uv[:, ok]).all(-1), weights[:, ok], 0.0)
    r = np.nan_to_num(projected - uv[:, ok])
    JtJ = np.einsum("cn,cnai,cnaj->nij", w, J, J)
    Jtr = np.einsum("cn,cnai,cna->ni", w, J, r)
    enough = (w > 0).sum(axis=0) >= 2
    step = np.zeros_like(X)
    if np.any(enough):
        step[enough] = np.linalg.solve(JtJ[enough] + 1e-9 * np.eye(3), Jtr[enough][..., None])[..., 0]
    out = points.copy()
    out[ok] = X - step
    return out
