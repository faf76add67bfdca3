"""What "converged" means, the same for both methods, every table and the command line.

A recording's status is ``"converged"`` only when its solver met its tolerance AND the result passes
the health checks below; otherwise it is named after what happened. Where several hold, the status is
the one listed first (:data:`PRECEDENCE`, this table's order) and the message gives each, in that
order:

================================  ========  ===================================================
status                            severity  when
================================  ========  ===================================================
``failed``                        failure   the method raised an error (the message says which):
                                            no result to check
``reprojection_too_large``        failure   the median reprojection error
                                            (:func:`median_reprojection_error`: over the frames,
                                            of each frame's mean over its observations, as the
                                            ``reprojection_error_px`` diagnostic and
                                            ``drakehand fit`` report it) exceeds
                                            ``max_median_reprojection`` of the image diagonal (a
                                            calibration in the wrong unit, a fit that followed
                                            another person), whatever else holds
``not_converged``                 failure   the solver stopped without meeting its tolerance
                                            (frames it left flagged may follow from that)
``too_many_frames_flagged``       failure   more than ``max_flagged_fraction`` of the frames
``frames_flagged``                warning   more than ``warn_flagged_fraction`` of the frames are
                                            not trusted (not solved, a reprojection outlier of the
                                            rest, or seen by fewer than two cameras), at most
                                            ``max_flagged_fraction``
``iteration_limit_small_change``  warning   iteration limit, but the cost changed by less than
                                            ``small_change`` over the last ``small_change_window``
                                            iterations (the message gives the change): the result
                                            is what more iterations would give
``implausible``                   warning   the solver met its tolerance and the checks above
                                            passed, but the result fails a plausibility check
                                            (below); the recording's ``warnings`` list each
``converged``                     ok        the solver met its tolerance and every check passed
================================  ========  ===================================================

The order: failures before warnings; a result that contradicts its keypoints as a whole is named so
whatever the solver said; a solver that stopped short comes before the frames it may have left
untrusted, and those before a plateau's iteration limit, which more iterations would not change.

A reconstruction's worst severity decides the command line's exit status: 0 ok, 3 warning,
1 failure (2 is bad input, refused before any fit).

Plausibility checks (:func:`plausibility_warnings`), whatever the status: a scale at its bound
(the data wanted more: a wrong unit, a wrong keypoint convention, noisy detections lengthening
short bones) or outside an adult's (segments of a person 1.45-2.00 m tall,
``drakehand.model.anthropometry``) by more than ``segment_length_sd`` of its standard deviation
where the fit estimates one (a scale the keypoints leave loose, as a shoulder girdle whose
keypoint is declared 15 mm wide, is not claimed short on its estimate alone); a joint within
``limit_margin_deg`` of a limit, with the keypoints pushing it beyond (their Gauss-Newton step
out of the limit larger than ``limit_push_sd`` standard deviations and ``limit_push_deg``:
:func:`limit_pushes`), in more than ``limit_fraction`` of the trusted frames (the model fights
the data: a left hand seen by the right model, a wrong map; a joint resting at its limit, as in a
fist, is not suspect, nor limits the resting pose lies at, such as the elbow's full extension); a
jump of more than ``max_jump_deg`` between consecutive trusted frames (a flipped solution); and a
hand whose 3D keypoints show the other hand (``drakehand.model.chirality``).
A per-frame solver (the two-stage IK) that reached its iteration limit in more than
``warn_flagged_fraction`` of the trusted frames is a warning too (:func:`iteration_limit_warning`).

Camera checks (:func:`camera_warnings`, on the keypoints as read, before screening), each naming the
camera: more than ``max_outside_image_fraction`` of its keypoints outside its calibrated image (an
image size for another resolution), a camera that saw no keypoint at all, and a camera whose
detections span ``frame_span_ratio`` times more or fewer frames than the other cameras' (a camera
recorded at another frame rate: every camera is read at one fps). After the fit
(:func:`camera_reprojection_warnings`): a camera the reconstruction reprojects ``camera_error_ratio``
times worse than the median camera (a drifted, misplaced or misnamed camera), with the cause where
a cheap test finds one (its rotation transposed, or two cameras' names swapped). After an end-to-end
fit (:func:`camera_disagreement_warnings`): a camera its refinement moved, or would move, beyond the
calibration's priors, and a camera whose keypoints match the body best some frames apart.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Iterable, Mapping, Sequence

import numpy as np

from drakehand.camera import CameraRig
from drakehand.keypoints import Keypoints2D
from drakehand.model import ArmHandModel
from drakehand.model.anthropometry import ADULT_HEIGHT_M, MODEL_HEIGHT_M, adult_scale_range
from drakehand.model.chirality import Chirality
from drakehand.model.reprojection import (
    REPORTED_MIN_CONFIDENCE,
    limit_push,
    marker_positions,
    mean_over_keypoints,
    project_positions,
    reprojection_errors,
)
from drakehand.nan_median import nanmedian
from drakehand.result import RecordingFit

# Why a frame is not trusted (bits of the "frame_flags" diagnostic).
NOT_SOLVED, REPROJECTION_OUTLIER, FEW_VIEWS = 1, 2, 4
# Every status, the one that names a recording first where several hold (the module docstring's table).
PRECEDENCE = ("failed", "reprojection_too_large", "not_converged", "too_many_frames_flagged", "frames_flagged",
              "iteration_limit_small_change", "implausible", "converged")


@dataclass(frozen=True)
class HealthConfig:
    """The checks every reconstruction passes before it is called converged.

    Attributes:
        max_median_reprojection: largest median reprojection error of a recording
            (:func:`median_reprojection_error`), as a fraction of the image diagonal (0.02: 51 px at
            2048x1536, 29 px at 1280x720).
        warn_flagged_fraction, max_flagged_fraction: fractions of flagged frames that make a
            warning and a failure.
        outlier_ratio, outlier_margin_px: a frame whose median reprojection error (over its
            observations: a few wrong detections do not move it, a wrong pose does) exceeds both
            ``outlier_ratio`` x the recording's typical (median) frame error and that + the margin
            is an outlier of the rest.
        min_multiview_fraction: a frame where fewer than this fraction of the observed markers are
            seen by two or more cameras rests on single views (depth undetermined).
        small_change, small_change_window: at the iteration limit, a relative cost change below
            ``small_change`` over the last ``small_change_window`` iterations is a plateau.
        limit_fraction, limit_margin_deg: a joint within the margin of a limit (translations:
            the margin in cm) in more than this fraction of the trusted frames is a warning, counting
            the frames where the keypoints push it out by more than ``limit_push_sd`` standard
            deviations of their step and ``limit_push_deg`` (:func:`limit_pushes`; every frame at
            the limit where that is not known).
        max_jump_deg: a larger change of a rotation between consecutive trusted frames is a warning.
        segment_length_sd: a scale outside an adult's range is a warning when the range lies more
            than this many of the scale's standard deviations away, where the fit gives them (the
            end-to-end Laplace approximation's; the two-stage scaling's Gauss-Newton ones, the
            noise's share only, so a narrower margin); NaN, as at a bound, counts as 0.
        check_chirality: warn when the hand's 3D keypoints show the other hand than the model's.
        max_outside_image_fraction: a camera with more of its keypoints outside its calibrated
            image (beyond one pixel) is named in a warning.
        frame_span_ratio: a camera whose detections span this many times more (or fewer) frames
            than the median camera's is named in a warning.
        camera_error_ratio: a camera whose median reprojection error exceeds this times the median
            camera's (and that + ``outlier_margin_px``) is named in a warning.
        check_cameras, camera_change_sd, camera_shift_ratio: after an end-to-end fit, a camera that
            its refinement moves (or, without refinement, would move against the fitted body) by
            more than ``camera_change_sd`` of the calibration's prior standard deviations
            (``EndToEndConfig.camera_priors``) and ``camera_change_ratio`` times the other cameras'
            median change is named in a warning; without time offsets
            estimated, so is a camera whose keypoints match the body some whole frames apart with a
            median error under ``camera_shift_ratio`` of the one at its own frames
            (:func:`camera_disagreement_warnings`).
        max_coordinate_sd_deg: where a method estimates standard deviations, a rotation whose
            standard deviation exceeds this in a frame counts in that frame's
            ``n_uncertain_coordinates``, and is named in the report when it does in more than
            ``warn_flagged_fraction`` of the trusted frames.
    """

    max_median_reprojection: float = 0.02
    warn_flagged_fraction: float = 0.05
    max_flagged_fraction: float = 0.2
    outlier_ratio: float = 3.0
    outlier_margin_px: float = 5.0
    min_multiview_fraction: float = 0.5
    small_change: float = 1e-3
    small_change_window: int = 10
    limit_fraction: float = 0.2
    limit_margin_deg: float = 1.0
    limit_push_sd: float = 3.0
    limit_push_deg: float = 2.0
    max_jump_deg: float = 60.0
    segment_length_sd: float = 2.0
    check_chirality: bool = True
    max_coordinate_sd_deg: float = 10.0
    max_outside_image_fraction: float = 0.05
    frame_span_ratio: float = 1.5
    camera_error_ratio: float = 3.0
    check_cameras: bool = True
    camera_change_sd: float = 1.0
    camera_change_ratio: float = 3.0
    camera_shift_ratio: float = 0.7

    def __post_init__(self):
        for name in ("max_median_reprojection", "outlier_ratio", "small_change"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: expected > 0, got {getattr(self, name)}")
        if not 0 <= self.warn_flagged_fraction <= self.max_flagged_fraction <= 1:
            raise ValueError("warn_flagged_fraction, max_flagged_fraction: expected 0 <= warn <= max <= 1, "
                             f"got {self.warn_flagged_fraction}, {self.max_flagged_fraction}")
        if not 0 <= self.min_multiview_fraction <= 1:
            raise ValueError(f"min_multiview_fraction: expected a fraction, got {self.min_multiview_fraction}")
        if not 0 <= self.limit_fraction <= 1:
            raise ValueError(f"limit_fraction: expected a fraction, got {self.limit_fraction}")
        for name in ("limit_margin_deg", "max_jump_deg", "limit_push_sd", "limit_push_deg"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: expected > 0, got {getattr(self, name)}")
        if not self.segment_length_sd >= 0:
            raise ValueError(f"segment_length_sd: expected >= 0, got {self.segment_length_sd}")
        if self.small_change_window < 1:
            raise ValueError(f"small_change_window: expected >= 1, got {self.small_change_window}")
        if not 0 <= self.max_outside_image_fraction <= 1:
            raise ValueError(f"max_outside_image_fraction: expected a fraction, got {self.max_outside_image_fraction}")
        if not self.camera_error_ratio > 1:
            raise ValueError(f"camera_error_ratio: expected > 1, got {self.camera_error_ratio}")
        if not self.frame_span_ratio > 1:
            raise ValueError(f"frame_span_ratio: expected > 1, got {self.frame_span_ratio}")
        if not self.camera_change_sd > 0:
            raise ValueError(f"camera_change_sd: expected > 0, got {self.camera_change_sd}")
        if not self.camera_change_ratio >= 1:
            raise ValueError(f"camera_change_ratio: expected >= 1, got {self.camera_change_ratio}")
        if not 0 < self.camera_shift_ratio < 1:
            raise ValueError(f"camera_shift_ratio: expected in (0, 1), got {self.camera_shift_ratio}")


@dataclass(frozen=True)
class SolverVerdict:
    """What the solver alone says: ``status`` one of "converged", "iteration_limit_small_change",
    "not_converged", with the solver's ``message``."""

    status: str
    message: str = ""

    @classmethod
    def from_history(cls, converged: bool, message: str, history, config: HealthConfig) -> "SolverVerdict":
        """A solver's verdict from its convergence flag and its cost after every accepted step:
        stopped at the iteration limit on a plateau is ``iteration_limit_small_change``."""
        if converged:
            return cls("converged", message)
        window = config.small_change_window
        if len(history) > window and history[-1] > 0:
            change = (history[-1 - window] - history[-1]) / history[-1]
            if change < config.small_change:
                return cls("iteration_limit_small_change",
                           f"{message}; the cost changed by {100 * change:.2g}% over the last {window} "
                           "iterations")
        return cls("not_converged", message)


