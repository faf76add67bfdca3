"""The two-stage method end to end: triangulate, filter, scale, then inverse kinematics per frame.

``fit_two_stage`` takes the model, the rig and the recordings of one participant (keypoints named
after model markers, see ``Keypoints2D.to_markers``) and returns a
:class:`drakehand.result.Reconstruction`, the same type the end-to-end fit returns.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Mapping

import numpy as np
from threadpoolctl import threadpool_limits

from drakehand.base.forked_map import map_in_groups
from drakehand.camera import CameraRig
from drakehand.health import (
    CameraCoverage,
    HealthConfig,
    SolverVerdict,
    camera_warnings,
    iteration_limit_warning,
    limit_pushes,
    plausibility_warnings,
    recording_fit,
    uncertain_coordinates_message,
    with_standard_deviations,
    with_warnings,
)
from drakehand.keypoints import Keypoints2D
from drakehand.model import ArmHandModel
from drakehand.model.chirality import hand_chirality
from drakehand.model.keypoint_placement import offset_covariances
from drakehand.model.observability import held_coordinates, held_scales
from drakehand.model.priors import PARTICIPANT_PRIORS, ParticipantPriors
from drakehand.model.reprojection import mean_over_keypoints
from drakehand.result import Reconstruction, RecordingFit, SolverReport, status_summary
from drakehand.side_assignment import assign_sides, swap_groups
from drakehand.two_stage.filtering import FilterConfig, filter_trajectories
from drakehand.two_stage.inverse_kinematics import (
    IKConfig,
    IKSolution,
    continuity_pull,
    initial_poses,
    marker_weight_vector,
    solve_ik_together,
)
from drakehand.two_stage.scaling import ScalingConfig, fit_scales
from drakehand.two_stage.triangulation import Triangulation, TriangulationConfig, triangulate
from drakehand.two_stage.uncertainty import ik_coordinate_covariance, triangulation_covariance


@dataclass(frozen=True)
class TwoStageConfig:
    """The sections of the two-stage method, each with its own defaults; ``undo_side_swaps``: with
    two arms, undo a camera's left-right label swaps against a first triangulation
    (``drakehand.side_assignment``) and triangulate again; ``uncertainty``: every coordinate's
    standard deviation per frame, from the triangulated points' covariance through the IK
    (``drakehand.two_stage.uncertainty``), with ``priors.offset_sd_m`` the spread of where a model
    marker sits relative to its keypoint (m per axis), ``priors.tip_across_sd_m`` across a
    fingertip's axis (``drakehand.model.keypoint_placement``); ``priors``: the participant priors
    both methods share (``drakehand.model.priors``; the scaling reads their ratio priors);
    ``workers``: processes that share the recordings' own steps (triangulation, filtering, IK
    starts, IK, standard deviations; ``drakehand.base.forked_map``), the same results as in one;
    the scaling, which needs all recordings at once, stays in this process."""

    triangulation: TriangulationConfig = field(default_factory=TriangulationConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    scaling: ScalingConfig = field(default_factory=ScalingConfig)
    ik: IKConfig = field(default_factory=IKConfig)
    undo_side_swaps: bool = True
    uncertainty: bool = True
    priors: ParticipantPriors = field(default_factory=lambda: PARTICIPANT_PRIORS)
    workers: int = 1

    def __post_init__(self):
        if not (isinstance(self.workers, int) and self.workers >= 1):
            raise ValueError(f"workers: expected an integer >= 1, got {self.workers!r}")


@dataclass(frozen=True)
class TwoStageStages:
    """Intermediate products per recording, for inspection and reuse: the keypoints the stages read
    (screened, left-right swaps undone), their triangulation and the filtered targets."""

    triangulations: Mapping[str, Triangulation]
    targets: Mapping[str, np.ndarray]  # (F, K, 3) filtered, m
    stage_seconds: Mapping[str, float]
    keypoints: Mapping[str, Keypoints2D]


@dataclass(frozen=True)
class PreparedRecording:
    """One recording's first stage, before the participant's scaling: its screened keypoints (left-
    right swaps undone), the screening counts, the triangulation, the filtered targets (F, K, 3) m,
    the IK's starting pose (n_coordinates,), the coordinates held (n_coordinates,) bool, and what
    each camera's keypoints covered as read (for the camera checks, ``drakehand.health``)."""

    keypoints: Keypoints2D
    screening: dict
    triangulation: Triangulation
    targets: np.ndarray
    start: np.ndarray
    held: np.ndarray
    seconds: Mapping[str, float]
    coverage: CameraCoverage | None = None


