"""Uncertainty of the two-stage reconstruction, stage by stage, linearised.

Triangulation: a point X seen by the cameras c it rests on, with pixel noise of variance sigma^2
per image coordinate (confidences w_c as precision multipliers), has the covariance
    Sigma_X = sigma^2 (sum_c w_c J_c^T J_c)^-1,   J_c = d uv_c / d X (2, 3),
sigma^2 estimated per keypoint from its used views' reprojection errors, sum w |e|^2 / (2 n - 3 p)
over the recording (n views, p points), so a keypoint the detector places loosely (a fingertip
against a knuckle) gets its own spread.

Inverse kinematics: q minimises sum_m v_m |p_m(q) - t_m|^2 (IK weights v_m, not inverse
covariances), so linearised at the solution, with A_m = d p_m / d q (3, n_q),
    cov(q) = N^-1 (sum_m v_m^2 A_m^T (Sigma_t_m + R_m Sigma_m R_m^T) A_m) N^-1,   N = sum_m v_m A_m^T A_m
(a sandwich), where Sigma_m is the spread of where a model marker sits relative to its keypoint,
in its body frame R_m (the spread the end-to-end fit's offset prior declares,
``drakehand.model.keypoint_placement``; the two-stage fit does not estimate the offsets per
marker) and Sigma_t the target's triangulation covariance. With the IK's continuity pass (each
rotation pulled with weight lambda towards the median r of the first pass over W frames) the bread is
N + Lambda and the meat gains Lambda Sigma_r Lambda, the median's own covariance taken as pi / (2 W)
times the unpulled one (the median of W normal samples), for the targets' noise only: the marker
placement is the same in every frame, so the median carries its error as the frame does, and that
part keeps the unpulled sandwich.

Left out, each an approximation named: the filter's smoothing (the covariance is the unfiltered
points'; the median filter and low-pass only reduce the noise), gap-filled targets (they take the
keypoint's median covariance over the recording), the scales' uncertainty and the correlation of
the targets between frames, and the continuity pass's DIP-PIP prior (a pull towards a coupling
the finger need not follow: its rows in the bread narrow the fingers' intervals to cover 0.83 of
the true ring and little angles, 0.93 without, on the calibration test's recordings). Coordinates
held by the fit have standard deviation 0; those at a joint limit NaN (the linearisation does not
hold there).
"""

from __future__ import annotations

import warnings

import numpy as np

from drakehand.camera import CameraRig
from drakehand.keypoints import Keypoints2D
from drakehand.model import ArmHandModel
from drakehand.two_stage.triangulation import Triangulation


