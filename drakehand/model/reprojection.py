"""Reprojection of a model's markers into the cameras, and its error against 2D keypoints.

Both methods report the reprojection error of the same keypoints (confidence >=
``REPORTED_MIN_CONFIDENCE``, see :func:`drakehand.health.recording_fit`), so their diagnostics are
comparable by construction.
"""

from __future__ import annotations

import numpy as np

from drakehand.camera import CameraRig
from drakehand.keypoints import Keypoints2D
from drakehand.model.arm_hand import ArmHandModel

# Keypoints counted in the reported error: the reference study's likelihood threshold.
REPORTED_MIN_CONFIDENCE = 0.25


def project_markers(model: ArmHandModel, rig: CameraRig, q: np.ndarray, scales: np.ndarray,
                    offsets: np.ndarray, marker_names) -> np.ndarray:
    """(C, F, M, 2) pixels of the named markers at coordinates q (F, n_coordinates); NaN for
    frames whose q is NaN and for markers behind a camera."""
    return project_positions(rig, marker_positions(model, q, scales, offsets, marker_names))


def marker_positions(model: ArmHandModel, q: np.ndarray, scales: np.ndarray, offsets: np.ndarray,
                     marker_names) -> np.ndarray:
    """(F, M, 3) world positions (m) of the named markers at coordinates q (F, n_coordinates); NaN
    in frames whose q is NaN."""
    q = np.asarray(q, float)
    valid = np.isfinite(q).all(axis=1)
    positions = np.full((q.shape[0], len(marker_names), 3), np.nan)
    if np.any(valid):
        positions[valid] = model.marker_kinematics(q[valid], scales, offsets, markers=marker_names,
                                                   with_jacobians=False).positions
    return positions


def project_positions(rig: CameraRig, positions: np.ndarray) -> np.ndarray:
    """(F, M, 3) world positions (NaN: none) -> (C, F, M, 2) pixels, NaN where none or behind a camera."""
    valid = np.isfinite(positions).all(axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):  # a point at a camera's centre: set NaN below
        uv = rig.project(np.nan_to_num(positions))
    uv[~rig.in_front(np.nan_to_num(positions)) | ~valid[None]] = np.nan
    return uv


def reprojection_errors(model: ArmHandModel, rig: CameraRig, q: np.ndarray, scales: np.ndarray,
                        offsets: np.ndarray, keypoints: Keypoints2D, *, min_confidence: float = 0.0
                        ) -> np.ndarray:
    """(C, F, K) pixel distance between each observed keypoint (confidence >= min_confidence) and
    its reprojected model marker; NaN where not observed or not reconstructed.

    Raises:
        ValueError: if the keypoints are not named after model markers or not on the rig's cameras.
    """
    if keypoints.camera_names != rig.names:
        raise ValueError(f"keypoints cameras {list(keypoints.camera_names)} differ from the rig's "
                         f"{list(rig.names)}")
    unknown = [k for k in keypoints.keypoint_names if k not in model.marker_names]
    if unknown:
        raise ValueError(f"keypoints {unknown} are not model markers (map them with "
                         "Keypoints2D.to_markers first)")
    uv = project_markers(model, rig, q, scales, offsets, keypoints.keypoint_names)
    error = np.linalg.norm(uv - keypoints.uv, axis=-1)
    error[~keypoints.observed(min_confidence)] = np.nan
    return error


def mean_over_keypoints(errors: np.ndarray) -> np.ndarray:
    """(C, F, K) -> (F,) mean over cameras and keypoints, NaN where nothing was observed."""
    count = np.isfinite(errors).sum(axis=(0, 2))
    total = np.nansum(errors, axis=(0, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / count, np.nan)


def limit_push(model: ArmHandModel, rig: CameraRig, q: np.ndarray, scales: np.ndarray, offsets: np.ndarray,
               keypoints: Keypoints2D, frames: np.ndarray, *, free: np.ndarray, min_confidence: float = 0.0,
               prior_sd_rad: float = 0.35, prior_sd_m: float = 0.1, chunk: int = 256
               ) -> tuple[np.ndarray, np.ndarray]:
    """Where the keypoints alone would move each free coordinate from ``q`` (F, n_coordinates): per
    frame of ``frames`` one Gauss-Newton step of the reprojection error (all ``free`` coordinates
    together, no joint limits), and that step's standard deviation under the keypoints' noise.

    The noise: the recording's own, sigma^2 = median |e|^2 / (2 ln 2) over its observations (a 2D
    Gaussian's), at least 0.5 px; each observation weighted by its confidence and Huber's weight at
    3 sigma (an outlier pulls as an inlier 3 sigma away). A prior of ``prior_sd_rad`` /
    ``prior_sd_m`` per coordinate keeps the directions the keypoints leave open still.

    Returns:
        (step, sd), each (F, n_coordinates) in the coordinates' units (rad, m); NaN outside
        ``frames`` and for coordinates not free.
    """
    F, n = q.shape
    step, sd = np.full((F, n), np.nan), np.full((F, n), np.nan)
    frames, free = np.asarray(frames, int), np.flatnonzero(free)
    names = list(keypoints.keypoint_names)
    observed = keypoints.observed(min_confidence)
    errors = reprojection_errors(model, rig, q, scales, offsets, keypoints, min_confidence=min_confidence)
    values = errors[np.isfinite(errors)]
    if not len(frames) or not len(free) or not values.size:
        return step, sd
    sigma = max(float(np.sqrt(np.median(values**2) / (2 * np.log(2)))), 0.5)
    prior = np.where(model.is_translation[free], prior_sd_m, prior_sd_rad) ** -2.0
    for start in range(0, len(frames), chunk):
        f = frames[start:start + chunk]
        kin = model.marker_kinematics(q[f], scales, offsets, markers=names)
        uv, J_pi = rig.project_with_jacobian(kin.positions)  # (C, B, K, 2), (C, B, K, 2, 3)
        e = uv - np.nan_to_num(keypoints.uv[:, f])
        norm = np.linalg.norm(e, axis=-1)
        use = observed[:, f] & rig.in_front(kin.positions) & np.isfinite(norm)
        w = np.where(use, keypoints.confidence[:, f] * np.minimum(1.0, 3 * sigma / np.maximum(norm, 1e-12)), 0.0)
        J = np.einsum("cbkij,bkjn->cbkin", J_pi, kin.d_coordinates[..., free])  # (C, B, K, 2, n_free)
        e = np.where(use[..., None], e, 0.0)
        H = np.einsum("cbk,cbkin,cbkim->bnm", w, J, J) / sigma**2 + np.diag(prior)
        g = np.einsum("cbk,cbkin,cbki->bn", w, J, e) / sigma**2
        H_inv = np.linalg.inv(H)
        step[np.ix_(f, free)] = -np.einsum("bnm,bm->bn", H_inv, g)
        sd[np.ix_(f, free)] = np.sqrt(np.einsum("bnn->bn", H_inv))
    return step, sd