def prepare_recording(model: ArmHandModel, rig: CameraRig, keypoints: Keypoints2D,
                      config: TwoStageConfig = TwoStageConfig()) -> PreparedRecording:
    """Screen, triangulate (undoing left-right label swaps), filter, and find what the targets
    cannot determine and where the IK starts: the part of the two-stage method each recording does
    alone (``fit_two_stage`` does it for those it is not given)."""
    return prepare_recordings(model, rig, {"": keypoints}, config)[""]


def prepare_recordings(model: ArmHandModel, rig: CameraRig, recordings: Mapping[str, Keypoints2D],
                       config: TwoStageConfig = TwoStageConfig()) -> dict[str, PreparedRecording]:
    """:func:`prepare_recording` of several recordings (name -> keypoints, the same keypoints in
    each), their IK starts found in one batch (the same as one by one)."""
    if not recordings:
        return {}
    marker_names = _common_keypoints(kp.keypoint_names for kp in recordings.values())
    if config.workers > 1 and len(recordings) > 1:
        one = replace(config, workers=1)
        frames = [kp.n_frames for kp in recordings.values()]
        return dict(map_in_groups(lambda group: list(prepare_recordings(model, rig, dict(group), one).items()),
                                  list(recordings.items()), config.workers, frames))
    prepared, neutral = {}, []
    with threadpool_limits(limits=1):
        for name, keypoints in recordings.items():
            keypoints.check_usable(rig, config.triangulation.min_confidence, name)
            coverage = CameraCoverage.of(rig, keypoints)
            keypoints, screening = keypoints.screened(rig)
            t0 = time.perf_counter()
            triangulation = triangulate(rig, keypoints, config.triangulation)
            if config.undo_side_swaps and swap_groups(model, marker_names):  # two arms: undo label swaps
                assignment = assign_sides(model, rig, keypoints, triangulation.points)
                screening["n_side_swaps"] = assignment.swaps_per_frame
                if assignment.swaps_per_frame.any():
                    keypoints = assignment.keypoints
                    triangulation = triangulate(rig, keypoints, config.triangulation)
            t1 = time.perf_counter()
            points = filter_trajectories(triangulation.points, keypoints.fps, config.filter)
            t2 = time.perf_counter()
            # What the triangulated markers cannot determine is held (drakehand.model.observability):
            # coordinates no marker measures at their neutral value, those held for trading against
            # others (the thorax against the shoulder) at a first estimate, a rigid fit of the model to
            # the recording's best-observed frame (its start, below).
            seen = np.isfinite(points).all(axis=-1).mean(axis=0) >= 0.1
            observed = [m for m, s in zip(marker_names, seen) if s]
            held, at_neutral = held_coordinates(model, model.default_scales(), model.default_offsets(), observed,
                                                at_neutral=True)
            prepared[name] = PreparedRecording(keypoints, screening, triangulation, points, None, held,
                                               {"triangulation": t1 - t0, "filter": t2 - t1}, coverage)
            neutral.append(at_neutral)
        weights = marker_weight_vector(model, marker_names, config.ik.marker_weights)
        best = [r.targets[int(np.argmax(np.isfinite(r.targets).all(axis=-1).sum(axis=1)))] for r in prepared.values()]
        starts = initial_poses(model, best, marker_names, model.default_scales(), model.default_offsets(), weights,
                               neutral=neutral)
    return {name: replace(r, start=start) for (name, r), start in zip(prepared.items(), starts)}


def _common_keypoints(names) -> tuple[str, ...]:
    """The keypoint names every recording has (in order), or a ValueError."""
    names = set(names)
    if len(names) != 1:
        raise ValueError("recordings: every recording must have the same keypoints (in order)")
    return next(iter(names))


