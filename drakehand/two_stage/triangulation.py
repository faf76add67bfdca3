"""Robust triangulation of 2D keypoints from all cameras.

Per point: confidence-weighted DLT over the cameras whose keypoint passes the confidence threshold,
then iterative exclusion of the worst camera while its reprojection error exceeds a pixel
threshold (never below ``min_cameras``), re-admission of excluded cameras that agree with the final
point, and a few Gauss-Newton steps on the weighted reprojection error. Each step runs on all points
at once, so the cost grows linearly with the number of cameras (no search over camera subsets).

The threshold is relative to the detections' own spread: a first pass with the floor
``reprojection_threshold_px`` gives every keypoint's typical disagreement between views (the median
reprojection error of all its candidate views at the first-pass points, robust to up to half of them
being wrong), and the next pass uses ``spread_factor`` x that spread as the keypoint's threshold,
between the floor and ``max_threshold_px``; the spread is re-read from each pass's points (which
rest on more views than the first's) until the thresholds change by less than 5 %, at most three
times. A detector whose hands disagree by 20-40 px between
views so keeps every consistent view instead of resting each hand point on the two that happen to
agree best; gross errors stay far outside the threshold.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drakehand import camera_kernels
from drakehand.camera import CameraRig
from drakehand.keypoints import Keypoints2D
from drakehand.nan_median import nanmedian


@dataclass(frozen=True)
class TriangulationConfig:
    """Attributes:
        min_confidence: keypoints below it are not used (the reference study: 0.25).
        reprojection_threshold_px: a camera whose reprojection error exceeds it is an outlier (the
            floor of the adaptive threshold).
        adaptive_threshold: raise each keypoint's threshold to ``spread_factor`` x its spread
            between views (module docstring).
        spread_factor: threshold in units of the spread sigma (px per image axis) estimated from the
            median error (a 2D Gaussian error's norm has median 1.177 sigma; 3 sigma keeps 99 % of it).
        max_threshold_px: the adaptive threshold's ceiling.
        min_cameras: fewest cameras a point may rest on (>= 2).
        weight_by_confidence: weight each camera's DLT rows and residuals by its confidence.
        refine_iterations: Gauss-Newton steps on the reprojection error (0 = plain DLT result).
    """

    min_confidence: float = 0.25
    reprojection_threshold_px: float = 15.0
    adaptive_threshold: bool = True
    spread_factor: float = 3.0
    max_threshold_px: float = 60.0
    min_cameras: int = 2
    weight_by_confidence: bool = True
    refine_iterations: int = 3

    def __post_init__(self):
        if self.min_cameras < 2:
            raise ValueError(f"min_cameras: expected >= 2, got {self.min_cameras}")
        if not self.reprojection_threshold_px > 0:
            raise ValueError(f"reprojection_threshold_px: expected > 0, got {self.reprojection_threshold_px}")
        if not self.max_threshold_px >= self.reprojection_threshold_px:
            raise ValueError(f"max_threshold_px: expected >= reprojection_threshold_px "
                             f"({self.reprojection_threshold_px}), got {self.max_threshold_px}")
        if not self.spread_factor > 0:
            raise ValueError(f"spread_factor: expected > 0, got {self.spread_factor}")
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
        threshold_px: (K,) the outlier threshold each keypoint was triangulated with.
        keypoint_names, camera_names: labels.
        fps: frames per second.
    """

    points: np.ndarray
    cameras_used: np.ndarray
    camera_error_px: np.ndarray
    reprojection_error_px: np.ndarray
    threshold_px: np.ndarray
    keypoint_names: tuple[str, ...]
    camera_names: tuple[str, ...]
    fps: float

    @property
    def n_cameras_used(self) -> np.ndarray:
        """(F, K) number of cameras each point rests on."""
        return self.cameras_used.sum(axis=0)

    def median_error_by_camera(self) -> dict[str, float]:
        """Each camera's median reprojection error (px) over the points it was used for (NaN for a
        camera used for none): how well the views agree through the calibration."""
        out = {}
        for c, name in enumerate(self.camera_names):
            errors = self.camera_error_px[c][self.cameras_used[c] & np.isfinite(self.camera_error_px[c])]
            out[name] = float(np.median(errors)) if errors.size else float("nan")
        return out

    @property
    def fraction_of_views_kept(self) -> float:
        """Of the views whose keypoint was seen (finite error at the final point), those used."""
        seen = np.isfinite(self.camera_error_px)
        return float(self.cameras_used[seen].mean()) if seen.any() else float("nan")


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
    threshold = np.full(K, config.reprojection_threshold_px)
    arrays = camera_kernels.RigArrays.of(rig)
    points, used, error = _robust_pass(rig, arrays, uv, weight, candidate, np.tile(threshold, F), config)
    n_views = candidate.sum(axis=0).reshape(F, K)
    for _ in range(ADAPTIVE_PASSES if config.adaptive_threshold else 0):
        new = _spread_thresholds(error.reshape(C, F, K), n_views, config)
        if np.all(np.abs(new - threshold) <= 0.05 * threshold):
            break
        threshold = new
        points, used, error = _robust_pass(rig, arrays, uv, weight, candidate, np.tile(threshold, F), config)
    valid = used.any(axis=0)
    with np.errstate(invalid="ignore"):
        mean_error = np.where(valid, np.nansum(np.where(used, error, 0.0), axis=0) /
                              np.maximum(used.sum(axis=0), 1), np.nan)
    return Triangulation(
        points=points.reshape(F, K, 3), cameras_used=used.reshape(C, F, K),
        camera_error_px=error.reshape(C, F, K), reprojection_error_px=mean_error.reshape(F, K),
        threshold_px=threshold, keypoint_names=keypoints.keypoint_names,
        camera_names=keypoints.camera_names, fps=keypoints.fps)


ADAPTIVE_PASSES = 3  # re-estimations of the spread; each starts from points that kept more views
RAYLEIGH_MEDIAN = np.sqrt(2 * np.log(2))  # median of |e| / sigma for a 2D Gaussian error e


def _spread_thresholds(error: np.ndarray, n_views: np.ndarray, config: TriangulationConfig) -> np.ndarray:
    """(C, F, K) candidate views' errors at the first-pass points, (F, K) candidate views per point
    -> (K,) thresholds (px).

    A point fitted to n views leaves 2n - 3 of its 2n residual degrees of freedom, so its errors
    are scaled by sqrt(2n / (2n - 3)) before the spread is read from them.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        inflation = np.sqrt(2 * n_views / np.maximum(2 * n_views - 3, 1))
    error = error * inflation[None]
    per_keypoint = np.moveaxis(error, 2, 0).reshape(error.shape[2], -1)
    threshold = np.full(error.shape[2], config.reprojection_threshold_px)
    has = np.isfinite(per_keypoint).sum(axis=1) >= 10
    if np.any(has):
        sigma = nanmedian(per_keypoint[has], axis=1) / RAYLEIGH_MEDIAN
        threshold[has] = config.spread_factor * sigma
    return np.clip(threshold, config.reprojection_threshold_px, config.max_threshold_px)


def _robust_pass(rig: CameraRig, arrays: camera_kernels.RigArrays, uv: np.ndarray, weight: np.ndarray,
                 candidate: np.ndarray, threshold: np.ndarray, config: TriangulationConfig):
    """One pass of exclusion, re-admission and refinement over (C, N) observations with (N,)
    thresholds -> points (N, 3) (NaN where rejected), used (C, N), error (C, N) px of every candidate
    view at the final point."""
    C = uv.shape[0]
    used = candidate.copy()
    points = _dlt(rig, uv, weight * used)
    active = np.nonzero(used.sum(axis=0) > config.min_cameras)[0]
    for _ in range(C):
        if active.size == 0:
            break
        error = _camera_errors(arrays, points[active], uv[:, active], used[:, active])
        worst = np.argmax(np.where(used[:, active], error, -np.inf), axis=0)
        worst_error = error[worst, np.arange(active.size)]
        drop = worst_error > threshold[active]
        if not np.any(drop):
            break
        changed = active[drop]
        used[worst[drop], changed] = False
        points[changed] = _dlt(rig, uv[:, changed], (weight * used)[:, changed])
        active = changed[used[:, changed].sum(axis=0) > config.min_cameras]
    # Re-admit cameras that agree with the cleaned point, then refine on the final set.
    error = _camera_errors(arrays, points, uv, candidate)
    readmit = candidate & ~used & (error <= threshold)
    if np.any(readmit):
        changed = np.nonzero(readmit.any(axis=0))[0]
        used |= readmit
        points[changed] = _dlt(rig, uv[:, changed], (weight * used)[:, changed])
    for _ in range(config.refine_iterations):
        points = _gauss_newton_step(arrays, points, uv, weight * used)
    error = _camera_errors(arrays, points, uv, candidate)
    # A point whose remaining cameras still disagree (e.g. two inconsistent views) is rejected.
    used &= error <= threshold
    valid = (used.sum(axis=0) >= config.min_cameras) & np.isfinite(points).all(axis=1)
    points[~valid] = np.nan
    used[:, ~valid] = False
    return points, used, error


def _dlt(rig: CameraRig, uv: np.ndarray, weights: np.ndarray) -> np.ndarray:
    return rig.triangulate_dlt(uv, weights)


def _camera_errors(arrays: camera_kernels.RigArrays, points: np.ndarray, uv: np.ndarray, mask: np.ndarray
                   ) -> np.ndarray:
    """(C, N) reprojection error (px) of each camera's keypoint; NaN where not masked or no point."""
    # (NaN already where the point is not finite or is behind the camera)
    error = camera_kernels.view_errors(arrays, points[:, None], uv[:, :, None])[:, :, 0]
    error[~mask] = np.nan
    return error


def _gauss_newton_step(arrays: camera_kernels.RigArrays, points: np.ndarray, uv: np.ndarray,
                       weights: np.ndarray) -> np.ndarray:
    """One weighted Gauss-Newton step on sum_c w_c |project_c(X) - uv_c|^2 for every point (views
    behind their camera left out)."""
    ok = np.isfinite(points).all(axis=1)
    if not np.any(ok):
        return points
    X = points[ok]
    depth = X @ arrays.R_CW[:, 2].T + arrays.p_CW[:, 2]  # (N, C)
    w = np.where(np.isfinite(uv[:, ok]).all(-1) & (depth.T > camera_kernels.MIN_DEPTH_M), weights[:, ok], 0.0)
    _, JtJ, Jtr = camera_kernels.normal_terms(arrays, X[:, None], np.nan_to_num(uv[:, ok])[:, :, None], w[:, :, None])
    enough = (w > 0).sum(axis=0) >= 2
    step = np.zeros_like(X)
    if np.any(enough):
        step[enough] = np.linalg.solve(JtJ[enough, 0] + 1e-9 * np.eye(3), Jtr[enough, 0][..., None])[..., 0]
    out = points.copy()
    out[ok] = X - step
    return out