@dataclass(frozen=True)
class Assessment:
    """A recording's status (see the module docstring), why, and which frames are not trusted."""

    status: str
    message: str
    frame_flags: np.ndarray  # (F,) bits NOT_SOLVED | REPROJECTION_OUTLIER | FEW_VIEWS

    @property
    def frame_ok(self) -> np.ndarray:
        return self.frame_flags == 0


def assess(verdict: SolverVerdict, solved: np.ndarray, errors_px: np.ndarray, multiview_fraction: np.ndarray,
           image_diagonal_px: float, config: HealthConfig = HealthConfig()) -> Assessment:
    """Health-check one recording.

    Args:
        verdict: the solver's own verdict.
        solved: (F,) frames the method reconstructed.
        errors_px: (C, F, K) reprojection error of every observation (NaN where none).
        multiview_fraction: (F,) fraction of the frame's observed markers seen by 2+ cameras.
        image_diagonal_px: the median image diagonal of the cameras.
    """
    solved = np.asarray(solved, bool)
    F = solved.shape[0]
    flags = np.where(solved, 0, NOT_SOLVED)
    frame_error = _frame_medians(errors_px)
    with np.errstate(invalid="ignore"):
        typical = np.nanmedian(frame_error[solved]) if np.isfinite(frame_error[solved]).any() else np.nan
        outlier = solved & (frame_error > config.outlier_ratio * typical) & (
            frame_error > typical + config.outlier_margin_px)
        few_views = solved & (np.asarray(multiview_fraction) < config.min_multiview_fraction)
    flags = flags | np.where(outlier, REPROJECTION_OUTLIER, 0) | np.where(few_views, FEW_VIEWS, 0)
    held = [verdict.status]  # every status whose condition holds (the first in PRECEDENCE names it)
    reasons = [] if verdict.status == "converged" else [(verdict.status, verdict.message)]  # (status, why)
    median = median_reprojection_error(errors_px)
    limit = config.max_median_reprojection * image_diagonal_px
    if median > limit:
        held.append("reprojection_too_large")
        reasons.append(("reprojection_too_large",
                        f"median reprojection error {median:.4g} px > {limit:.3g} px "
                        f"({100 * config.max_median_reprojection:g}% of the image diagonal); a calibration "
                        "in the wrong unit, keypoints of another rig, or of another person in some cameras?"))
    flagged = flags != 0
    fraction = float(flagged.mean()) if F else 1.0
    if fraction > config.warn_flagged_fraction:
        parts = [f"{int(n)} {what}" for n, what in (
            ((flags & NOT_SOLVED).astype(bool).sum(), "not solved"),
            ((flags & REPROJECTION_OUTLIER).astype(bool).sum(), "reprojection outliers of the rest"),
            ((flags & FEW_VIEWS).astype(bool).sum(), "seen by fewer than two cameras")) if n]
        which = ["frames_flagged"] + (["too_many_frames_flagged"] if fraction > config.max_flagged_fraction else [])
        held += which
        reasons.append((prevailing(which), f"{int(flagged.sum())} of {F} frames not trusted ({fraction:.0%}): "
                        + ", ".join(parts) + _frame_ranges(flagged)))
    reasons.sort(key=lambda r: PRECEDENCE.index(r[0]))
    return Assessment(prevailing(held), "; ".join(f"{s}: {why}" if why else s for s, why in reasons), flags)


