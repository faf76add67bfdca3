"""Participant scaling for the two-stage method: the segment scales (and optionally marker
offsets) fitted to triangulated markers by least squares over a set of frames, the pose of every
frame free (bounded LM with the frames eliminated by a Schur complement).

Made to survive real detectors: only markers triangulated from ``min_views`` consistent views
(when the rig has them) are used; the fit starts from the median bone lengths
(``drakehand.model.bones``); a Huber loss on each marker's 3D error (iteratively reweighted) keeps
wrong triangulations from stretching segments; and anthropometric priors on scale ratios
(``drakehand.model.anthropometry``) decide what the markers leave open. The priors are in the
data's units: each is worth one marker observation of ``marker_noise_m``. The objective is in m^2
(the markers' 3D errors squared), so are its prior weights' units.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np
from scipy.linalg import block_diag

from drakehand.model import ArmHandModel
from drakehand.model.anthropometry import ratio_prior_rows
from drakehand.model.bones import scales_from_bone_lengths
from drakehand.model.keypoint_placement import prior_weight_roots, tip_axis_blocks
from drakehand.model.observability import required_markers
from drakehand.model.priors import PARTICIPANT_PRIORS, ParticipantPriors
from drakehand.two_stage import block_least_squares as bls
from drakehand.two_stage.inverse_kinematics import initial_pose, marker_residuals, marker_weight_vector


@dataclass(frozen=True)
class ScalingConfig:
    """Attributes:
        n_frames, frames_per_recording: frames used, the larger of ``n_frames`` and
            ``frames_per_recording`` per recording, spread over all recordings among the
            best-observed ones. With 40 frames for a 20-recording session (2 per recording, as
            before) its thumb offsets came out differently when 4 % of the frames of a few
            recordings changed, and every recording's thumb with them (two-stage error 1.41 / 1.82
            deg in two such worlds); 120 gives 1.40 / 1.48 deg in about the same time, 300 1.36 /
            1.42 deg in 1.7-3.4 times it (``tools/bench_end_to_end.py``'s session). A single
            recording keeps 40 (120 would add 0.7 s to a 2-s 450-frame ``fit_end_to_end``).
        fit_offsets: also fit marker offsets (with the L2 prior below); on synthetic data this
            halves the two-stage joint-angle error (tools/bench_two_stage.py).
        offset_prior_weight_m2_per_m2: lambda of lambda * |offset|^2, m^2 of the objective per m^2
            of offset (offsets and marker errors in m): the squared ratio of marker noise to offset
            spread, (5 mm / 10 mm)^2. Offsets of a segment's markers can mimic its scale; the prior
            keeps the scale, not the offsets, explaining the segment's length.
        tip_across_prior_weight_m2_per_m2: the offset prior's lambda across a fingertip's axis
            (``drakehand.model.keypoint_placement``), nine times the others': there the offsets
            spread a third as much (1 mm against 3 mm), and only the prior decides them, since a
            fingertip offset across the flexion plane and the finger's last joint angle trade
            exactly (the distal gauge). With the others' lambda the joint fit crawls along that
            trade for tens of iterations.
        scale_prior_weight_m2: weak lambda * (s - 1)^2 keeping unobservable scales at 1, m^2 (1 cm
            squared).
        marker_noise_m: the triangulated markers' noise (m) in which the ratio priors
            (``ParticipantPriors.ratio_sd``, given to :func:`fit_scales`) are stated.
        huber_m: a marker's 3D error above max(huber_m, 3 x the median error) counts linearly
            (Huber loss, reweighted twice).
        min_views: markers triangulated from fewer cameras are not used when the rig has this
            many and enough frames remain (consistent views: ``drakehand.two_stage.triangulation``).
        scale_bounds: (low, high) for every scale.
        offset_bound_m: |offset component| <= this (m).
        marker_weights: per marker (default 1).
        min_markers: frames with fewer observed markers are not used.
    """

    n_frames: int = 40
    frames_per_recording: int = 6
    fit_offsets: bool = True
    offset_prior_weight_m2_per_m2: float = 0.25
    tip_across_prior_weight_m2_per_m2: float = 2.25
    scale_prior_weight_m2: float = 1e-4
    marker_noise_m: float = 0.005
    huber_m: float = 0.01
    min_views: int = 3
    scale_bounds: tuple[float, float] = (0.7, 1.4)
    offset_bound_m: float = 0.03
    marker_weights: Mapping[str, float] = field(default_factory=dict)
    min_markers: int = 10

    def __post_init__(self):
        if self.n_frames < 1:
            raise ValueError(f"n_frames: expected >= 1, got {self.n_frames}")
        if self.frames_per_recording < 0:
            raise ValueError(f"frames_per_recording: expected >= 0, got {self.frames_per_recording}")
        for name in ("offset_prior_weight_m2_per_m2", "tip_across_prior_weight_m2_per_m2", "scale_prior_weight_m2"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name}: expected >= 0, got {getattr(self, name)}")
        low, high = self.scale_bounds
        if not 0 < low < 1 < high:
            raise ValueError(f"scale_bounds: expected (low, high) with 0 < low < 1 < high, got {self.scale_bounds}")
        if not self.offset_bound_m > 0:
            raise ValueError(f"offset_bound_m: expected > 0, got {self.offset_bound_m}")
        for name in ("marker_noise_m", "huber_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: expected > 0, got {getattr(self, name)}")
        if self.min_views < 2:
            raise ValueError(f"min_views: expected >= 2, got {self.min_views}")
        if any(not w >= 0 for w in self.marker_weights.values()):
            raise ValueError("marker_weights: expected weights >= 0")
        if self.min_markers < 1:
            raise ValueError(f"min_markers: expected >= 1, got {self.min_markers}")


@dataclass(frozen=True)
class ScalingResult:
    scales: np.ndarray  # (n_scale_groups,)
    offsets: np.ndarray  # (n_markers, 3) m
    rms_error_mm: float  # over the frames used
    n_frames: int
    iterations: int
    converged: bool
    # (n_scale_groups,) the Gauss-Newton standard deviations (NaN at a bound): the noise's share
    # only. The fit's biases (the offsets it trades against the scales, the priors) are not in
    # them: on 8 synthetic participants with pixel noise only their 95 % intervals held the true
    # scale 54 % of the time, so the reconstruction does not report them
    scale_sd: np.ndarray | None = None


def select_frames(targets_per_recording: Sequence[np.ndarray], n_frames: int, min_markers: int
                  ) -> list[tuple[int, int]]:
    """(recording, frame) pairs: the best-observed frames, spread evenly in time."""
    candidates = []
    for r, targets in enumerate(targets_per_recording):
        counts = np.isfinite(targets).all(axis=-1).sum(axis=1)
        good = np.nonzero(counts >= max(min_markers, counts.max() - 2))[0]
        candidates += [(r, int(f)) for f in good]
    if not candidates:
        return []
    picks = np.linspace(0, len(candidates) - 1, min(n_frames, len(candidates))).round().astype(int)
    return [candidates[i] for i in np.unique(picks)]


def fit_scales(model: ArmHandModel, targets_per_recording: Sequence[np.ndarray],
               marker_names: Sequence[str], config: ScalingConfig = ScalingConfig(), *,
               initial_scales: np.ndarray | None = None, starts: Sequence[np.ndarray] | None = None,
               held: Sequence[np.ndarray] | None = None, held_scales: np.ndarray | None = None,
               views_per_recording: Sequence[np.ndarray] | None = None,
               priors: ParticipantPriors = PARTICIPANT_PRIORS) -> ScalingResult:
    """Fit scales (and offsets) to (F, M, 3) targets (m, NaN = missing) of one participant.

    Args:
        initial_scales: (n_scale_groups,) where the fit starts (default: the median bone lengths,
            ``scales_from_bone_lengths``, within the bounds).
        starts: per recording, (n_coordinates,) a starting pose (default :func:`initial_pose` of
            its first selected frame).
        held: per recording, (n_coordinates,) True for coordinates held at their start's value
            (undetermined by the recording's markers, ``drakehand.model.observability``).
        held_scales: (n_scale_groups,) True for groups held at their initial scale (unmeasurable).
        views_per_recording: per recording, (F, M) cameras each target was triangulated from.
        priors: the participant priors; the scaling reads their ratio priors (``ratio_sd``).

    A frame is used when it has ``config.min_markers`` markers, or 80 % of the markers triangulated
    at all when that is fewer (``required_markers``).

    Raises:
        ValueError: if no frame has enough observed markers.
    """
    marker_names = tuple(marker_names)
    targets_per_recording = _consistent_targets(targets_per_recording, views_per_recording, config)
    available = int(max(np.isfinite(t).all(axis=-1).any(axis=0).sum() for t in targets_per_recording))
    min_markers = required_markers(available, config.min_markers)
    picks = select_frames(targets_per_recording,
                          max(config.n_frames, config.frames_per_recording * len(targets_per_recording)), min_markers)
    if not picks:
        raise ValueError(f"scaling: no frame has {min_markers} or more triangulated markers")
    targets = np.stack([targets_per_recording[r][f] for r, f in picks])  # (B, M, 3)
    weights = marker_weight_vector(model, marker_names, config.marker_weights)
    observed = np.isfinite(targets).all(axis=-1)
    sqrt_w = np.sqrt(weights)[None] * observed
    robust = np.ones(observed.shape)  # Huber weights, (B, M)
    clean = np.nan_to_num(targets)
    G = len(model.scale_group_names)
    low, high = config.scale_bounds
    held_scales = np.zeros(G, bool) if held_scales is None else np.asarray(held_scales, bool)
    if initial_scales is None:
        from_bones, _ = scales_from_bone_lengths(model, targets_per_recording, marker_names)
        scales0 = np.where(held_scales, model.default_scales(), np.clip(from_bones, low, high))
    else:
        scales0 = np.asarray(initial_scales, float)
    M = model.n_markers
    selected = model.marker_index(list(marker_names))
    n_offsets = 3 * M if config.fit_offsets else 0
    ratio_A, _ = ratio_prior_rows(model, priors.ratio_sd)
    ratio_A = config.marker_noise_m * ratio_A
    offset_rows = _offset_prior_rows(model, config, priors) if config.fit_offsets else np.zeros((0, 0))  # (3M, 3M)

    def unpack(y):
        offsets = np.zeros((M, 3))
        if config.fit_offsets:
            offsets = y[G:].reshape(M, 3)
        return y[:G], offsets

    def row_weights(frames):  # (B, M, 1): the markers' weights with the current Huber weights
        return (sqrt_w * np.sqrt(robust))[frames][..., None]

    def residuals(x, y, frames):
        scales, offsets = unpack(y)
        kin = model.marker_kinematics(x, scales, offsets, markers=marker_names)
        w = row_weights(frames)
        r = (kin.positions - clean[frames]) * w
        Jx = kin.d_coordinates * w[..., None]
        B = len(x)
        d_scales = (kin.d_scales * w[..., None]).reshape(B, -1, G)
        # (each marker's rows see the scales and its own offset only)
        Jy = bls.GroupedJacobian(d_scales, kin.d_offsets * w[..., None], G + 3 * selected) if config.fit_offsets \
            else d_scales
        return r.reshape(B, -1), Jx.reshape(B, -1, model.n_coordinates), Jy

    def values(x, y, frames):  # (the residuals alone)
        scales, offsets = unpack(y)
        positions = model.marker_kinematics(x, scales, offsets, markers=marker_names, with_jacobians=False).positions
        return ((positions - clean[frames]) * row_weights(frames)).reshape(len(x), -1)

    def prior(y):
        scales, offsets = unpack(y)
        r = [np.sqrt(config.scale_prior_weight_m2) * (scales - 1.0), ratio_A @ scales]
        J = [np.c_[np.sqrt(config.scale_prior_weight_m2) * np.eye(G), np.zeros((G, n_offsets))],
             np.c_[ratio_A, np.zeros((len(ratio_A), n_offsets))]]
        if config.fit_offsets:
            r.append(offset_rows @ offsets.ravel())
            J.append(np.c_[np.zeros((n_offsets, G)), offset_rows])
        return np.concatenate(r), np.concatenate(J)

    # Initial poses: a multi-start pose for the first frame of each recording, then warm starts
    # (the recordings' k-th picks solved together: rows are independent); held coordinates keep
    # their start's value in every frame.
    x0 = np.empty((len(picks), model.n_coordinates))
    x_lower = np.tile(model.lower_limits, (len(picks), 1))
    x_upper = np.tile(model.upper_limits, (len(picks), 1))
    previous, order = {}, {}  # per recording: its latest pose, its picks
    for b, (r, _) in enumerate(picks):
        order.setdefault(r, []).append(b)
        if r not in previous:
            previous[r] = starts[r] if starts is not None else initial_pose(
                model, targets[b], marker_names, scales0, model.default_offsets(), weights)
        if held is not None:
            x_lower[b, held[r]] = x_upper[b, held[r]] = starts[r][held[r]] if starts is not None else (
                previous[r][held[r]])
    for k in range(max(map(len, order.values()))):
        rows = np.array([bs[k] for bs in order.values() if k < len(bs)])
        recordings = [picks[b][0] for b in rows]
        start = np.stack([np.clip(previous[r], x_lower[b], x_upper[b]) for r, b in zip(recordings, rows)])
        at_scales0 = marker_residuals(model, targets[rows], marker_names, weights, scales0, model.default_offsets())
        solved = bls.solve(at_scales0, start, x_lower[rows], x_upper[rows], options=START_OPTIONS)
        x0[rows] = solved.x
        for r, x in zip(recordings, solved.x):
            previous[r] = x
    # A coordinate none of a frame's observed markers can move (e.g. a finger's last joint with
    # its fingertip hidden) is held there at its start: else the joint fit wanders along that flat
    # direction of the cost, one small decrease after another.
    moved = ((sqrt_w > 0)[:, :, None] & model.coordinate_support(marker_names)[None]).any(axis=1)  # (B, n_q)
    x_lower, x_upper = np.where(moved, x_lower, x0), np.where(moved, x_upper, x0)
    y0 = np.r_[scales0, np.zeros(n_offsets)]
    y_lower = np.r_[np.full(G, low), np.full(n_offsets, -config.offset_bound_m)]
    y_upper = np.r_[np.full(G, high), np.full(n_offsets, config.offset_bound_m)]
    y_lower[:G][held_scales] = y_upper[:G][held_scales] = scales0[held_scales]
    # (a finger's last joint and its tip marker's offset trade along a flat direction: a short
    # recording's joint fit can take close to 100 iterations to settle along it; the steps' geodesic
    # acceleration follows that valley's bend: a two-arm recording's fit 16 iterations, not 33)
    options = bls.LMOptions(max_iterations=200, function_tolerance=1e-6, acceleration=0.75)
    iterations = 0
    for _ in range(1 + HUBER_ROUNDS):
        result = bls.solve(residuals, x0, x_lower, x_upper, y0=y0, y_lower=y_lower, y_upper=y_upper,
                           prior=prior, options=options, values=values)
        iterations += int(result.iterations[0])
        x0, y0 = result.x, result.y
        scales, offsets = unpack(result.y)
        positions = model.marker_kinematics(result.x, scales, offsets, markers=marker_names,
                                            with_jacobians=False).positions
        error = np.where(observed, np.linalg.norm(positions - clean, axis=-1), np.nan)
        if not np.isfinite(error).any():
            break
        delta = max(config.huber_m, 3.0 * float(np.nanmedian(error)))
        robust = np.where(observed, np.minimum(1.0, delta / np.maximum(np.nan_to_num(error), 1e-12)), 1.0)
    scales, offsets = unpack(result.y)
    rms = 1e3 * float(np.sqrt(np.nanmean(error**2))) if np.isfinite(error).any() else float("nan")
    # the scales' covariance: Gauss-Newton at the solution (Huber weights kept), poses marginalised
    covariance, _ = bls.shared_covariance(residuals, result.x, result.y, x_lower < x_upper, y_lower < y_upper,
                                          prior)
    at_bound = (result.y[:G] <= y_lower[:G] + 1e-9) | (result.y[:G] >= y_upper[:G] - 1e-9)
    scale_sd = np.where(at_bound & (y_lower[:G] < y_upper[:G]), np.nan, np.sqrt(np.diag(covariance)[:G]))
    return ScalingResult(scales.copy(), offsets.copy(), rms, len(picks), iterations, bool(result.converged[0]),
                         scale_sd)


def _offset_prior_rows(model: ArmHandModel, config: ScalingConfig, priors: ParticipantPriors) -> np.ndarray:
    """(3 M, 3 M) W of the offset prior's residuals W d (d the offsets, row-major per marker):
    sqrt(offset_prior_weight_m2_per_m2) per component, sqrt(tip_across_prior_weight_m2_per_m2) across
    a fingertip's axis; a marker whose spread the model declares (a keypoint map's placement) has its
    rows times ``keypoint_placement.prior_weight_roots`` (the priors' spread over the declared)."""
    blocks = tip_axis_blocks(model.table, np.sqrt(config.offset_prior_weight_m2_per_m2),
                             np.sqrt(config.tip_across_prior_weight_m2_per_m2))
    blocks = blocks @ prior_weight_roots(model.table, priors.offset_sd_m, priors.tip_across_sd_m)
    return block_diag(*blocks) if len(blocks) else np.zeros((0, 0))


HUBER_ROUNDS = 2  # reweightings of the Huber loss after the first least-squares fit
# The frames' poses before the joint fit, each warm-started from the one before: starts for the
# joint fit (which solves them again with the scales), at its tolerance; to 1e-10 they ran to 100
# iterations at the default scales and offsets, most of the scaling's time.
START_OPTIONS = bls.LMOptions(max_iterations=100, function_tolerance=1e-6)


def _consistent_targets(targets_per_recording: Sequence[np.ndarray], views_per_recording, config: ScalingConfig
                        ) -> list[np.ndarray]:
    """The targets with markers of fewer than ``min_views`` cameras removed, when the rig has that
    many cameras and every recording keeps a frame with ``min_markers`` (else unchanged)."""
    targets = [np.asarray(t, float) for t in targets_per_recording]
    if views_per_recording is None:
        return targets
    most = max(int(np.max(v)) if np.size(v) else 0 for v in views_per_recording)
    needed = min(config.min_views, most)
    kept = [np.where((np.asarray(v) >= needed)[..., None], t, np.nan) for t, v in zip(targets, views_per_recording)]
    enough = all(
        (np.isfinite(k).all(axis=-1).sum(axis=1) >= required_markers(
            int(np.isfinite(t).all(axis=-1).any(axis=0).sum()), config.min_markers)).any()
        for k, t in zip(kept, targets))
    return kept if enough else targets
