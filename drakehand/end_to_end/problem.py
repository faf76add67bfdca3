"""The end-to-end problem: one definition, lowered to Ceres and to a Drake MathematicalProgram.

Parameter blocks: per recording, one coordinate vector q_f (n_coordinates,) per frame; per
participant (shared by all recordings) the scales (n_scale_groups,) and n_markers x 3 marker offsets
(m, in body frames).

Objective (the sum of squares of every residual below):

- reprojection, one robust term per observed keypoint (camera c, frame f, keypoint k) with
  confidence w >= ``min_confidence``: (w / N) * rho(|project_c(p_k(q_f, s, d)) - y_cfk|^2), where
  N is the number of such observations in the session (so the term is the confidence-weighted
  mean, in px^2, as in the reference study) and rho the robust loss;
- smoothness: (lambda_smooth / F_total) * |D2 q_f|^2 with D2 q_f = q_{f-1} - 2 q_f + q_{f+1} and
  translations (``model.is_translation``) divided by ``TRANSLATION_SCALE_M`` (0.3 m counts like
  1 rad);
- offset prior: lambda_offset * sum |d_m|^2 (d in m, lambda in px^2 per m^2; paper: 1e3);
- scale prior: lambda_scale * sum (s_g - 1)^2 (px^2; weak; keeps unobservable scales at 1);
- ratio priors: lambda_ratio * ((s_a - s_b) / sd)^2 for each anthropometric ratio "a/b" with
  standard deviation sd (``ParticipantPriors.ratio_sd``, ``drakehand.model.anthropometry``: one
  person's segments scale together);

with joint limits as hard bounds on q and box bounds on scales and offsets.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Sequence, get_args

import numpy as np
from scipy.linalg import block_diag

from drakehand import camera_kernels
from drakehand.base.options import check_choices
from drakehand.camera import CameraRig
from drakehand.end_to_end.camera_refinement import CameraPriors
from drakehand.end_to_end.losses import RobustLoss
from drakehand.keypoints import Keypoints2D
from drakehand.model import ArmHandModel
from drakehand.model.anthropometry import ratio_prior_rows
from drakehand.model.keypoint_placement import prior_weight_roots
from drakehand.model.priors import PARTICIPANT_PRIORS, ParticipantPriors

TRANSLATION_SCALE_M = 0.3
Solver = Literal["lm", "ceres", "snopt", "ipopt", "al"]
SOLVERS = get_args(Solver)
Trajectory = Literal["per_frame", "bspline"]
Initialization = Literal["two_stage", "given"]
Sync = Literal["none", "auto"]
SYNCS = get_args(Sync)


@dataclass(frozen=True)
class EndToEndConfig:
    """Options of the end-to-end fit.

    Defaults were chosen by joint-angle accuracy against ground truth on synthetic sessions with
    realistic noise, outliers, occlusion and 3 mm marker offsets: in this objective's units the
    reference study's lambda = 1e3 over-constrains the offsets (mean joint error 4.5 deg against
    2.2 deg at 100; 30 gives 1.9 deg but worse scales and shoulder rotation); a smoothness weight of
    100 removes frame-to-frame jitter without lagging the motion and keeps LM well conditioned.
    Per-frame trajectories are the default: on two realistic 240-frame recordings from the same
    two-stage start they were as accurate as cubic B-splines (3.29 deg vs 3.28 / 3.23 / 3.65 deg with
    a knot every 2 / 3 / 5 frames), faster (3.2 s vs 3.8 / 3.9 / 7.3 s), better from a poor start
    (3.6 vs 3.8-6.3 deg from a 3 deg perturbation), and every lowering handles them.
    Note the exact gauge freedom between the last joint of a chain (DIP, thumb IP) and the offsets of
    the markers on its distal segment: only the offset prior decides between them.

    Attributes:
        min_confidence: keypoints below are excluded (the reference study: 0.25).
        loss: robust loss per keypoint observation (kind, scale in px).
        offset_prior_weight_px2_per_m2: lambda of the L2 offset prior, px^2 per m^2 (paper: 1e3).
        scale_prior_weight_px2: lambda of (s - 1)^2, px^2.
        priors: the participant priors both methods share (``drakehand.model.priors``): the ratio
            priors' standard deviations (``ratio_sd``, {} for none) in the objective; the offset
            spreads and the scale and ratio standard deviations in the standard deviations.
        ratio_prior_weight: lambda of each ratio prior, px^2 per squared standard deviation (0.01:
            a ratio 10 % off, two standard deviations, costs 0.04 px^2 of the mean squared
            reprojection error, so it decides little more than what the keypoints barely see. 0.1
            moved the upper-arm and forearm scales by 2 % and the shoulder's elevation plane and
            rotation by 12 deg on synthetic sessions; 1e-3 let a real hand's middle phalanx grow
            past an adult's, on the Pose2Sim demo).
        smoothness_weight: lambda of the second-difference term, px^2 per rad^2 per frame.
        fit_scales, fit_offsets: free the shared parameters (else held at their initial values).
        scale_bounds: (low, high) for every scale.   offset_bound_m: |offset component| bound.
        solver: "lm" (default: structured Levenberg-Marquardt, fit.lm_solver), "ceres" (the same
            residuals in pyceres, the optional ``ceres`` extra), "snopt" or "ipopt" (the
            MathematicalProgram lowering), "al" (that program by an augmented Lagrangian around
            the structured LM, augmented_lagrangian).
        trajectory: "per_frame" (a coordinate vector per frame, with the second-difference term) or
            "bspline" (cubic B-spline control points every ``knot_spacing_frames`` frames, the
            second differences taken on the control points); "bspline" needs solver "lm".
        max_iterations: solver iterations.   function_tolerance: relative cost change to stop.
        initialization: "two_stage" (triangulation + IK + its scales) or "given" (caller's guess).
        undo_side_swaps: with two arms, undo a camera's left-right label swaps against the
            initialisation's markers, and again against the fit's own, refitting where labels
            changed (``drakehand.side_assignment``).
        uncertainty: estimate the standard deviations of every coordinate, scale and offset (the
            Laplace approximation at the optimum, ``drakehand.end_to_end.uncertainty``; per-frame
            trajectories). They read what the priors claim to know (``priors``: offset spreads,
            scale and ratio standard deviations), not the objective's prior weights, which are per
            observation (as information they would grow with the data).
        workers: processes that share the recordings' own steps: the two-stage initialisation's
            (when no ``two_stage_config`` is given) and the checks after the fit
            (``drakehand.base.forked_map``); the same results as in one.
        refine_cameras: also fit each camera's pose, and with ``refine_focal_length`` its focal
            length, about the given calibration (``camera_priors``; the body and the cameras in
            turn, ``drakehand.end_to_end.camera_refinement``); the result's ``cameras`` holds them.
        sync: "none" (the keypoints' frames are simultaneous) or "auto": each recording's cameras'
            time offsets estimated, in whole frames up to ``max_time_offset_frames`` from the
            keypoints before the fit (``drakehand.end_to_end.time_offsets``), then to a fraction of
            a frame with the body.
        camera_rounds: at most this many camera refinements, each followed by a refit of the body
            from where it was (fewer when the cameras stop changing).
    """

    min_confidence: float = 0.25
    loss: RobustLoss = field(default_factory=lambda: RobustLoss("huber", 10.0))
    offset_prior_weight_px2_per_m2: float = 100.0
    scale_prior_weight_px2: float = 1.0
    priors: ParticipantPriors = field(default_factory=lambda: PARTICIPANT_PRIORS)
    ratio_prior_weight: float = 1e-2
    smoothness_weight: float = 100.0
    fit_scales: bool = True
    fit_offsets: bool = True
    scale_bounds: tuple[float, float] = (0.7, 1.4)
    offset_bound_m: float = 0.03
    solver: Solver = "lm"
    trajectory: Trajectory = "per_frame"
    knot_spacing_frames: int = 3
    max_iterations: int = 100
    function_tolerance: float = 1e-7
    initialization: Initialization = "two_stage"
    undo_side_swaps: bool = True
    uncertainty: bool = True
    workers: int = 1
    refine_cameras: bool = False
    refine_focal_length: bool = False
    camera_priors: CameraPriors = field(default_factory=CameraPriors)
    sync: Sync = "none"
    max_time_offset_frames: int = 30
    camera_rounds: int = 1

    def __post_init__(self):
        check_choices(self)
        if self.trajectory == "bspline" and self.solver != "lm":
            raise ValueError("trajectory 'bspline' is solved by solver 'lm' only")
        for name in ("offset_prior_weight_px2_per_m2", "scale_prior_weight_px2", "ratio_prior_weight",
                     "smoothness_weight", "min_confidence"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name}: expected >= 0, got {getattr(self, name)}")
        low, high = self.scale_bounds
        if not 0 < low < 1 < high:
            raise ValueError(f"scale_bounds: expected (low, high) with 0 < low < 1 < high, got {self.scale_bounds}")
        for name in ("offset_sd_m", "tip_across_sd_m"):  # (the standard deviations divide by them)
            if not getattr(self.priors, name) > 0:
                raise ValueError(f"priors.{name}: expected > 0, got {getattr(self.priors, name)}")
        if not self.offset_bound_m > 0:
            raise ValueError(f"offset_bound_m: expected > 0, got {self.offset_bound_m}")
        if self.max_iterations < 1:
            raise ValueError(f"max_iterations: expected >= 1, got {self.max_iterations}")
        if not 0 <= self.function_tolerance < 1:
            raise ValueError(f"function_tolerance: expected a relative change in [0, 1), got "
                             f"{self.function_tolerance}")
        if self.knot_spacing_frames < 1:
            raise ValueError(f"knot_spacing_frames: expected >= 1, got {self.knot_spacing_frames}")
        if not (isinstance(self.workers, int) and self.workers >= 1):
            raise ValueError(f"workers: expected an integer >= 1, got {self.workers!r}")
        for name, least in (("max_time_offset_frames", 1), ("camera_rounds", 0)):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= least):
                raise ValueError(f"{name}: expected an integer >= {least}, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class ReprojectionBatch:
    """Reprojection errors of frames of one recording, with compact Jacobian factors.

    For frame b, observation (c, k): e = project_c(p_k) - y (px), s = |e|^2, and the term of the
    objective is weight * rho(s), weight = w / N (0 where unobserved). Jacobians factor as
    d e / d q = J_pi[b, c, k] @ dp_dq[b, k] (likewise for scales and offsets).

    Attributes:
        e: (B, C, K, 2) pixel errors (0 where unobserved).
        weight: (B, C, K) w / N, 0 where unobserved or behind the camera.
        J_pi: (B, C, K, 2, 3) d e / d p (or None without Jacobians).
        dp_dq: (B, K, 3, n_coordinates), or grouped (``reprojection(grouped=True)``) a tuple with
            one (B, K_g, 3, n_g) per ``EndToEndProblem.column_groups`` entry.
        dp_ds: (B, K, 3, n_scale_groups).   R_WB: (B, K, 3, 3) = dp / d offset.
    """

    loss: RobustLoss
    e: np.ndarray
    weight: np.ndarray
    J_pi: np.ndarray | None = None
    dp_dq: np.ndarray | tuple | None = None
    dp_ds: np.ndarray | None = None
    R_WB: np.ndarray | None = None

    @property
    def error_px(self) -> np.ndarray:
        """(B, C, K) |e|, NaN where unobserved."""
        return np.where(self.weight > 0, np.linalg.norm(self.e, axis=-1), np.nan)

    @property
    def squared(self) -> np.ndarray:
        return np.sum(self.e * self.e, axis=-1)

    def cost(self) -> float:
        """sum weight * rho(s) over the batch."""
        return float(np.sum(self.weight * self.loss.rho(self.squared)[0]))

    def frame_cost(self) -> np.ndarray:
        """(B,) per-frame sum of weight * rho(s)."""
        return np.sum(self.weight * self.loss.rho(self.squared)[0], axis=(1, 2))

    def sqrt_form(self) -> tuple[np.ndarray, np.ndarray | None]:
        """Residuals r~ = sqrt(weight) g(s) e with |r~|^2 = weight * rho(s), (B, C, K, 2), and
        d r~ / d p (B, C, K, 2, 3): the exact least-squares form of the robust objective."""
        s = self.squared
        g, dg = self.loss.sqrt_factor(s)
        root = np.sqrt(self.weight)
        residuals = (root * g)[..., None] * self.e
        if self.J_pi is None:
            return residuals, None
        M = (root * g)[..., None, None] * np.eye(2) + (2.0 * root * dg)[..., None, None] * (
            self.e[..., :, None] * self.e[..., None, :])
        return residuals, M @ self.J_pi

    def irls_form(self) -> tuple[np.ndarray, np.ndarray]:
        """sqrt(weight rho'(s)) e and sqrt(weight rho'(s)) J_pi: the Gauss-Newton model Ceres
        uses for Huber and Cauchy losses (their rho'' <= 0, so its correction reduces to this)."""
        _, drho = self.loss.rho(self.squared)
        root = np.sqrt(self.weight * drho)
        return root[..., None] * self.e, root[..., None, None] * self.J_pi

    def gradient_factor(self) -> np.ndarray:
        """d (weight rho(s)) / d p per observation, (B, C, K, 3) = 2 weight rho'(s) J_pi^T e."""
        _, drho = self.loss.rho(self.squared)
        return np.einsum("bcka,bckai->bcki", (2.0 * self.weight * drho)[..., None] * self.e, self.J_pi)


@dataclass(frozen=True)
class RecordingData:
    """One recording's observations, in the problem's form."""

    name: str
    keypoints: Keypoints2D
    weights: np.ndarray  # (C, F, K) confidence where used, else 0


class EndToEndProblem:
    """The problem definition for one participant session (see the module docstring).

    Args:
        model: the arm + hand model.
        rig: the cameras (the keypoints' camera order).
        recordings: name -> keypoints named after model markers.
        config: options.
        held: per recording, (n_coordinates,) True for coordinates every solver keeps at its
            starting value (the keypoints do not determine them, ``drakehand.model.observability``).
        held_scales: (n_scale_groups,) True for scale groups kept at their starting value.
    """

    def __init__(self, model: ArmHandModel, rig: CameraRig, recordings: dict[str, Keypoints2D],
                 config: EndToEndConfig = EndToEndConfig(), *, held: Sequence[np.ndarray] | None = None,
                 held_scales: np.ndarray | None = None):
        if not recordings:
            raise ValueError("recordings: expected at least one recording")
        names = {kp.keypoint_names for kp in recordings.values()}
        if len(names) != 1:
            raise ValueError("recordings: every recording must have the same keypoints, in order")
        self.keypoint_names: tuple[str, ...] = next(iter(names))
        unknown = [k for k in self.keypoint_names if k not in model.marker_names]
        if unknown:
            raise ValueError(f"keypoints {unknown} are not model markers (map them with "
                             "Keypoints2D.to_markers first)")
        for name, kp in recordings.items():
            if kp.camera_names != rig.names:
                raise ValueError(f"recording '{name}': cameras {list(kp.camera_names)} differ from "
                                 f"the rig's {list(rig.names)}")
        self.model, self.rig, self.config = model, rig, config
        self.marker_index = model.marker_index(list(self.keypoint_names))  # keypoint k -> model marker
        # Keypoints grouped by side with the coordinates that can move them: a side's keypoints
        # never depend on the other arm's coordinates (the Gauss-Newton blocks skip those zeros).
        # (Shared thorax keypoints join the first side; a group on every column is kept whole.)
        # Each keypoint's scale groups (those that move it: d p / d s is zero on the others), as
        # (K + 1,) starts into the (E,) sorted groups
        scale_support = model.scale_support(list(self.keypoint_names))
        self.keypoint_scale_groups = (np.r_[0, np.cumsum(scale_support.sum(axis=1))].astype(np.intp),
                                      np.flatnonzero(scale_support.ravel()) % model.n_scale_groups)
        support = model.coordinate_support(list(self.keypoint_names))
        sides = [model.marker_sides[i] for i in self.marker_index]
        lateral = [s for s in dict.fromkeys(sides) if s]
        owner = np.array([s or (lateral[0] if lateral else "") for s in sides])
        self.column_groups = []
        for side in dict.fromkeys(owner):
            keys = np.flatnonzero(owner == side)
            columns = np.flatnonzero(support[keys].any(axis=0))
            self.column_groups.append((None if len(keys) == len(sides) else keys,
                                       None if len(columns) == model.n_coordinates else columns))
        # The coordinates in blocks for the Gauss-Newton step (``lm_solver``). With several groups:
        # first the columns more than one group's keypoints see (the thorax), whose keypoints are
        # all; then each group's own columns, with the first block's columns its keypoints also see
        # and the keypoints that see its own. With one group, or a group with no columns of its own,
        # the moved columns form one block. Columns no keypoint moves come last, a block of their own.
        n_q = model.n_coordinates
        none = np.zeros(0, int)
        all_keys = np.arange(len(sides))
        claimed = [np.arange(n_q) if columns is None else columns for _, columns in self.column_groups]
        claims = np.zeros(n_q, int)
        for columns in claimed:
            claims[columns] += 1
        first = claims > 1
        self.coordinate_blocks = [(np.flatnonzero(first), none, all_keys)]  # (columns, columns of the
        # first block its keypoints see, the keypoints that see it)
        for (keys, _), columns in zip(self.column_groups, claimed):
            own = columns[~first[columns]]
            keys = all_keys if keys is None else keys
            self.coordinate_blocks.append((own, columns[first[columns]], keys[support[np.ix_(keys, own)].any(axis=1)]))
        if len(claimed) < 2 or not first.any() or any(len(own) == 0 for own, _, _ in self.coordinate_blocks[1:]):
            moved = claims > 0 if claims.any() else np.ones(n_q, bool)
            self.coordinate_blocks = [(np.flatnonzero(moved), none, all_keys)]
        if 0 < (claims == 0).sum() < n_q:
            self.coordinate_blocks.append((np.flatnonzero(claims == 0), none, none))
        self.recordings = tuple(
            RecordingData(name, kp, np.where(kp.observed(config.min_confidence), kp.confidence, 0.0))
            for name, kp in recordings.items())
        self.held = tuple(np.zeros(model.n_coordinates, bool) if held is None else np.asarray(h, bool)
                          for h in (held if held is not None else [None] * len(self.recordings)))
        self.held_scales = (np.zeros(model.n_scale_groups, bool) if held_scales is None
                            else np.asarray(held_scales, bool))
        if len(self.held) != len(self.recordings) or any(h.shape != (model.n_coordinates,) for h in self.held):
            raise ValueError(f"held: expected one ({model.n_coordinates},) mask per recording")
        if self.held_scales.shape != (model.n_scale_groups,):
            raise ValueError(f"held_scales: expected shape ({model.n_scale_groups},), got {self.held_scales.shape}")
        self.n_observations = int(sum((r.weights > 0).sum() for r in self.recordings))
        if self.n_observations == 0:
            raise ValueError(f"no keypoint has confidence >= {config.min_confidence}")
        self.n_frames_total = sum(r.keypoints.n_frames for r in self.recordings)
        self._rig_arrays = camera_kernels.RigArrays.of(rig)
        self._scaled_weights = tuple(r.weights / self.n_observations for r in self.recordings)  # (C, F, K) w / N
        from drakehand.end_to_end import trajectory

        self.bases = tuple(
            trajectory.per_frame(r.keypoints.n_frames) if config.trajectory == "per_frame"
            else trajectory.bspline(r.keypoints.n_frames, config.knot_spacing_frames)
            for r in self.recordings)
        self._smooth_scale = np.where(model.is_translation, 1.0 / TRANSLATION_SCALE_M, 1.0)
        self._scale_prior = self.scale_prior_rows()
        self._offset_prior_root = self.offset_prior_root()
        self.offset_prior_matrix = self._offset_prior_root.T @ self._offset_prior_root  # (3 M, 3 M) px^2/m^2

    # ------------------------------------------------------------------------------------------
    @property
    def n_cameras(self) -> int:
        return len(self.rig)

    def reprojection(self, r: int, q: np.ndarray, scales: np.ndarray, offsets: np.ndarray,
                     frames: np.ndarray | None = None, *, jacobians: bool = True,
                     grouped: bool = False) -> ReprojectionBatch:
        """Reprojection residuals of recording r at coordinates q (B, n_coordinates) of
        ``frames`` (default all frames), with the shared scales (n_scale_groups,) and offsets
        (n_markers, 3); ``grouped``: dp_dq per ``column_groups`` entry, each (B, K_g, 3, n_g)."""
        rec = self.recordings[r]
        frames = np.arange(rec.keypoints.n_frames) if frames is None else np.asarray(frames)
        groups = None
        if grouped:
            K, n_q = len(self.keypoint_names), self.model.n_coordinates
            groups = [(np.arange(K) if keys is None else keys, np.arange(n_q) if cols is None else cols)
                      for keys, cols in self.column_groups]
        kin = self.model.marker_kinematics(q, scales, offsets, markers=self.keypoint_names,
                                           with_jacobians=jacobians, jacobian_groups=groups)
        y = rec.keypoints.uv[:, frames]  # (C, B, K, 2)
        w = rec.weights[:, frames]  # (C, B, K)
        if jacobians:
            uv, J_pi = self.rig.project_with_jacobian(kin.positions)  # (C,B,K,2), (C,B,K,2,3)
        else:
            uv, J_pi = self.rig.project(kin.positions), None
        used = (w > 0) & self.rig.in_front(kin.positions)  # a marker behind a camera is not used
        e = np.where(used[..., None], uv - np.nan_to_num(y), 0.0)
        weight = np.where(used, w / self.n_observations, 0.0)  # (> 0 exactly where used)
        to_batch = lambda a: None if a is None else np.moveaxis(a, 0, 1)  # noqa: E731 (C,B,..)->(B,C,..)
        if not jacobians:
            return ReprojectionBatch(self.config.loss, to_batch(e), to_batch(weight))
        return ReprojectionBatch(self.config.loss, to_batch(e), to_batch(weight), to_batch(J_pi),
                                 kin.d_coordinates, kin.d_scales, kin.d_offsets)

    def normal_terms(self, r: int, q: np.ndarray, scales: np.ndarray, offsets: np.ndarray,
                     workspace: dict | None = None, frames: slice = slice(None)):
        """The reprojection term of recording r's ``frames`` (all by default) at their coordinates q
        (F, n_coordinates) in Gauss-Newton form: its value, then per keypoint sum_c w rho' J^T J
        (F, K, 3, 3) and sum_c w rho' J^T e (F, K, 3) (J = d uv / d p, :mod:`drakehand.camera_kernels`),
        and the marker kinematics with Jacobians grouped as ``reprojection(grouped=True)``'s (made in
        ``workspace``'s arrays, ``drakehand.workspace``: valid until its next use)."""
        K, n_q = len(self.keypoint_names), self.model.n_coordinates
        groups = [(np.arange(K) if keys is None else keys, np.arange(n_q) if cols is None else cols)
                  for keys, cols in self.column_groups]
        kin = self.model.marker_kinematics(q, scales, offsets, markers=self.keypoint_names,
                                           with_jacobians=True, jacobian_groups=groups, workspace=workspace)
        rec = self.recordings[r]
        loss = self.config.loss
        cost, JtJ, Jte = camera_kernels.normal_terms(self._rig_arrays, kin.positions, rec.keypoints.uv[:, frames],
                                                     self._scaled_weights[r][:, frames], loss.kind, loss.scale_px)
        return cost, JtJ, Jte, kin

    def reprojection_cost(self, r: int, q: np.ndarray, scales: np.ndarray, offsets: np.ndarray) -> float:
        """sum (w / N) rho(|e|^2) over recording r's used observations at all its frames' q (F, n_coordinates)."""
        kin = self.model.marker_kinematics(q, scales, offsets, markers=self.keypoint_names, with_jacobians=False)
        loss = self.config.loss
        return camera_kernels.reprojection_cost(self._rig_arrays, kin.positions, self.recordings[r].keypoints.uv,
                                                self._scaled_weights[r], loss.kind, loss.scale_px)

    def smoothness_weight_vector(self, r: int = 0) -> np.ndarray:
        """(n_coordinates,) the factor multiplying each coordinate's second difference of recording r's
        trajectory variables: per frame sqrt(lambda / F_total); for control points k frames apart
        the same second derivative, with k frames per residual (sqrt(lambda k / F_total) / k^2)."""
        k = self.bases[r].spacing
        return np.sqrt(self.config.smoothness_weight * k / self.n_frames_total) * self._smooth_scale / k**2

    def smoothness_residuals(self, V: np.ndarray, r: int = 0) -> np.ndarray:
        """(n_variables - 2, n_coordinates) weighted second differences of recording r's
        variables."""
        return self.smoothness_weight_vector(r) * (V[:-2] - 2.0 * V[1:-1] + V[2:])

    def scale_prior_rows(self) -> tuple[np.ndarray, np.ndarray]:
        """The scale and ratio priors as linear residuals A s - b: A (P, n_scale_groups), b (P,)."""
        G = self.model.n_scale_groups
        ratio_A, ratio_b = ratio_prior_rows(self.model, self.config.priors.ratio_sd)
        w_s, w_r = np.sqrt(self.config.scale_prior_weight_px2), np.sqrt(self.config.ratio_prior_weight)
        return np.r_[w_s * np.eye(G), w_r * ratio_A], np.r_[w_s * np.ones(G), w_r * ratio_b]

    def offset_prior_root(self) -> np.ndarray:
        """(3 n_markers, 3 n_markers) R with the offset prior |R d|^2 (d the offsets raveled, m):
        sqrt(offset_prior_weight_px2_per_m2) per component, weakened or strengthened per marker by
        its declared spread (``keypoint_placement.prior_weight_roots``; the identity where the model
        declares none)."""
        c = self.config
        roots = prior_weight_roots(self.model.table, c.priors.offset_sd_m, c.priors.tip_across_sd_m)
        return np.sqrt(c.offset_prior_weight_px2_per_m2) * block_diag(*roots)

    def prior_residuals(self, scales: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        """(P + 3 n_markers,) the scale and ratio priors (``scale_prior_rows``), then the offset prior
        (``offset_prior_root``)."""
        A, b = self._scale_prior
        return np.r_[A @ scales - b, self._offset_prior_root @ np.ravel(offsets)]

    def coordinates(self, r: int, V: np.ndarray) -> np.ndarray:
        """(F, n_coordinates) coordinates of recording r from its trajectory variables."""
        return self.bases[r].evaluate(V)

    def cost(self, V: Sequence[np.ndarray], scales: np.ndarray, offsets: np.ndarray) -> float:
        """The objective (sum of squared residuals) at per-recording trajectory variables (the
        (F, n_coordinates) coordinates themselves for per-frame trajectories)."""
        total = 0.0
        for r, V_r in enumerate(V):
            total += self.reprojection_cost(r, self.coordinates(r, V_r), scales, offsets)
            if len(V_r) > 2:
                total += float(np.sum(self.smoothness_residuals(V_r, r) ** 2))
        return total + float(np.sum(self.prior_residuals(scales, offsets) ** 2))

    @property
    def fitted_shared(self) -> np.ndarray:
        """(n_scale_groups + 3 n_markers,) True for the shared parameters (scales, then offsets)
        the config fits and the problem does not hold."""
        G, M = self.model.n_scale_groups, self.model.n_markers
        return np.r_[np.full(G, self.config.fit_scales) & ~self.held_scales, np.full(3 * M, self.config.fit_offsets)]

    def bounds(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Box bounds: "q" (n_coordinates,) joint limits, "scales" (n_scale_groups,), "offsets"
        (n_markers * 3,)."""
        G, M = len(self.model.scale_group_names), self.model.n_markers
        lo, hi = self.config.scale_bounds
        b = self.config.offset_bound_m
        return {"q": (self.model.lower_limits, self.model.upper_limits),
                "scales": (np.full(G, lo), np.full(G, hi)),
                "offsets": (np.full(3 * M, -b), np.full(3 * M, b))}