def prevailing(statuses: Iterable[str]) -> str:
    """Of ``statuses`` (each one's condition holds), the one first in :data:`PRECEDENCE`, which names
    the recording ("converged" for none).

    Raises:
        ValueError: for a name that is not a status.
    """
    statuses = list(statuses)
    unknown = [s for s in statuses if s not in PRECEDENCE]
    if unknown:
        raise ValueError(f"statuses: expected names of {list(PRECEDENCE)}, got {unknown}")
    return min(statuses, key=PRECEDENCE.index, default="converged")


def median_reprojection_error(errors_px: np.ndarray) -> float:
    """(C, F, K) reprojection errors px (NaN where not observed) -> the recording's median, px, over its
    frames of each frame's mean over its observations (the ``reprojection_error_px`` diagnostic; NaN:
    none observed). A fit that followed another person in half the frames is off by hundreds of px
    there in the cameras that saw the right one, which the median of single observations misses."""
    frame_mean = mean_over_keypoints(errors_px)
    seen = frame_mean[np.isfinite(frame_mean)]
    return float(np.median(seen)) if seen.size else np.nan


def recording_fit(model: ArmHandModel, rig: CameraRig, name: str, keypoints: Keypoints2D, q: np.ndarray,
                  scales: np.ndarray, offsets: np.ndarray, verdict: SolverVerdict, *, solved: np.ndarray,
                  diagnostics: Mapping[str, np.ndarray] = {}, config: HealthConfig = HealthConfig(),
                  held: Sequence[str] = ()) -> RecordingFit:
    """A recording's reconstruction as both methods report it: the coordinates (F, n_coordinates),
    the same reprojection diagnostics (over keypoints with confidence >= REPORTED_MIN_CONFIDENCE),
    the health checks, the method's own per-frame ``diagnostics`` and the ``held`` coordinates.

    Diagnostics added: "reprojection_error_px" (mean over the frame's observations: its median
    over the frames is the one the status checks, :func:`median_reprojection_error`),
    "n_observations", "multiview_fraction" (of the observed markers, those seen by 2+ cameras) and
    "frame_flags" (bits NOT_SOLVED, REPROJECTION_OUTLIER, FEW_VIEWS).
    """
    errors = reprojection_errors(model, rig, q, scales, offsets, keypoints,
                                 min_confidence=REPORTED_MIN_CONFIDENCE)
    observed = keypoints.observed(REPORTED_MIN_CONFIDENCE)
    views = observed.sum(axis=0)  # (F, K) cameras seeing each keypoint
    seen = (views >= 1).sum(axis=1)
    multiview = np.where(seen > 0, (views >= 2).sum(axis=1) / np.maximum(seen, 1), 0.0)
    diagonal = float(np.median([np.hypot(*camera.image_size) for camera in rig]))
    assessment = assess(verdict, solved, errors, multiview, diagonal, config)
    cameras = camera_reprojection_warnings(model, rig, q, scales, offsets, keypoints, errors, config)
    return with_warnings(RecordingFit(
        name=name, times=keypoints.times, coordinates=q, coordinate_names=model.coordinate_names,
        frame_ok=assessment.frame_ok,
        diagnostics={"reprojection_error_px": mean_over_keypoints(errors),
                     "n_observations": observed.sum(axis=(0, 2)).astype(float),
                     "multiview_fraction": multiview, "frame_flags": assessment.frame_flags.astype(float),
                     **diagnostics},
        status=assessment.status, message=assessment.message, held=tuple(held)), cameras)