def triangulation_covariance(rig: CameraRig, keypoints: Keypoints2D, triangulation: Triangulation, *,
                             weight_by_confidence: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Per point (F, K, 3, 3) covariance (m^2; NaN where not triangulated) and per keypoint
    (K,) the pixel noise variance sigma^2 (px^2 per image coordinate, per unit weight)."""
    points = triangulation.points  # (F, K, 3)
    used = triangulation.cameras_used  # (C, F, K)
    weight = keypoints.confidence if weight_by_confidence else np.ones_like(keypoints.confidence)
    weight = np.where(used, weight, 0.0)
    valid = np.isfinite(points).all(axis=-1)
    safe = np.where(valid[..., None], points, 0.0)
    _, J = rig.project_with_jacobian(safe)  # (C, F, K, 2, 3)
    information = np.einsum("cfkai,cfkaj->fkij", J, weight[..., None, None] * J)
    error = np.where(used, triangulation.camera_error_px, 0.0)
    squares = (weight * error**2).sum(axis=(0, 1))
    n_views = used.sum(axis=(0, 1))
    n_points = valid.sum(axis=0)
    dof = 2 * n_views - 3 * n_points
    sigma2 = np.where(dof > 0, squares / np.maximum(dof, 1), np.nan)
    covariance = np.full(points.shape + (3,), np.nan)
    ok = valid & (used.sum(axis=0) >= 2) & np.isfinite(np.broadcast_to(sigma2, valid.shape))
    inverse = np.linalg.pinv(information[ok], rcond=RCOND, hermitian=True)
    rank_ok = _determined(inverse, information[ok]).all(axis=1)  # rays too close to parallel: no estimate
    covariance[ok] = np.where(rank_ok[:, None, None], inverse, np.nan) * np.broadcast_to(
        sigma2, valid.shape)[ok][:, None, None]
    return covariance, sigma2


RCOND = 1e-10  # singular values below RCOND x the largest count as zero


def _determined(inverse: np.ndarray, S: np.ndarray) -> np.ndarray:
    """(B, n) True for the variables outside the null space of S (B, n, n): the diagonal of the
    projection pinv(S) S onto its range."""
    return np.einsum("bii->bi", inverse @ S) > 0.99


def ik_coordinate_covariance(model: ArmHandModel, q: np.ndarray, targets: np.ndarray, target_covariance: np.ndarray,
                             marker_names, scales: np.ndarray, offsets: np.ndarray, marker_weights: np.ndarray,
                             held: np.ndarray, *, marker_spread: np.ndarray, pull: np.ndarray | None = None,
                             pull_window: int = 1) -> np.ndarray:
    """Per frame (F, n_coordinates, n_coordinates) covariance of the IK solution q (F, n_q) from
    targets (F, K, 3) with covariances (F, K, 3, 3) (NaN: gap-filled, the keypoint's median is
    used); ``held`` (n_q,) coordinates fixed by the fit; NaN in frames that were not solved and
    for coordinates at a joint limit; ``marker_spread`` (K, 3, 3) the covariance of where each model
    marker sits relative to its keypoint, m^2 in the marker's body frame
    (``drakehand.model.keypoint_placement``); ``pull`` (n_q,) the continuity pass's weights (m^2 per
    rad^2; None: no pass) towards the median over ``pull_window`` frames."""
    F, n_q = q.shape
    solved = np.isfinite(q).all(axis=1)
    out = np.full((F, n_q, n_q), np.nan)
    if not solved.any():
        return out
    observed = np.isfinite(targets).all(axis=-1) & solved[:, None]  # (F, K)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a keypoint never triangulated: all NaN
        median = np.nanmedian(target_covariance, axis=0)  # (K, 3, 3)
    median = np.where(np.isfinite(median), median, 0.0)
    covariance = np.where(np.isfinite(target_covariance), target_covariance, median[None])
    kin = model.marker_kinematics(q[solved], scales, offsets, markers=list(marker_names))
    R = kin.d_offsets  # (B, K, 3, 3) R_WB of each marker's body
    noise = covariance[solved]  # (the targets' own noise, independent from frame to frame)
    placement = R @ marker_spread[None] @ np.swapaxes(R, -1, -2)  # (the same in every frame)
    A = kin.d_coordinates  # (B, K, 3, n_q)
    v = np.where(observed[solved], marker_weights[None, :], 0.0)  # (B, K)
    at_limit = (q[solved] <= model.lower_limits + 1e-9) | (q[solved] >= model.upper_limits - 1e-9)
    free = ~np.broadcast_to(np.asarray(held, bool), at_limit.shape)
    A = A * free[:, None, None, :]
    B, K = v.shape
    A_t = A.reshape(B, 3 * K, n_q).transpose(0, 2, 1)  # (the sums over keypoints as batched BLAS products)
    N = A_t @ (v[:, :, None, None] * A).reshape(B, 3 * K, n_q)
    meat_noise = A_t @ ((v**2)[:, :, None, None] * (noise @ A)).reshape(B, 3 * K, n_q)
    meat_placement = A_t @ ((v**2)[:, :, None, None] * (placement @ A)).reshape(B, 3 * K, n_q)
    N = N + np.eye(n_q) * ~free[:, :, None]  # held coordinates: identity rows, zero variance below
    N_inv = np.linalg.pinv(N, rcond=RCOND, hermitian=True)
    from_noise = N_inv @ meat_noise @ N_inv
    if pull is not None and np.any(pull > 0):  # the pull averages the noise over the frames around,
        # not the placement, which the median carries as the frame does: that part stays unpulled
        Lambda = np.asarray(pull, float)[None, :] * free  # (B, n_q)
        reference = np.pi / (2.0 * pull_window) * from_noise
        pulled_inverse = np.linalg.pinv(N + Lambda[:, :, None] * np.eye(n_q), rcond=RCOND, hermitian=True)
        meat_noise = meat_noise + Lambda[:, :, None] * reference * Lambda[:, None, :]
        from_noise = pulled_inverse @ meat_noise @ pulled_inverse
    cov = N_inv @ meat_placement @ N_inv + from_noise
    cov = cov * (free[:, :, None] & free[:, None, :])
    # coordinates no observed marker in the frame moves (or only together with others: the
    # pseudo-inverse leaves their direction out), and those at a limit: no estimate
    unseen = free & (~_determined(N_inv, N) | at_limit)
    cov = np.where(unseen[:, :, None] | unseen[:, None, :], np.nan, cov)
    out[solved] = cov
    return out
