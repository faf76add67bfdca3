"""Cameras refined against a fitted body: each camera's pose (6 DoF) and optionally its focal
length, and per recording each camera's time offset (the camera block of the alternating fit of
:func:`drakehand.end_to_end.fit_end_to_end` with ``refine_cameras`` or ``sync = "auto"``).

Parameters of camera j, as deviations from the given calibration (:func:`perturbed_rig`): a rotation
vector omega (rad, in the camera frame: R_CW' = exp([omega]x) R_CW), its centre's displacement dc
(m, world) and its focal lengths' relative change phi (fx' = fx (1 + phi), fy likewise); per
recording r, its time offset d_rj (frames: the camera's frame f shows the scene at recording frame
f + d). Distortion and principal point stay as given.

Objective, a negative log posterior in squared standard deviations: per used observation
w rho(|project_j'(p(f + d)) - y|^2) / sigma^2 (p the body's keypoint positions, cubic Hermite in
time between its frames; sigma^2 the pixel noise variance per image coordinate, from the median
error with the given calibration; rho the fit's robust loss) plus the priors |omega| / rotation_sd,
|dc| / translation_sd, phi / focal_sd and (d - d0) / time_offset_sd, each squared.

Gauge: the rig and the body can move together unseen (the world's rotation, position and size,
and the clock). Against a body fitted to a rig with one camera off, the cameras come out turned with
that body (by about the wrong camera's share of the rig), so each solution is moved back where the
calibration puts the world: the rigid motion that best returns the cameras that agree with the
calibration to their given poses (the rig's mean pose, held robustly: a camera the solution moves
beyond its prior does not count), and per recording the clock of the cameras on the majority's
whole-frame offset. The body, refitted, follows.

The step is Gauss-Newton on the (7 C + R C) unknowns, with step halving (a dense system of at most
a few hundred unknowns; SciPy's least-squares solvers would apply the robust loss to the prior rows
too).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from drakehand.camera import Camera, CameraRig
from drakehand.end_to_end.losses import RobustLoss

N_CAMERA_PARAMETERS = 7  # rotation vector (3), centre (3), focal change (1)


@dataclass(frozen=True)
class CameraPriors:
    """How far the given calibration may be off (standard deviations of the refinement's priors).

    Attributes:
        rotation_sd_deg: of each camera's rotation (deg).   translation_sd_m: of its centre (m).
        focal_sd: of its focal lengths' relative change.
        time_offset_sd_frames: of a time offset about its whole-frame estimate (frames).
    """

    rotation_sd_deg: float = 1.0
    translation_sd_m: float = 0.01
    focal_sd: float = 0.01
    time_offset_sd_frames: float = 1.0

    def __post_init__(self):
        for name in ("rotation_sd_deg", "translation_sd_m", "focal_sd", "time_offset_sd_frames"):
            if not getattr(self, name) > 0:
                raise ValueError(f"camera_priors.{name}: expected > 0, got {getattr(self, name)}")

    @property
    def sd(self) -> np.ndarray:
        """(7,) a camera's parameters' standard deviations (rad, m, 1)."""
        return np.r_[np.full(3, np.radians(self.rotation_sd_deg)), np.full(3, self.translation_sd_m), self.focal_sd]


@dataclass(frozen=True)
class BodyTrack:
    """One recording's observations against a fitted body.

    Attributes:
        points_W: (F, K, 3) the body's keypoint positions per recording frame (m).
        uv: (C, F, K, 2) the cameras' keypoints per camera frame (any value where unused).
        weight: (C, F, K) confidence where used, else 0.
    """

    points_W: np.ndarray
    uv: np.ndarray
    weight: np.ndarray


@dataclass(frozen=True)
class CameraSolution:
    """The refinement's solution.

    Attributes:
        deviations: (C, 7) each camera's rotation vector (rad), centre displacement (m) and focal
            change from the given calibration.
        time_offsets: (R, C) frames, per recording.
        covariance: (7 C + R C,)^2 the unknowns' covariance given the body (deviations camera by
            camera, then the offsets recording by recording; 0 for what was held).
        rig: the refined cameras.
        moves: (C,) each camera's largest change in prior standard deviations (its rotation angle,
            centre distance or focal change over their sds).
        iterations: Gauss-Newton iterations.
    """

    deviations: np.ndarray
    time_offsets: np.ndarray
    covariance: np.ndarray
    rig: CameraRig
    moves: np.ndarray
    iterations: int

    @property
    def x(self) -> np.ndarray:
        return np.r_[self.deviations.ravel(), self.time_offsets.ravel()]

    @property
    def sd(self) -> np.ndarray:
        """(7 C + R C,) the unknowns' standard deviations given the body (0 for what was held)."""
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))

    @property
    def deviation_sd(self) -> np.ndarray:
        """(C, 7) the deviations' standard deviations given the body."""
        return self.sd[:self.deviations.size].reshape(self.deviations.shape)

    @property
    def time_offset_sd(self) -> np.ndarray:
        """(R, C) the time offsets' standard deviations given the body (frames)."""
        return self.sd[self.deviations.size:].reshape(self.time_offsets.shape)