def plausibility_warnings(model: ArmHandModel, fit: RecordingFit, scales: np.ndarray,
                          scale_bounds: tuple[float, float] | None, *,
                          chirality: Sequence[Chirality] = (), pushes: np.ndarray | None = None,
                          scale_sd: np.ndarray | None = None,
                          config: HealthConfig = HealthConfig()) -> tuple[str, ...]:
    """One line per failed plausibility check of one recording (module docstring).

    Args:
        scales: (n_scale_groups,) the participant's scales, ``scale_bounds`` their (low, high)
            when they were fitted (None: given, not checked); ``scale_sd`` their standard
            deviations where estimated (None: not; NaN entries count as 0).
        chirality: what each hand's 3D keypoints show (``hand_chirality``, one per side of the
            model), where known.
        pushes: (F, n_coordinates) where the keypoints push a coordinate out of its limit
            (:func:`limit_pushes`); None: every frame at a limit counts.

    A hand whose keypoints show the other hand comes first (``wrong_side``): the scale, limit and
    jump warnings of such a fit follow from it.
    """
    warnings = []
    for hand in chirality if config.check_chirality else ():
        if hand.side not in (None, hand.expected):
            fix = (f"fit it with the {hand.side} model (--side {hand.side})" if len(model.sides) == 1
                   else "the detector may have swapped the hands")
            warnings.append(f"wrong_side: the {hand.expected} hand's keypoints show a {hand.side} hand "
                            f"(fingers on the {hand.expected} hand's dorsal side in "
                            f"{100 * hand.dorsal_share:.0f}% of {hand.frames} frames); {fix}, or check "
                            "the keypoint map's sides; the warnings after this one may be its consequences")
    adult_low, adult_high = adult_scale_range()
    sds = np.zeros(len(scales)) if scale_sd is None else np.nan_to_num(np.asarray(scale_sd, float))
    for name, s, sd in zip(model.scale_group_names, scales, sds):
        for bound, which in zip(scale_bounds or (), ("lower", "upper")):
            if abs(s - bound) <= 1e-3 * bound:
                warnings.append(f"scale_at_bound: {name} scale {s:.3f} at its {which} bound")
        margin = config.segment_length_sd * sd
        if scale_bounds is not None and not adult_low - margin <= s <= adult_high + margin:
            spread = f" +- {sd:.3f}" if sd > 0 else ""
            warnings.append(f"segment_length: {name} scale {s:.3f}{spread} makes its segments an adult's of "
                            f"{s * MODEL_HEIGHT_M:.2f} m height, outside {ADULT_HEIGHT_M[0]}-{ADULT_HEIGHT_M[1]} m "
                            "(noisy detections lengthen short bones; a detector's joint centres may sit "
                            "elsewhere than the model's markers)")
    at_limit = limit_fractions(model, fit, config, pushes)
    parts = [f"{name} {100 * share:.0f}% at its {which} limit" for name, (share, which) in at_limit.items()
             if share > config.limit_fraction]
    if parts:
        pushed = "" if pushes is None else ", the keypoints pushing beyond it"
        warnings.append(f"joint_at_limit: {', '.join(parts)} of the trusted frames{pushed} (a wrong side or "
                        "keypoint map, or the model's limit narrower than this person's)")
    jumps = frame_jumps(model, fit, config)
    if jumps:
        warnings.append(f"frame_jump: jumps > {config.max_jump_deg:g} deg between consecutive frames "
                        f"({', '.join(f'{name} {n}' for name, n in jumps.items())})")
    return tuple(warnings)