@dataclass(frozen=True)
class ParticipantScaling:
    """The participant's scales (n_scale_groups,) and marker offsets (n_markers, 3) m, the verdict
    on their fit, the bounds the plausibility checks hold them to (None when they were given), a
    one-line account, the seconds it took and the scales' Gauss-Newton standard deviations (the
    noise's share only; None when the scales were given)."""

    scales: np.ndarray
    offsets: np.ndarray
    verdict: SolverVerdict
    scale_bounds: tuple | None
    message: str
    seconds: float
    scale_sd: np.ndarray | None = None


@dataclass(frozen=True)
class SolvedRecording:
    """One recording's inverse kinematics at the participant's scales: its fit (standard deviations
    and warnings included), the IK's iterations and summed cost, what its uncertainty found (or
    None), and the seconds of the IK and of the standard deviations."""

    fit: RecordingFit
    iterations: int
    cost: float
    uncertain_message: str | None
    seconds: float
    uncertainty_seconds: float


def scale_participant(model: ArmHandModel, prepared: Mapping[str, PreparedRecording],
                      config: TwoStageConfig = TwoStageConfig(), *, scales: np.ndarray | None = None,
                      offsets: np.ndarray | None = None) -> ParticipantScaling:
    """The participant's scales and offsets from its prepared recordings (``fit_scales`` on their
    filtered targets), or ``scales`` / ``offsets`` where given: the step of the two-stage method
    between the recordings' first stage and their inverse kinematics."""
    marker_names = next(iter(prepared.values())).keypoints.keypoint_names
    targets = [r.targets for r in prepared.values()]
    held = [r.held for r in prepared.values()]
    with threadpool_limits(limits=1):
        t0 = time.perf_counter()
        message, verdict, scale_bounds, scale_sd = "given", SolverVerdict("converged"), None, None
        if scales is None:
            seen_anywhere = [m for k, m in enumerate(marker_names)
                             if any((np.isfinite(t[:, k]).all(axis=-1)).mean() >= 0.1 for t in targets)]
            unmeasured = held_scales(model, model.default_scales(), model.default_offsets(), seen_anywhere,
                                     np.logical_and.reduce(held))
            scale_bounds = config.scaling.scale_bounds
            scaled = fit_scales(model, targets, marker_names, config.scaling, priors=config.priors,
                                starts=[r.start for r in prepared.values()], held=held, held_scales=unmeasured,
                                views_per_recording=[r.triangulation.n_cameras_used for r in prepared.values()])
            scales, scale_sd = scaled.scales, scaled.scale_sd
            offsets = scaled.offsets if offsets is None else offsets
            fixed = [g for g, h in zip(model.scale_group_names, unmeasured) if h]
            message = (f"fitted on {scaled.n_frames} frames, RMS {scaled.rms_error_mm:.1f} mm"
                       + ("" if scaled.converged else " (did not converge)")
                       + (f"; held at 1: {', '.join(fixed)}" if fixed else ""))
            if not scaled.converged:
                verdict = SolverVerdict("not_converged", f"scaling did not converge in {scaled.iterations} "
                                        "iterations")
        offsets = model.default_offsets() if offsets is None else np.asarray(offsets, float)
        return ParticipantScaling(np.asarray(scales, float), offsets, verdict, scale_bounds, message,
                                  time.perf_counter() - t0, scale_sd)


def solve_recording(model: ArmHandModel, rig: CameraRig, name: str, prepared: PreparedRecording,
                    scaling: ParticipantScaling, config: TwoStageConfig = TwoStageConfig(),
                    health: HealthConfig = HealthConfig()) -> SolvedRecording:
    """One recording's inverse kinematics per frame at the participant's scales, its coordinates'
    standard deviations (``config.uncertainty``) and health: the two-stage method's last step,
    which each recording does alone."""
    return solve_recordings(model, rig, {name: prepared}, scaling, config, health)[name]