def perturbed_rig(rig: CameraRig, deviations: np.ndarray) -> CameraRig:
    """``rig`` with each camera moved by its (7,) deviation (rotation vector in the camera frame,
    rad; centre displacement in world, m; relative focal change)."""
    deviations = np.asarray(deviations, float).reshape(len(rig), N_CAMERA_PARAMETERS)
    cameras = []
    for camera, (omega, dc, phi) in zip(rig, ((d[:3], d[3:6], d[6]) for d in deviations)):
        R = Rotation.from_rotvec(omega).as_matrix() @ camera.R_CW
        K = camera.K.copy()
        K[0, 0] *= 1.0 + phi
        K[1, 1] *= 1.0 + phi
        cameras.append(Camera(camera.name, K, camera.distortion, R, -R @ (camera.center_W + dc), camera.image_size))
    return CameraRig(tuple(cameras))


def hermite(points: np.ndarray, times: np.ndarray, keys: np.ndarray | None = None,
            tangents: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Positions and their derivatives per frame at ``times`` (n,) in frames, cubic Hermite through
    ``points`` (F, K, 3), one per frame, with ``tangents`` (F, K, 3) there (default their central
    differences, ``np.gradient``: Catmull-Rom): (n, K, 3) each, or (n, 3) of keypoints ``keys`` (n,)
    only; NaN outside [0, F - 1]."""
    points = np.asarray(points, float)
    times = np.asarray(times, float)
    F = len(points)
    if tangents is None:
        tangents = np.gradient(points, axis=0) if F > 1 else np.zeros_like(points)
    inside = (times >= 0) & (times <= F - 1)
    t = np.clip(np.where(inside, times, 0.0), 0, max(F - 1, 0))
    i = np.minimum(np.floor(t).astype(int), max(F - 2, 0))
    j = np.minimum(i + 1, F - 1)
    if keys is None:
        p0, p1, m0, m1 = points[i], points[j], tangents[i], tangents[j]
    else:
        p0, p1, m0, m1 = points[i, keys], points[j, keys], tangents[i, keys], tangents[j, keys]
    s = (t - i).reshape((-1,) + (1,) * (p0.ndim - 1))
    s2, s3 = s * s, s * s * s
    value = (2 * s3 - 3 * s2 + 1) * p0 + (s3 - 2 * s2 + s) * m0 + (-2 * s3 + 3 * s2) * p1 + (s3 - s2) * m1
    slope = (6 * s2 - 6 * s) * p0 + (3 * s2 - 4 * s + 1) * m0 + (-6 * s2 + 6 * s) * p1 + (3 * s2 - 2 * s) * m1
    value[~inside], slope[~inside] = np.nan, np.nan
    return value, slope


class CameraRefinement:
    """The camera block of the fit: the cameras (and time offsets) that best explain the keypoints
    given the body (module docstring).

    Args:
        rig: the given calibration.   tracks: per recording, its observations against the body.
        loss: the fit's robust loss.   priors: the calibration's claimed accuracy.
        refine_poses, refine_focal, refine_time: what is fitted (the rest held at its start).
        time_offsets: (R, C) the offsets the tracks' uv already include (whole frames from the
            coarse search); the refined ones are about them.
        max_frames: of each recording, at most this many evenly spaced frames are read (seven
            unknowns per camera: on 450 frames of 8 cameras, every third frame moved the refined
            rotations by under 0.01 deg).
    """

    def __init__(self, rig: CameraRig, tracks: list[BodyTrack], loss: RobustLoss, priors: CameraPriors, *,
                 refine_poses: bool = True, refine_focal: bool = True, refine_time: bool = False,
                 time_offsets: np.ndarray | None = None, max_frames: int = 100):
        self.rig, self.tracks, self.loss, self.priors = rig, tracks, loss, priors
        C, R = len(rig), len(tracks)
        self.n_cameras, self.n_recordings = C, R
        self.start_offsets = np.zeros((R, C)) if time_offsets is None else np.asarray(time_offsets, float)
        free = np.zeros((C, N_CAMERA_PARAMETERS), bool)
        free[:, :6] = refine_poses
        free[:, 6] = refine_focal
        self.free = np.r_[free.ravel(), np.full(R * C, refine_time)]
        self.prior_sd = np.r_[np.tile(priors.sd, C), np.full(R * C, priors.time_offset_sd_frames)]
        self._tangents = [np.gradient(t.points_W, axis=0) if len(t.points_W) > 1 else np.zeros_like(t.points_W)
                          for t in tracks]
        self._observations = []  # per recording, per camera: (frames, keypoints, weights, uv) of the used ones
        for track in tracks:
            rows = []
            F = track.weight.shape[1]
            step = max(1, int(np.ceil(F / max_frames)))  # (evenly spaced frames: 7 unknowns per camera)
            for j in range(C):
                frames, keys = np.nonzero(track.weight[j] > 0)
                keep = frames % step == 0
                frames, keys = frames[keep], keys[keep]
                rows.append((frames, keys, track.weight[j][frames, keys], track.uv[j, frames, keys]))
            self._observations.append(rows)
        self.sigma2 = self._noise_variance()

    def _noise_variance(self) -> float:
        """sigma^2 (px^2 per image coordinate) from the given calibration's errors: their median
        |e|^2 over 2 ln 2 (the median of a chi-square of 2 degrees of freedom), so a camera that is
        off does not make the others' keypoints look noisy (at least (0.1 px)^2)."""
        squared = []
        for track, rows in zip(self.tracks, self._observations):
            for camera, (frames, keys, _, y) in zip(self.rig, rows):
                p = track.points_W[frames, keys]
                ok = np.isfinite(p).all(axis=1)
                ok[ok] = camera.in_front(p[ok])
                if ok.any():
                    squared.append(np.sum((camera.project(p[ok]) - y[ok]) ** 2, axis=1))
        if not squared:
            return 1.0
        return max(float(np.median(np.concatenate(squared))) / (2.0 * np.log(2.0)), 0.01)

    # ------------------------------------------------------------------------------------------
    def _split(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        C = self.n_cameras
        return x[:C * N_CAMERA_PARAMETERS].reshape(C, N_CAMERA_PARAMETERS), x[C * N_CAMERA_PARAMETERS:].reshape(
            self.n_recordings, C)

    def _normal_equations(self, x: np.ndarray, with_terms: bool = True):
        """The data term's cost (in squared standard deviations), gradient and Gauss-Newton Hessian
        (of half the data term) at x, and the number of observations used: per camera, its
        observations of every recording in one batch."""
        C, P, R = self.n_cameras, N_CAMERA_PARAMETERS, self.n_recordings
        deviations, offsets = self._split(x)
        rig = perturbed_rig(self.rig, deviations)
        n = x.size
        H, g = np.zeros((n, n)), np.zeros(n)
        cost, count = 0.0, 0
        shifts = offsets - self.start_offsets
        for j, camera in enumerate(rig):
            points, slopes, weights, observed, recordings = [], [], [], [], []
            for r, track in enumerate(self.tracks):
                frames, keys, wk, y = self._observations[r][j]
                if frames.size == 0:
                    continue
                timed = with_terms and self.free[C * P + r * C + j]
                if shifts[r, j] == 0.0 and not timed:
                    p, v = track.points_W[frames, keys], np.zeros((len(frames), 3))
                else:
                    p, v = hermite(track.points_W, frames + shifts[r, j], keys, self._tangents[r])
                points.append(p)
                slopes.append(v)
                weights.append(wk)
                observed.append(y)
                recordings.append(np.full(len(frames), r))
            if not points:
                continue
            p, v, wk, y, rec = (np.concatenate(a) for a in (points, slopes, weights, observed, recordings))
            ok = np.isfinite(p).all(axis=1)
            ok[ok] = camera.in_front(p[ok])
            if not ok.all():
                p, v, wk, y, rec = p[ok], v[ok], wk[ok], y[ok], rec[ok]
            if not len(p):
                continue
            uv, J_W = camera.project_with_jacobian(p)
            e = uv - y
            rho, drho = self.loss.rho(np.sum(e * e, axis=1))
            cost += float(wk @ rho)
            count += len(p)
            if not with_terms:
                continue
            J = np.empty((len(p), 2, P))
            J_C = (J_W.reshape(-1, 3) @ camera.R_CW.T).reshape(-1, 2, 3)
            J[:, :, :3] = np.cross(camera.points_in_camera(p)[:, None, :], J_C)  # J_C (-[p_C]x), row by row
            J[:, :, 3:6] = -J_W
            J[:, :, 6] = (uv - camera.K[[0, 1], [2, 2]]) / (camera.K[0, 0] / self.rig[j].K[0, 0])
            J_t = np.einsum("nab,nb->na", J_W, v)  # d uv / d time offset
            a = (wk * drho / self.sigma2)[:, None]
            pose = slice(j * P, (j + 1) * P)
            aJ = J * a[..., None]
            H[pose, pose] += aJ.reshape(-1, P).T @ J.reshape(-1, P)
            g[pose] += aJ.reshape(-1, P).T @ e.ravel()
            times = C * P + np.arange(R) * C + j
            cross = np.einsum("nai,na->ni", aJ, J_t)
            for i in range(P):
                H[pose.start + i, times] += np.bincount(rec, cross[:, i], minlength=R)
            H[times, pose] = H[pose, times].T
            H[times, times] += np.bincount(rec, np.sum(a * J_t * J_t, axis=1), minlength=R)
            g[times] += np.bincount(rec, np.sum(a * J_t * e, axis=1), minlength=R)
        return cost / self.sigma2, g, H, count

    def objective(self, x: np.ndarray) -> float:
        cost = self._normal_equations(x, with_terms=False)[0]
        prior = self._prior_residuals(x)
        return cost + float(prior @ prior)

    def _prior_residuals(self, x: np.ndarray) -> np.ndarray:
        start = np.r_[np.zeros(self.n_cameras * N_CAMERA_PARAMETERS), self.start_offsets.ravel()]
        return np.where(self.free, (x - start) / self.prior_sd, 0.0)

    def _solve(self, x: np.ndarray, max_iterations: int) -> tuple[np.ndarray, int]:
        """Gauss-Newton from x, with step halving; (the solution, iterations)."""
        free = np.flatnonzero(self.free)
        if not len(free):
            return x, 0
        value = self.objective(x)
        iterations = 0
        while iterations < max_iterations:
            iterations += 1
            _, g, H, _ = self._normal_equations(x)
            g = g + self._prior_residuals(x) / self.prior_sd
            H = H + np.diag(1.0 / self.prior_sd ** 2)
            Hf, gf = H[np.ix_(free, free)], g[free]
            step = -np.linalg.solve(Hf, gf)
            predicted = -float(gf @ step + 0.5 * step @ Hf @ step)  # (of half the objective)
            if np.abs(step / self.prior_sd[free]).max() < 1e-3 or 2 * predicted <= 1e-6 * max(value, 1.0):
                break  # (converged: the step is a thousandth of a standard deviation, or gains nothing)
            for _ in range(6):  # step halving where the Gauss-Newton model overshoots
                trial = x.copy()
                trial[free] += step
                trial_value = self.objective(trial)
                if trial_value <= value:
                    break
                step *= 0.5
            else:
                break
            x, value = trial, trial_value
        return x, iterations

    def solve(self, max_iterations: int = 10, start: CameraSolution | None = None) -> CameraSolution:
        """The cameras (and offsets) that best explain the keypoints given the body, from the given
        calibration or ``start``'s solution."""
        C, P = self.n_cameras, N_CAMERA_PARAMETERS
        x = np.r_[np.zeros(C * P), self.start_offsets.ravel()] if start is None else start.x.copy()
        x, iterations = self._solve(x, max_iterations)
        x = self._in_given_gauge(x)
        deviations, offsets = self._split(x)
        return CameraSolution(deviations, offsets, self._covariance(x), perturbed_rig(self.rig, deviations),
                              self._moves(x), iterations)

    def _in_given_gauge(self, x: np.ndarray) -> np.ndarray:
        """x with the world moved back where the calibration has it (module docstring): the rigid
        motion that best returns the agreeing cameras to their given poses (the chordal mean of
        their rotations' changes, then the mean of their centres'), applied to every camera; the
        agreeing ones those it leaves within their priors (all, at first; at least three). Per
        recording, the time offsets less the median change of the cameras on the majority's clock."""
        C, P = self.n_cameras, N_CAMERA_PARAMETERS
        deviations, offsets = self._split(x.copy())
        if self.free[:C * P].reshape(C, P)[:, 0].any():
            rig = perturbed_rig(self.rig, deviations)
            given_R = np.stack([c.R_CW for c in self.rig])
            refined_R = np.stack([c.R_CW for c in rig])
            given_c, refined_c = self.rig.centers_W, rig.centers_W
            agree = np.ones(C, bool)
            for _ in range(3):
                U, _, Vt = np.linalg.svd(np.einsum("cji,cjk->ik", given_R[agree], refined_R[agree]))
                R_g = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt  # (the world's turn)
                t_g = np.mean(given_c[agree] - refined_c[agree] @ R_g.T, axis=0)
                R = refined_R @ R_g.T
                deviations[:, :3] = Rotation.from_matrix(R @ np.transpose(given_R, (0, 2, 1))).as_rotvec()
                deviations[:, 3:6] = refined_c @ R_g.T + t_g - given_c
                moves = self._moves(np.r_[deviations.ravel(), offsets.ravel()])
                within = moves <= 1.0
                if within.sum() < 3 or np.array_equal(within, agree):
                    break
                agree = within
        if self.free[C * P:].any():
            synchronised = self._synchronised(self.start_offsets)
            change = offsets - self.start_offsets
            offsets = offsets - np.array([[np.median(c[s])] for c, s in zip(change, synchronised)])
        return np.r_[deviations.ravel(), offsets.ravel()]

    @staticmethod
    def _synchronised(offsets: np.ndarray) -> np.ndarray:
        """(R, C) True for the cameras at their recording's median whole-frame offset (the majority's
        clock)."""
        return np.abs(offsets - np.median(offsets, axis=1, keepdims=True)) < 0.5

    def _moves(self, x: np.ndarray) -> np.ndarray:
        """(C,) each camera's largest change in prior standard deviations (rotation angle, centre
        distance, focal change)."""
        deviations = self._split(x)[0]
        sd = self.priors.sd
        return np.max([np.linalg.norm(deviations[:, :3], axis=1) / sd[0],
                       np.linalg.norm(deviations[:, 3:6], axis=1) / sd[3], np.abs(deviations[:, 6]) / sd[6]], axis=0)

    def _covariance(self, x: np.ndarray) -> np.ndarray:
        """(n, n) the unknowns' covariance given the body: the inverse Gauss-Newton Hessian of half
        the objective (0 for those held)."""
        free = np.flatnonzero(self.free)
        covariance = np.zeros((self.free.size, self.free.size))
        if len(free):
            _, _, H, _ = self._normal_equations(x)
            H = (H + np.diag(1.0 / self.prior_sd ** 2))[np.ix_(free, free)]
            covariance[np.ix_(free, free)] = np.linalg.inv(H)
        return covariance