def iteration_limit_warning(fit: RecordingFit, converged: np.ndarray, max_iterations: int, solver: str,
                            setting: str, config: HealthConfig = HealthConfig()) -> str | None:
    """The warning for a per-frame ``solver`` that met its tolerance only where ``converged`` (F,):
    None unless more than ``warn_flagged_fraction`` of the trusted frames reached the limit of
    ``max_iterations`` (``setting``: where a user raises it). Their poses are kept: they passed the
    reprojection checks, but the directions the keypoints leave open may not have settled."""
    trusted = fit.frame_ok
    stopped = trusted & ~np.asarray(converged, bool)
    if not trusted.any() or stopped.sum() <= config.warn_flagged_fraction * trusted.sum():
        return None
    return (f"iteration_limit: the {solver} reached its limit of {max_iterations} iterations before its "
            f"tolerance in {stopped.sum()} of {trusted.sum()} trusted frames{_frame_ranges(stopped)}; their poses "
            "pass the reprojection checks, but coordinates the keypoints leave open may not have settled "
            f"(raise {setting}, or hold the coordinates no keypoint sees)")


def limit_fractions(model: ArmHandModel, fit: RecordingFit, config: HealthConfig = HealthConfig(),
                    pushes: np.ndarray | None = None) -> dict[str, tuple[float, str]]:
    """Coordinate -> (share of the trusted frames within ``limit_margin_deg`` of a limit, "lower" or
    "upper") for the coordinates not held; limits the neutral (resting) pose lies at, e.g. the
    elbow's full extension, are not counted. With ``pushes`` (F, n_coordinates) bool
    (:func:`limit_pushes`), only the frames where the keypoints push the coordinate out."""
    trusted = fit.frame_ok & np.isfinite(fit.coordinates).all(axis=1)
    free = [i for i, n in enumerate(model.coordinate_names) if n not in set(fit.held)]
    if not trusted.any() or not free:
        return {}
    q = fit.coordinates[trusted][:, free]
    pushed = np.ones_like(q, bool) if pushes is None else pushes[trusted][:, free]
    margin = np.where(model.is_translation[free], 0.01, np.radians(config.limit_margin_deg))
    lower, upper = model.lower_limits[free], model.upper_limits[free]
    neutral = model.neutral_coordinates()[free]
    at_lower = np.where(neutral <= lower + margin, 0.0, ((q <= lower + margin) & pushed).mean(axis=0))
    at_upper = np.where(neutral >= upper - margin, 0.0, ((q >= upper - margin) & pushed).mean(axis=0))
    return {model.coordinate_names[i]: (float(max(a, b)), "lower" if a >= b else "upper")
            for i, a, b in zip(free, at_lower, at_upper)}