def solve_recordings(model: ArmHandModel, rig: CameraRig, prepared: Mapping[str, PreparedRecording],
                     scaling: ParticipantScaling, config: TwoStageConfig = TwoStageConfig(),
                     health: HealthConfig = HealthConfig()) -> dict[str, SolvedRecording]:
    """:func:`solve_recording` of several prepared recordings (by name), their inverse kinematics
    solved together (``solve_ik_together``: the same as one by one)."""
    if not prepared:
        return {}
    scales, offsets = scaling.scales, scaling.offsets
    marker_names = _common_keypoints(r.keypoints.keypoint_names for r in prepared.values())
    if config.workers > 1 and len(prepared) > 1:
        one = replace(config, workers=1)
        frames = [len(r.targets) for r in prepared.values()]
        return dict(map_in_groups(lambda group: list(solve_recordings(model, rig, dict(group), scaling, one,
                                                                      health).items()),
                                  list(prepared.items()), config.workers, frames))
    with threadpool_limits(limits=1):
        solutions = solve_ik_together(model, [r.targets for r in prepared.values()], marker_names, scales, offsets,
                                      config.ik, q_starts=[r.start for r in prepared.values()],
                                      held=[r.held for r in prepared.values()])
        return {name: _finish_recording(model, rig, name, recording, scaling, config, health, solution)
                for (name, recording), solution in zip(prepared.items(), solutions)}


def _finish_recording(model: ArmHandModel, rig: CameraRig, name: str, prepared: PreparedRecording,
                      scaling: ParticipantScaling, config: TwoStageConfig, health: HealthConfig,
                      solution: IKSolution) -> SolvedRecording:
    """A recording's fit from its IK solution: health, standard deviations, warnings."""
    keypoints, targets, held = prepared.keypoints, prepared.targets, prepared.held
    marker_names = keypoints.keypoint_names
    scales, offsets = scaling.scales, scaling.offsets
    fit = recording_fit(
        model, rig, name, keypoints, solution.q, scales, offsets, scaling.verdict, solved=solution.ok,
        config=health, held=[model.coordinate_names[i] for i in np.flatnonzero(held)],
        diagnostics={
            **prepared.screening,
            "marker_error_mm": solution.rms_error_mm,
            "n_markers": solution.n_markers,
            "iterations": solution.iterations,
            "ik_converged": solution.converged.astype(float),  # (1: the IK met its tolerance in the frame)
            "triangulation_error_px": mean_over_keypoints(prepared.triangulation.reprojection_error_px[None])})
    uncertain_message = None
    t0 = time.perf_counter()
    if config.uncertainty:
        marker_spread = offset_covariances(model.table, config.priors.offset_sd_m, config.priors.tip_across_sd_m)[
            model.marker_index(list(marker_names))]
        target_cov, _ = triangulation_covariance(rig, keypoints, prepared.triangulation,
                                                 weight_by_confidence=config.triangulation.weight_by_confidence)
        cov = ik_coordinate_covariance(model, solution.q, targets, target_cov, marker_names, scales, offsets,
                                       marker_weight_vector(model, marker_names, config.ik.marker_weights),
                                       held, marker_spread=marker_spread, pull=continuity_pull(model, config.ik),
                                       pull_window=config.ik.continuity_window)
        with np.errstate(invalid="ignore"):
            fit, uncertain = with_standard_deviations(model, fit, np.sqrt(np.einsum("fii->fi", cov)), health)
        if uncertain:
            uncertain_message = uncertain_coordinates_message(name, uncertain, health)
    stopped = iteration_limit_warning(fit, solution.converged, config.ik.max_iterations, "inverse kinematics",
                                      "[two_stage.ik] max_iterations", health)
    fit = with_warnings(fit, plausibility_warnings(
        model, fit, scales, scaling.scale_bounds, config=health, scale_sd=scaling.scale_sd,
        pushes=limit_pushes(model, rig, keypoints, fit, scales, offsets, health),
        chirality=[hand_chirality(model, targets, marker_names, side) for side in model.sides]) + (
        (stopped,) if stopped else ()) + (camera_warnings(prepared.coverage, health) if prepared.coverage else ()))
    return SolvedRecording(fit, int(solution.iterations.sum()), float(np.nansum(solution.cost)), uncertain_message,
                           solution.seconds, time.perf_counter() - t0)