def limit_pushes(model: ArmHandModel, rig: CameraRig, keypoints: Keypoints2D, fit: RecordingFit,
                 scales: np.ndarray, offsets: np.ndarray, config: HealthConfig = HealthConfig()) -> np.ndarray:
    """(F, n_coordinates) True where a coordinate within ``limit_margin_deg`` of a limit in a
    trusted frame is pushed out by the keypoints: their Gauss-Newton step from the fit
    (:func:`drakehand.model.reprojection.limit_push`, the free coordinates together) leaves the limit
    by more than ``limit_push_sd`` of its standard deviations and ``limit_push_deg`` (translations:
    that in cm). A fit that sits at a limit because the pose is there (a fist's flexion) is not
    pushed; one that the limit holds against the data (the other hand's keypoints) is."""
    q = fit.coordinates
    free = np.array([n not in set(fit.held) for n in model.coordinate_names])
    trusted = fit.frame_ok & np.isfinite(q).all(axis=1)
    margin = np.where(model.is_translation, 0.01, np.radians(config.limit_margin_deg))
    with np.errstate(invalid="ignore"):
        low, high = q <= model.lower_limits + margin, q >= model.upper_limits - margin
    frames = np.flatnonzero(trusted & ((low | high) & free).any(axis=1))
    out = np.zeros(q.shape, bool)
    if not len(frames):
        return out
    step, sd = limit_push(model, rig, np.where(np.isfinite(q), q, 0.0), scales, offsets, keypoints, frames,
                          free=free, min_confidence=REPORTED_MIN_CONFIDENCE)
    least = np.where(model.is_translation, 0.01, np.radians(config.limit_push_deg))
    out_by = np.maximum(config.limit_push_sd * sd, least)
    with np.errstate(invalid="ignore"):
        out[frames] = ((low & (step < -out_by)) | (high & (step > out_by)))[frames]
    return out


def trusted_steps(model: ArmHandModel, fit: RecordingFit, values: np.ndarray | None = None
                  ) -> tuple[list[int], np.ndarray]:
    """The rotations not held (coordinate indices) and their absolute changes (P, R) rad between the
    P pairs of consecutive trusted frames of ``fit``: of its coordinates, or of ``values`` (F, n)
    over the same pairs (a truth, say)."""
    trusted = fit.frame_ok & np.isfinite(fit.coordinates).all(axis=1)
    consecutive = trusted[1:] & trusted[:-1]
    rotations = [i for i, n in enumerate(model.coordinate_names)
                 if n not in set(fit.held) and not model.is_translation[i]]
    of = fit.coordinates if values is None else np.asarray(values, float)
    return rotations, np.abs(np.diff(of[:, rotations], axis=0))[consecutive]


def frame_jumps(model: ArmHandModel, fit: RecordingFit, config: HealthConfig = HealthConfig()) -> dict[str, int]:
    """Rotation -> number of changes larger than ``max_jump_deg`` between consecutive trusted
    frames, for the rotations not held that jump at all."""
    rotations, step = trusted_steps(model, fit)
    if not step.size:
        return {}
    jumps = (step > np.radians(config.max_jump_deg)).sum(axis=0)
    return {model.coordinate_names[i]: int(n) for i, n in zip(rotations, jumps) if n}


@dataclass(frozen=True)
class CameraCoverage:
    """What each camera's keypoints cover, as read (before screening): per camera (C,) the
    keypoints observed, those of them outside the calibrated image (beyond one pixel), the largest
    u and v (C, 2) px, and the frames from its first to its last detection (0: none)."""

    names: tuple[str, ...]
    image_sizes: tuple[tuple[int, int], ...]
    observed: np.ndarray
    outside: np.ndarray
    reach: np.ndarray
    span: np.ndarray

    @classmethod
    def of(cls, rig: CameraRig, keypoints: Keypoints2D) -> "CameraCoverage":
        """Of ``keypoints`` (C, F, K) in the rig's camera order."""
        if tuple(rig.names) != tuple(keypoints.camera_names):
            raise ValueError(f"keypoints cameras {list(keypoints.camera_names)} differ from the rig's "
                             f"{list(rig.names)}")
        uv = keypoints.uv
        seen = keypoints.observed() & np.isfinite(uv).all(axis=-1)  # (C, F, K)
        size = np.array([camera.image_size for camera in rig], float)[:, None, None, :]
        with np.errstate(invalid="ignore"):
            outside = ((uv < -1.0) | (uv > size + 1.0)).any(axis=-1) & seen
        reach = np.array([np.nanmax(uv[c][seen[c]], axis=0) if seen[c].any() else [np.nan, np.nan]
                          for c in range(len(rig))])
        any_frame = seen.any(axis=-1)  # (C, F)
        span = np.array([np.ptp(np.flatnonzero(f)) + 1 if f.any() else 0 for f in any_frame])
        return cls(tuple(rig.names), tuple(tuple(c.image_size) for c in rig), seen.sum(axis=(1, 2)),
                   outside.sum(axis=(1, 2)), reach, span)


def camera_warnings(coverage: CameraCoverage, config: HealthConfig = HealthConfig()) -> tuple[str, ...]:
    """One line per camera check a recording's keypoints fail, naming the camera (module docstring)."""
    warnings = []
    for c, name in enumerate(coverage.names):
        if coverage.observed[c] == 0:
            warnings.append(f"camera_empty: camera '{name}' saw no keypoint in any frame (a file without "
                            "detections, a covered camera, or another recording's camera?)")
            continue
        share = coverage.outside[c] / coverage.observed[c]
        if share > config.max_outside_image_fraction:
            (width, height), (u, v) = coverage.image_sizes[c], coverage.reach[c]
            warnings.append(f"camera_outside_image: camera '{name}': {share:.0%} of its keypoints lie outside its "
                            f"calibrated {width}x{height} image (they reach u {u:.0f}, v {v:.0f} px): is the "
                            "calibration's image size the video's?")
    seen = np.flatnonzero(coverage.span > 0)
    for c in seen:  # against the median camera (of two: the other one)
        spans = coverage.span[seen] if len(seen) > 2 else coverage.span[[o for o in seen if o != c]]
        if not len(spans):
            continue
        typical = float(np.median(spans))
        ratio = coverage.span[c] / typical
        if ratio >= config.frame_span_ratio or ratio <= 1 / config.frame_span_ratio:
            warnings.append(f"frame_rate: camera '{coverage.names[c]}' has detections over {coverage.span[c]} "
                            f"frames where the cameras' span a median {typical:.0f} ({ratio:.2f}x): "
                            "recorded at another frame rate, or cut? (every camera is read at one fps)")
    return tuple(warnings)


def camera_reprojection_warnings(model: ArmHandModel, rig: CameraRig, q: np.ndarray, scales: np.ndarray,
                                 offsets: np.ndarray, keypoints: Keypoints2D, errors: np.ndarray,
                                 config: HealthConfig = HealthConfig()) -> tuple[str, ...]:
    """A camera whose keypoints the reconstruction reprojects far worse than the other cameras' (its
    median error over ``camera_error_ratio`` x the median camera's and over it + ``outlier_margin_px``),
    named, with a likely cause where one reprojects far better: its rotation transposed (written
    camera-to-world), or its name swapped with another camera's.

    Args:
        q, scales, offsets: the reconstruction; errors: (C, F, K) its reprojection errors px.
    """
    counts = np.isfinite(errors).sum(axis=(1, 2))
    medians = np.array([np.median(e[np.isfinite(e)]) if n >= 20 else np.nan for e, n in zip(errors, counts)])
    observed = keypoints.observed(REPORTED_MIN_CONFIDENCE)
    reconstructed = observed & np.isfinite(q).all(axis=1)[None, :, None]
    behind = (reconstructed & ~np.isfinite(errors)).sum(axis=(1, 2)) / np.maximum(reconstructed.sum(axis=(1, 2)), 1)
    warnings = [f"camera_reprojection: camera '{rig.names[c]}' sees {behind[c]:.0%} of its keypoints on points "
                "the reconstruction puts behind it: its pose (a camera at the origin, a translation's sign)?"
                for c in np.flatnonzero(behind > 0.5)]
    if np.isfinite(medians).sum() < 3:  # with two cameras, which one is wrong cannot be told
        return tuple(warnings)
    typical = float(np.nanmedian(medians))
    bad = [c for c in range(len(rig)) if medians[c] > max(config.camera_error_ratio * typical,
                                                          typical + config.outlier_margin_px)]
    if not bad:
        return tuple(warnings)
    positions = marker_positions(model, q, scales, offsets, keypoints.keypoint_names)

    def median_error(camera, c: int) -> float:
        uv = project_positions(CameraRig((camera,)), positions)[0]
        error = np.linalg.norm(uv - keypoints.uv[c], axis=-1)[observed[c]]
        error = error[np.isfinite(error)]
        return float(np.median(error)) if error.size >= 20 else np.inf

    explained = set()
    for c in bad:
        if c in explained:  # (named with the camera it was swapped with)
            continue
        camera = rig.cameras[c]
        line = (f"camera_reprojection: camera '{camera.name}' reprojects a median {medians[c]:.1f} px where the "
                f"median camera's is {typical:.1f} px: its calibration (pose, intrinsics) or its keypoints?")
        transposed = median_error(replace(camera, R_CW=camera.R_CW.T), c)
        swaps = {d: max(median_error(rig.cameras[d], c), median_error(camera, d)) for d in range(len(rig)) if d != c}
        d = min(swaps, key=swaps.get)
        if swaps[d] < 0.5 * medians[c] and swaps[d] < config.camera_error_ratio * typical and swaps[d] < transposed:
            other = rig.cameras[d].name
            line = (f"camera_reprojection: cameras '{camera.name}' and '{other}' reproject a median "
                    f"{medians[c]:.1f} and {medians[d]:.1f} px where the median camera's is {typical:.1f} px; "
                    f"with their calibrations swapped {swaps[d]:.1f} px: their names swapped in the calibration?")
            explained.add(d)
        elif transposed < 0.5 * medians[c] and transposed < config.camera_error_ratio * typical:
            line += (f" With its rotation transposed it reprojects a median {transposed:.1f} px: written "
                     "camera-to-world?")
        warnings.append(line)
    return tuple(warnings)