def fit_two_stage(model: ArmHandModel, rig: CameraRig, recordings: Mapping[str, Keypoints2D],
                  config: TwoStageConfig = TwoStageConfig(), *, participant: str = "participant",
                  scales: np.ndarray | None = None, offsets: np.ndarray | None = None,
                  health: HealthConfig = HealthConfig(), return_stages: bool = False,
                  prepared: Mapping[str, PreparedRecording] | None = None,
                  scaling: ParticipantScaling | None = None, solved: Mapping[str, SolvedRecording] | None = None
                  ) -> Reconstruction | tuple[Reconstruction, TwoStageStages]:
    """Reconstruct every recording of one participant with the two-stage method.

    Args:
        model: the arm + hand model.
        rig: the cameras, in the keypoints' camera order.
        recordings: name -> keypoints named after model markers.
        config: options of every stage.
        scales, offsets: use these instead of fitting them (e.g. known ground truth).
        health: the checks a recording passes before it is called converged (``drakehand.health``).
        return_stages: also return the stages' keypoints, triangulations and filtered targets.
        prepared, scaling, solved: steps done elsewhere (e.g. in parallel on a cluster), the rest
            done here: recordings' first stage by name (``prepare_recording``), the participant's
            scaling from all of them (``scale_participant``; it replaces ``scales``/``offsets``),
            and recordings' inverse kinematics by name at that scaling (``solve_recording``; used
            only with the ``scaling`` they were solved at).

    Keypoints far outside their image are rejected first and scores above 1 count as 1
    (``Keypoints2D.screened``; the counts are per-frame diagnostics). Frames that fail (too few
    triangulated markers, IK error above ``config.ik.max_rms_error_mm``) are NaN, never filled.
    """
    if not recordings:
        raise ValueError("recordings: expected at least one recording")
    marker_names = _common_keypoints(kp.keypoint_names for kp in recordings.values())
    unknown = [k for k in marker_names if k not in model.marker_names]
    if unknown:
        raise ValueError(f"keypoints {unknown} are not model markers (map them with "
                         "Keypoints2D.to_markers first)")
    start = time.perf_counter()
    prepared, solved = dict(prepared or {}), dict(solved or {}) if scaling is not None else {}
    # s, of the steps done elsewhere: the report's seconds are those of the whole method
    elsewhere = (sum(sum(prepared[n].seconds.values()) for n in recordings if n in prepared)
                 + (scaling.seconds if scaling is not None else 0.0)
                 + sum(solved[n].seconds + solved[n].uncertainty_seconds for n in recordings if n in solved))
    prepared.update(prepare_recordings(model, rig, {n: kp for n, kp in recordings.items() if n not in prepared},
                                       config))
    prepared = {n: prepared[n] for n in recordings}
    if scaling is None:
        scaling = scale_participant(model, prepared, config, scales=scales, offsets=offsets)
    solved.update(solve_recordings(model, rig, {n: prepared[n] for n in recordings if n not in solved}, scaling,
                                   config, health))
    seconds = {"triangulation": sum(r.seconds["triangulation"] for r in prepared.values()),
               "filter": sum(r.seconds["filter"] for r in prepared.values()), "scaling": scaling.seconds,
               "ik": sum(solved[n].seconds for n in recordings),
               "uncertainty": sum(solved[n].uncertainty_seconds for n in recordings)}
    fits = [solved[n].fit for n in recordings]
    uncertain_messages = [solved[n].uncertain_message for n in recordings if solved[n].uncertain_message]
    report = SolverReport(
        solver=f"two-stage ({config.ik.solver})", status=status_summary(fits),
        iterations=sum(solved[n].iterations for n in recordings),
        final_cost=sum(solved[n].cost for n in recordings), seconds=time.perf_counter() - start + elsewhere,
        converged=scaling.verdict.status == "converged",
        message="; ".join([f"scaling {scaling.message}", *uncertain_messages, "stage seconds " + ", ".join(
            f"{k} {v:.2f}" for k, v in seconds.items())]))
    result = Reconstruction(
        method="two_stage", participant=participant, side=model.side,
        scale_group_names=model.scale_group_names, scales=scaling.scales, marker_names=model.marker_names,
        offsets=scaling.offsets, recordings=tuple(fits), report=report)
    if return_stages:
        return result, TwoStageStages({n: r.triangulation for n, r in prepared.items()},
                                      {n: r.targets for n, r in prepared.items()}, seconds,
                                      {n: r.keypoints for n, r in prepared.items()})
    return result