def camera_disagreement_warnings(names: Sequence[str], changes: np.ndarray | None = None,
                                 moves: np.ndarray | None = None, *, refined: bool = False,
                                 time_shifts: Mapping[str, int] | None = None,
                                 config: HealthConfig = HealthConfig()) -> tuple[str, ...]:
    """The cameras the keypoints place elsewhere than the calibration: those a refinement moved (or,
    ``refined`` False, would move) by more than ``camera_change_sd`` of the calibration's prior
    standard deviations and ``camera_change_ratio`` times the other cameras' median change (a camera
    that disagrees with the rest: on a real rig every camera moves a little with the detector's own
    errors), and those whose keypoints match the body best some frames apart. Where a refinement
    moved most cameras beyond their priors, one line says so (``refined`` only).

    Args:
        names: (C,) the cameras.   changes: (C, 3) each camera's change: rotation (deg), centre
            (mm), focal length (%).   moves: (C,) its largest change in prior standard deviations
            (None, both: no camera's pose is judged).
        refined: the fit refined the cameras (else the change is what a refinement would make).
        time_shifts: camera -> the time offset (frames) its keypoints look to have, for the cameras
            that look unsynchronised (the fit did not estimate offsets).
    """
    lines = []
    moves = np.zeros(0) if moves is None else np.asarray(moves, float)
    others = np.array([np.median(np.delete(moves, c)) if len(moves) > 1 else 0.0 for c in range(len(moves))])
    beyond = moves > config.camera_change_sd
    if refined and beyond.sum() > len(moves) / 2:
        median = np.median(changes, axis=0)
        lines.append(f"camera_disagrees: the refinement moved {beyond.sum()} of {len(moves)} cameras beyond the "
                     f"calibration's priors (median {median[0]:.1f} deg, {median[1]:.0f} mm): a calibration off as "
                     "a whole, or the keypoints' own errors?")
    for c in np.flatnonzero(beyond & (moves > config.camera_change_ratio * others)):
        rotation, centre, focal = changes[c]
        what = f"rotated {rotation:.1f} deg, moved {centre:.0f} mm, focal length {focal:+.1f} %"
        lines.append(f"camera_disagrees: camera '{names[c]}' {what} by the fit, beyond the calibration's priors"
                     if refined else
                     f"camera_disagrees: camera '{names[c]}' would be {what} by a refinement, beyond the "
                     "calibration's priors ([end_to_end] refine_cameras = true, --refine-cameras)")
    for name, d in (time_shifts or {}).items():
        frames = f"{abs(d)} frame{'s' if abs(d) != 1 else ''} {'late' if d < 0 else 'early'}"
        lines.append(f"camera_disagrees: camera '{name}' matches the body best {frames} (time offset {d:+d}): "
                     "not synchronised? "
                     "([end_to_end] sync = \"auto\", --sync auto)")
    return tuple(lines)


def with_warnings(fit: RecordingFit, warnings: Sequence[str]) -> RecordingFit:
    """``fit`` carrying ``warnings``: its status "implausible" where that prevails (:data:`PRECEDENCE`:
    over "converged" only), its message extended."""
    if not warnings:
        return fit
    status = prevailing((fit.status, "implausible"))
    message = "; ".join([m for m in (fit.message, "implausible: " + "; ".join(warnings)) if m])
    return replace(fit, status=status, message=message, warnings=tuple(fit.warnings) + tuple(warnings))


def _frame_medians(errors_px: np.ndarray) -> np.ndarray:
    """(C, F, K) -> (F,) median over each frame's observations (NaN where none)."""
    per_frame = np.moveaxis(errors_px, 1, 0).reshape(errors_px.shape[1], -1)
    out = np.full(per_frame.shape[0], np.nan)
    has = np.isfinite(per_frame).any(axis=1)
    out[has] = nanmedian(per_frame[has], axis=1)
    return out


def _frame_ranges(mask: np.ndarray, most: int = 4) -> str:
    """' (frames 3-9, 120-239)' for the first runs of True."""
    edges = np.flatnonzero(np.diff(np.r_[0, mask.astype(int), 0]))
    runs = list(zip(edges[::2], edges[1::2] - 1))
    if not runs:
        return ""
    text = ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in runs[:most])
    return f" (frames {text}{', ...' if len(runs) > most else ''})"


def with_standard_deviations(model: ArmHandModel, fit: RecordingFit, sd: np.ndarray, health: HealthConfig):
    """``fit`` with its coordinates' standard deviations (F, n_coordinates; NaN in untrusted
    frames) and the per-frame count of rotations above ``health.max_coordinate_sd_deg``; and the
    rotations above it in more than ``health.warn_flagged_fraction`` of the trusted frames."""
    sd = np.where(fit.frame_ok[:, None], sd, np.nan)
    with np.errstate(invalid="ignore"):
        above = (np.degrees(sd) > health.max_coordinate_sd_deg) & ~model.is_translation
    trusted = max(int(fit.frame_ok.sum()), 1)
    uncertain = [model.coordinate_names[i] for i in np.flatnonzero(above.sum(axis=0) > health.warn_flagged_fraction
                                                                   * trusted)]
    fit = replace(fit, coordinate_sd=sd, diagnostics={**fit.diagnostics, "n_uncertain_coordinates": above.sum(axis=1)})
    return fit, uncertain


def uncertain_coordinates_message(recording: str, uncertain: list[str], health: HealthConfig) -> str:
    """The report's line naming the rotations :func:`with_standard_deviations` found uncertain."""
    return (f"{recording}: standard deviation above {health.max_coordinate_sd_deg:g} deg in more than "
            f"{100 * health.warn_flagged_fraction:g} % of the frames: {', '.join(uncertain)}")
