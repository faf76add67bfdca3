"""``fit_end_to_end``: the end-to-end fit of one recording or a whole participant session."""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Callable, Mapping

import numpy as np
from threadpoolctl import threadpool_limits

from drakehand.base.forked_map import map_in_groups
from drakehand.camera import CameraRig, rig_changes
from drakehand.end_to_end.camera_refinement import BodyTrack, CameraRefinement, perturbed_rig
from drakehand.end_to_end.lm_solver import solve_lm
from drakehand.end_to_end.problem import EndToEndConfig, EndToEndProblem
from drakehand.end_to_end.program_solver import solve_with_augmented_lagrangian, solve_with_program
from drakehand.end_to_end.time_offsets import body_time_shifts, coarse_time_offsets, shifted, snapped
from drakehand.end_to_end.uncertainty import laplace_covariance, prior_dominated_directions, strong_correlations
from drakehand.health import (
    CameraCoverage,
    HealthConfig,
    SolverVerdict,
    camera_disagreement_warnings,
    camera_warnings,
    limit_pushes,
    plausibility_warnings,
    recording_fit,
    uncertain_coordinates_message,
    with_standard_deviations,
    with_warnings,
)
from drakehand.keypoints import Keypoints2D
from drakehand.model import ArmHandModel
from drakehand.model.chirality import chirality_markers, hand_chirality
from drakehand.model.observability import held_coordinates, held_scales, observed_markers
from drakehand.result import CameraFit, Reconstruction, SolverReport, status_summary
from drakehand.side_assignment import assign_sides, swap_groups
from drakehand.two_stage import TwoStageConfig, fit_two_stage
from drakehand.two_stage.triangulation import triangulate

if TYPE_CHECKING:
    from drakehand.end_to_end.outcome import SolverOutcome

# Every solver takes (problem, q0, scales0, offsets0) and returns a SolverOutcome; "ceres" is
# imported when asked for (:func:`_solver`).
_SOLVE = {"lm": solve_lm, "snopt": solve_with_program, "ipopt": solve_with_program,
          "al": solve_with_augmented_lagrangian}


# Directions of the refined cameras' uncertainty propagated to the coordinates, one LM step each: on
# the 4-recording session of tools/bench_cameras.py the three least determined made a median 6e-6 of
# a coordinate's variance (its cameras known to 0.03 deg and a few mm, shared by every frame), so
# the least determined one is propagated, its cost a tenth of the fit's.
CAMERA_DIRECTIONS = 1


def _solver(name: str) -> Callable[..., SolverOutcome]:
    """The solve function of solver ``name``. The Ceres lowering (pyceres, the optional ``ceres``
    extra) is imported only here, when "ceres" is asked for.

    Raises:
        ValueError: for "ceres" without pyceres installed, saying how to install it.
    """
    if name == "ceres":
        from drakehand.end_to_end.ceres_lowering import solve_with_ceres

        return solve_with_ceres
    return _SOLVE[name]


def fit_end_to_end(model: ArmHandModel, rig: CameraRig, recordings: Mapping[str, Keypoints2D],
                   config: EndToEndConfig = EndToEndConfig(), *, participant: str = "participant",
                   initial: Reconstruction | None = None,
                   two_stage_config: TwoStageConfig | None = None,
                   health: HealthConfig = HealthConfig(), verbose: bool = False) -> Reconstruction:
    """Fit trajectories of every recording and the participant's shared scales and offsets.

    Args:
        model: the arm + hand model.
        rig: the cameras, in the keypoints' camera order.
        recordings: name -> keypoints named after model markers (``Keypoints2D.to_markers``).
        config: options (solver, loss, priors, ...).
        initial: a reconstruction to start from (required when config.initialization == "given");
            by default the two-stage method provides it.
        two_stage_config: options of the two-stage initialisation (default ``TwoStageConfig`` with
            ``config``'s participant priors); its standard deviations are never computed (the start
            does not read them).
        health: the checks a recording passes before it is called converged (``drakehand.health``).

    Returns:
        a Reconstruction (method "end_to_end"); ``report.converged`` says whether the solver
        reached its tolerance; each recording's ``status`` says whether it also passed the health
        checks, and names what happened otherwise.

    Raises:
        ValueError: for solver "ceres" without pyceres (the ``ceres`` extra), before any fit.

    The phases:

    1. screening: keypoints far outside their image are rejected and scores above 1 count as 1
       (``Keypoints2D.screened``; the counts are per-frame diagnostics);
    2. the start (:func:`_start`): the two-stage result (triangulation, scaling, IK), its failed
       frames filled from their valid neighbours; with two arms, left-right label swaps undone
       against its markers (its triangulation where it has none);
    3. the fit (:func:`_fit`): recordings the two-stage method did not converge first get a coarse fit
       with the digits held (thorax, arm and wrist placed), then the full fit; with two arms, swaps
       undone once more against the fit's own markers, and a refit where labels changed;
    4. standard deviations (:func:`_standard_deviations`, the Laplace approximation);
    5. the checks of each recording (:func:`_checked_recordings`): health, plausibility and the hand's
       chirality, from the start's triangulation where it read the same keypoints.
    """
    solve = _solver(config.solver)  # (a solver that is not installed fails here, before any fit)
    screening, coverage = {}, {}
    recordings = dict(recordings)
    for name, keypoints in recordings.items():
        keypoints.check_usable(rig, config.min_confidence, name)
        coverage[name] = CameraCoverage.of(rig, keypoints)
        recordings[name], screening[name] = keypoints.screened(rig)
    began = time.perf_counter()
    whole_offsets = {name: np.zeros(len(rig), int) for name in recordings}
    if config.sync == "auto":  # whole frames from the keypoints alone, before anything reads them
        for name, keypoints in recordings.items():
            whole_offsets[name] = coarse_time_offsets(rig, keypoints, config.max_time_offset_frames,
                                                      config.min_confidence)
            if whole_offsets[name].any():
                recordings[name] = shifted(keypoints, whole_offsets[name])
        moved = {n: d for n, d in whole_offsets.items() if d.any()}
        messages_sync = [f"time offsets (whole frames) of {len(moved)} recording(s): " + "; ".join(
            f"{n} " + ", ".join(f"{c} {v:+d}" for c, v in zip(rig.names, d) if v) for n, d in list(moved.items())[:3])
            + ("; ..." if len(moved) > 3 else "")] if moved else ["time offsets: none in whole frames"]
    else:
        messages_sync = []
    two_stage_config = replace(two_stage_config, uncertainty=False) if two_stage_config else TwoStageConfig(
        uncertainty=False, workers=config.workers, priors=config.priors)  # (the start needs no standard deviations)
    with threadpool_limits(limits=1):
        start = _start(model, rig, recordings, config, initial, two_stage_config, participant, health)
        messages = messages_sync + [f"initialised from {start.initial.method} in {time.perf_counter() - began:.1f} s"]
        two_arms = config.undo_side_swaps and bool(swap_groups(model, next(iter(recordings.values())).keypoint_names))
        swaps = None
        if two_arms:  # left-right label swaps undone against the start's markers
            solved = {f.name: np.where(f.frame_ok[:, None], f.coordinates, np.nan) for f in start.initial.recordings}
            recordings, swaps = _undo_side_swaps(model, rig, recordings, solved, start.initial.scales,
                                                 start.initial.offsets, two_stage_config, start.triangulated)
        refining = config.refine_cameras or config.sync == "auto"
        if refining:  # the cameras refined against the start's body: the fit starts with them
            rounds = _CameraRounds(model, rig, recordings, config, whole_offsets)
            rig, recordings = rounds.refine(_start_trajectories(start.initial, list(recordings)), start.initial.scales,
                                            start.initial.offsets)
        problem, outcome, recordings = _fit(model, rig, recordings, config, start.initial, solve, two_stage_config,
                                            swaps, messages, verbose)
        if two_arms:
            for name in recordings:
                screening[name]["n_side_swaps"] = swaps[name]
        cameras = None
        if refining:
            rig, recordings, problem, outcome, cameras = rounds.refit(problem, outcome, solve, messages, verbose,
                                                                      health)
        disagreements = _camera_checks(model, rig, recordings, problem, outcome, config, health, cameras)
    messages.append(outcome.message)
    uncertainty = _standard_deviations(model, problem, outcome, config, messages)
    if uncertainty is not None and cameras is not None and config.refine_cameras:
        rounds.add_camera_variance(uncertainty, problem, outcome, messages)
    verdict = SolverVerdict.from_history(outcome.converged, f"{config.solver}: {outcome.message}",
                                         outcome.history, health)
    fits = _checked_recordings(model, rig, problem, outcome, uncertainty, verdict, screening, coverage, start, config,
                               two_stage_config, health, messages, disagreements)
    report = SolverReport(solver=config.solver, status=f"{outcome.status}; {status_summary(fits)}",
                          iterations=outcome.iterations, final_cost=outcome.final_cost,
                          seconds=time.perf_counter() - began, converged=outcome.converged,
                          message="; ".join(messages))
    return Reconstruction(method="end_to_end", participant=participant, side=model.side,
                          scale_group_names=model.scale_group_names, scales=outcome.scales,
                          marker_names=model.marker_names, offsets=outcome.offsets,
                          recordings=tuple(fits), report=report,
                          scale_sd=None if uncertainty is None else uncertainty.scale_sd,
                          offset_sd=None if uncertainty is None else uncertainty.offset_sd, cameras=cameras)


def _camera_medians(problem: EndToEndProblem, outcome: SolverOutcome) -> np.ndarray:
    """(C,) each camera's median reprojection error (px) over the session's used observations."""
    errors = [problem.reprojection(r, q, outcome.scales, outcome.offsets, jacobians=False).error_px
              for r, q in enumerate(outcome.q)]  # each (F, C, K)
    views = np.concatenate([np.moveaxis(e, 1, 0).reshape(problem.n_cameras, -1) for e in errors], axis=1)
    return np.array([np.median(v[np.isfinite(v)]) if np.isfinite(v).any() else np.nan for v in views])


def _camera_checks(model: ArmHandModel, rig: CameraRig, recordings: dict, problem: EndToEndProblem,
                   outcome: SolverOutcome, config: EndToEndConfig, health: HealthConfig,
                   cameras: CameraFit | None) -> dict:
    """name -> the ``camera_disagrees`` lines of each recording (``health.camera_disagreement_warnings``):
    the refinement's moves where the fit refined the cameras, else (``health.check_cameras``) those
    of a refinement against the fitted body; without time offsets estimated, the cameras whose
    keypoints match the body best some whole frames apart."""
    names = [r.name for r in problem.recordings]
    lines = {n: () for n in names}
    checked = health.check_cameras and len(rig) >= 3
    refined = cameras is not None and config.refine_cameras
    points = (_body_points(model, outcome.q, outcome.scales, outcome.offsets, problem.keypoint_names)
              if checked and (not refined or config.sync == "none") else [])
    if refined:
        shared = camera_disagreement_warnings(rig.names, cameras.changes, cameras.moves, refined=True, config=health)
        lines = {n: shared for n in names}
    elif checked:
        rounds = _CameraRounds(model, rig, recordings, replace(config, refine_cameras=True, sync="none"),
                               {n: np.zeros(len(rig), int) for n in names})
        rounds.refine(outcome.q, outcome.scales, outcome.offsets, points)
        would = rounds.solution
        shared = camera_disagreement_warnings(rig.names, rig_changes(rig, would.rig), would.moves, refined=False,
                                              config=health)
        lines = {n: shared for n in names}
    if config.sync == "none" and checked:
        for r, name in enumerate(names):
            best, ratio = body_time_shifts(rig, points[r], problem.recordings[r].keypoints,
                                           config.max_time_offset_frames, config.min_confidence)
            late = {rig.names[c]: int(best[c]) for c in range(len(rig))
                    if best[c] != 0 and ratio[c] < health.camera_shift_ratio}
            lines[name] = lines[name] + camera_disagreement_warnings(rig.names, time_shifts=late, config=health)
    return lines


def _body_points(model: ArmHandModel, trajectories: list, scales: np.ndarray, offsets: np.ndarray,
                 keypoint_names) -> list:
    """Per recording (F, K, 3) m the keypoints' model positions of ``trajectories`` (per recording (F,
    n_coordinates)); NaN in rows that are not finite (unsolved frames)."""
    out = []
    for q in trajectories:
        points = np.full((len(q), len(keypoint_names), 3), np.nan)
        solved = np.isfinite(q).all(axis=1)
        if solved.any():
            points[solved] = model.marker_kinematics(q[solved], scales, offsets, markers=list(keypoint_names),
                                                     with_jacobians=False).positions
        out.append(points)
    return out


def _start_trajectories(initial: Reconstruction, names: list) -> list:
    """Per recording (F, n_coordinates) the start's coordinates, NaN where its frames are not trusted."""
    return [np.where(initial.recording(n).frame_ok[:, None], initial.recording(n).coordinates, np.nan) for n in names]


class _CameraRounds:
    """The cameras and the body in turn (``drakehand.end_to_end.camera_refinement``): the cameras (and
    time offsets) refined against the start's body, the fit made with them, then refined against
    the fit's body; where they still change (:func:`_settled`), the body refitted from where it was,
    at most ``config.camera_rounds`` times.

    Args:
        rig: the given calibration.   recordings: the keypoints as the fit reads them (screened,
            on whole-frame offsets ``whole_offsets``: name -> (C,) frames).
    """

    def __init__(self, model: ArmHandModel, rig: CameraRig, recordings: dict, config: EndToEndConfig,
                 whole_offsets: dict):
        self.model, self.rig, self.base, self.config = model, rig, dict(recordings), config
        self.names = list(recordings)
        self.whole = np.array([whole_offsets[n] for n in self.names], float)  # (R, C)
        self.solution, self.began = None, time.perf_counter()

    def _step(self, trajectories: list, scales: np.ndarray, offsets: np.ndarray, keypoint_names,
              points: list | None = None):
        """The cameras refined against the body of ``trajectories`` (``points``: its keypoints' positions,
        per recording (F, K, 3) m, where already made)."""
        config = self.config
        if points is None:
            points = _body_points(self.model, trajectories, scales, offsets, keypoint_names)
        tracks = []
        for p, name in zip(points, self.names):
            keypoints = self.base[name].select(keypoints=keypoint_names)
            tracks.append(BodyTrack(p, keypoints.uv, np.where(keypoints.observed(config.min_confidence),
                                                              keypoints.confidence, 0.0)))
        refinement = CameraRefinement(self.rig, tracks, config.loss, config.camera_priors,
                                      refine_poses=config.refine_cameras,
                                      refine_focal=config.refine_cameras and config.refine_focal_length,
                                      refine_time=config.sync == "auto", time_offsets=self.whole)
        return refinement.solve(start=self.solution)

    def _aligned(self, solution) -> dict:
        if self.config.sync != "auto":
            return dict(self.base)
        offsets = snapped(solution.time_offsets)
        return {n: shifted(self.base[n], offsets[r] - self.whole[r]) for r, n in enumerate(self.names)}

    def refine(self, trajectories: list, scales: np.ndarray, offsets: np.ndarray,
               points: list | None = None) -> tuple[CameraRig, dict]:
        """The cameras refined against a body (per recording (F, n_coordinates), NaN rows unsolved;
        ``points``: as :meth:`_step`'s): the refined rig and the keypoints on the recording's frames."""
        names = self.base[self.names[0]].keypoint_names
        self.solution = self._step(trajectories, scales, offsets, list(names), points)
        return self.solution.rig, self._aligned(self.solution)

    def add_camera_variance(self, uncertainty, problem: EndToEndProblem, outcome: SolverOutcome, messages: list,
                            directions: int = CAMERA_DIRECTIONS) -> None:
        """The refined cameras' uncertainty added to the fit's covariance (in place): along each of
        the ``directions`` least determined directions of the cameras' poses and focal lengths
        (their covariance given the body, in their priors' units), one standard deviation moves
        the body's optimum by one Gauss-Newton step from it, whose outer product each frame's and
        the shared parameters' covariance gain (the linear propagation, truncated to those
        directions; the time offsets, known to hundredths of a frame, are left out)."""
        solution = self.solution
        n = solution.deviations.size
        covariance = solution.covariance[:n, :n]
        prior = np.tile(self.config.camera_priors.sd, len(self.rig))
        values, vectors = np.linalg.eigh(covariance / np.outer(prior, prior))
        added = [np.zeros(q.shape) for q in outcome.q]
        began = time.perf_counter()
        one_step = replace(self.config, max_iterations=1)
        for value, vector in list(zip(values, vectors.T))[::-1][:directions]:
            if value <= 0:
                continue
            step = np.sqrt(value) * vector * prior
            rig = perturbed_rig(solution.rig, step.reshape(solution.deviations.shape))
            perturbed = EndToEndProblem(self.model, rig, {rec.name: rec.keypoints for rec in problem.recordings},
                                        one_step, held=problem.held, held_scales=problem.held_scales)
            moved = solve_lm(perturbed, outcome.q, outcome.scales, outcome.offsets)
            dy = np.r_[moved.scales - outcome.scales, np.ravel(moved.offsets - outcome.offsets)]
            uncertainty.shared_covariance += np.outer(dy, dy)
            for r, (q, q0) in enumerate(zip(moved.q, outcome.q)):
                dq = np.where(problem.held[r], 0.0, q - q0)
                uncertainty.coordinate_covariance[r] += dq[:, :, None] * dq[:, None, :]
                added[r] += dq * dq
        body = np.concatenate([np.einsum("fii->fi", c).ravel() for c in uncertainty.coordinate_covariance])
        extra = np.concatenate([a.ravel() for a in added])
        share = np.median(extra[body > 0] / body[body > 0]) if (body > 0).any() else 0.0
        messages.append(f"the cameras' uncertainty ({directions} directions, {time.perf_counter() - began:.1f} s) "
                        f"makes a median {100 * share:.2g} % of the coordinates' variance")

    def refit(self, problem: EndToEndProblem, outcome: SolverOutcome, solve: Callable[..., SolverOutcome],
              messages: list, verbose: bool, health: HealthConfig) -> tuple:
        """After the fit: the cameras refined against its body, the body refitted where they changed.
        Returns the rig, the keypoints, the last problem and outcome, and the ``CameraFit``."""
        refits = 0
        keypoint_names = list(problem.keypoint_names)
        for refits in range(self.config.camera_rounds + 1):
            solution = self._step(outcome.q, outcome.scales, outcome.offsets, keypoint_names)
            if _settled(self.solution, solution) or refits == self.config.camera_rounds:
                break
            self.solution = solution
            problem = _problem(self.model, solution.rig, self._aligned(solution), self.config)[0]
            outcome = solve(problem, outcome.q, outcome.scales, outcome.offsets, verbose=verbose)
        solution = self.solution
        given = _problem(self.model, self.rig, self._aligned(solution), self.config)[0]
        before, after = _camera_medians(given, outcome), _camera_medians(problem, outcome)
        sd = solution.deviation_sd
        change_sd = np.c_[np.degrees(np.linalg.norm(sd[:, :3], axis=1)), 1e3 * np.linalg.norm(sd[:, 3:6], axis=1),
                          100.0 * sd[:, 6]]
        offsets = snapped(solution.time_offsets) if self.config.sync == "auto" else solution.time_offsets
        moved = tuple(str(n) for n in np.asarray(self.rig.names)[solution.moves > health.camera_change_sd])
        cameras = CameraFit(self.rig, solution.rig, {n: offsets[r] for r, n in enumerate(self.names)},
                            {n: solution.time_offset_sd[r] for r, n in enumerate(self.names)}, change_sd, before,
                            after, moved, refits, solution.moves)
        changes = cameras.changes
        worst = int(np.nanargmax(np.where(np.isfinite(before - after), before - after, -np.inf)))
        messages.append(f"cameras refined ({refits} refit(s) of the body, {time.perf_counter() - self.began:.1f} s): "
                        f"median reprojection {self.rig.names[worst]} {before[worst]:.2f} -> {after[worst]:.2f} px, "
                        f"all {np.nanmedian(before):.2f} -> {np.nanmedian(after):.2f} px; largest rotation "
                        f"{changes[:, 0].max():.2f} deg ({self.rig.names[int(np.argmax(changes[:, 0]))]})"
                        + (f"; moved beyond their priors: {', '.join(cameras.moved)}" if cameras.moved else ""))
        return solution.rig, self._aligned(solution), problem, outcome, cameras


SETTLED = (0.05, 1e-3, 1e-3, 0.05)  # deg, m, relative focal, frames: a camera change the body is not refitted for


def _settled(previous, solution) -> bool:
    """Each camera parameter changed by under :data:`SETTLED` or half its standard deviation given
    the body."""
    change = np.abs(previous.x - solution.x)
    sd = solution.sd
    rotation, centre, focal, frames = SETTLED
    limit = np.r_[np.tile(np.r_[np.full(3, np.radians(rotation)), np.full(3, centre), focal], len(solution.deviations)),
                  np.full(solution.time_offsets.size, frames)]
    return bool(np.all((change <= limit) | (change <= 0.5 * sd)))


@dataclass(frozen=True)
class _Start:
    """Where the fit starts: the initial reconstruction and, when it was made here, the keypoints its
    triangulation read (name -> Keypoints2D: screened, its swaps undone) and that triangulation
    (name -> (F, K, 3) m)."""

    initial: Reconstruction
    keypoints: Mapping[str, Keypoints2D]
    triangulated: Mapping[str, np.ndarray]


def _start(model: ArmHandModel, rig: CameraRig, recordings: Mapping[str, Keypoints2D], config: EndToEndConfig,
           initial: Reconstruction | None, two_stage_config: TwoStageConfig, participant: str,
           health: HealthConfig) -> _Start:
    """The given initial reconstruction, or the two-stage method's with its keypoints and triangulation."""
    if initial is not None:
        return _Start(initial, {}, {})
    if config.initialization == "given":
        raise ValueError("initialization 'given' needs an initial reconstruction")
    initial, stages = fit_two_stage(model, rig, recordings, two_stage_config, participant=participant,
                                    health=health, return_stages=True)
    return _Start(initial, dict(stages.keypoints),
                  {name: t.points for name, t in stages.triangulations.items()})


def _fit(model: ArmHandModel, rig: CameraRig, recordings: dict, config: EndToEndConfig, initial: Reconstruction,
         solve: Callable[..., SolverOutcome], two_stage_config: TwoStageConfig, swaps: dict | None, messages: list,
         verbose: bool) -> tuple:
    """The problem, the solver's outcome and the recordings (relabelled where the fit's own markers
    undid more left-right swaps; ``swaps`` (name -> (F,) counts, two arms) then grows in place)."""
    problem, holds, unmeasured = _problem(model, rig, recordings, config)
    q0, weak = _initial_trajectories(model, problem, initial)
    neutral = model.neutral_coordinates()
    for q, (mask, at_neutral) in zip(q0, holds):
        q[:, at_neutral] = neutral[at_neutral]
        estimated = mask & ~at_neutral
        q[:, estimated] = np.median(q[:, estimated], axis=0)  # one estimate per recording
    scales0, offsets0 = np.asarray(initial.scales).copy(), np.asarray(initial.offsets)
    scales0[unmeasured] = 1.0
    if weak:
        digits = model.coordinates_in(*model.digit_groups)
        q0 = solve_lm(problem, q0, scales0, offsets0, hold_coordinates=digits).q
        messages.append(f"coarse start (digits held) for {len(weak)} recording(s) the "
                        f"initialisation did not solve: {', '.join(weak)}")
    outcome: SolverOutcome = solve(problem, q0, scales0, offsets0, verbose=verbose)
    if swaps is None:
        return problem, outcome, recordings
    # once more against the fit's own markers: refit where labels changed
    fitted = {rec.name: q for rec, q in zip(problem.recordings, outcome.q)}
    relabelled, more = _undo_side_swaps(model, rig, recordings, fitted, outcome.scales, outcome.offsets,
                                        two_stage_config)
    n_more = sum(int(n.sum()) for n in more.values())
    if n_more:
        recordings = relabelled
        for name in swaps:
            swaps[name] = swaps[name] + more[name]
        problem, _, _ = _problem(model, rig, recordings, config)
        outcome = solve(problem, outcome.q, outcome.scales, outcome.offsets, verbose=verbose)
        messages.append(f"refitted after {n_more} more left-right label swaps were undone")
    return problem, outcome, recordings


def _standard_deviations(model: ArmHandModel, problem: EndToEndProblem, outcome: SolverOutcome,
                         config: EndToEndConfig, messages: list):
    """The Laplace covariance of the fit (None when not asked for, or not estimated: the message says
    why), and the messages on what the keypoints barely tell apart and what the priors decide."""
    if not (config.uncertainty and config.trajectory == "per_frame"):
        return None
    try:
        with threadpool_limits(limits=1):
            uncertainty = laplace_covariance(problem, outcome)
    except (np.linalg.LinAlgError, ValueError) as error:
        messages.append(f"standard deviations not estimated: {error}")
        return None
    messages.append(f"standard deviations (Laplace approximation) in {uncertainty.seconds:.2f} s"
                    + (f", the Hessian singular: damped by {uncertainty.regularised:g}"
                       if uncertainty.regularised else ""))
    traded = strong_correlations(uncertainty, model.coordinate_names, model.scale_group_names, model.marker_names)
    if traded:
        messages.append(f"{len(traded)} parameters the keypoints barely tell apart from others "
                        "(|correlation| or multiple correlation >= 0.9): "
                        + ", ".join(traded[:5]) + (", ..." if len(traded) > 5 else ""))
    left = prior_dominated_directions(uncertainty, problem)
    if left:
        messages.append(f"{len(left)} directions of the scales and offsets left to the priors (at least half "
                        "the prior's variance remains): " + "; ".join(f"{text} ({fraction:.2f})"
                                                                      for fraction, text in left[:5])
                        + ("; ..." if len(left) > 5 else ""))
    return uncertainty


def _checked_recordings(model: ArmHandModel, rig: CameraRig, problem: EndToEndProblem, outcome: SolverOutcome,
                        uncertainty, verdict: SolverVerdict, screening: dict, coverage: dict, start: _Start,
                        config: EndToEndConfig, two_stage_config: TwoStageConfig, health: HealthConfig,
                        messages: list, disagreements: Mapping[str, tuple] = {}) -> list:
    """Each recording's fit with its health checks, standard deviations, plausibility and camera
    warnings (``coverage``: name -> ``CameraCoverage`` of the keypoints as read; ``disagreements``:
    name -> the cameras' ``camera_disagrees`` lines; in ``config.workers`` processes); messages on
    uncertain coordinates are appended to ``messages``."""
    # the chirality check's keypoints, triangulated: the keypoints' own hand, whatever the fit made of
    # it (each keypoint triangulates alone, so only those the check reads)
    wanted = {n for side in model.sides for n in chirality_markers(model, side)}
    chirality_names = [n for n in problem.keypoint_names if n in wanted]

    def checked(indices) -> list:
        """(fit, message on uncertain coordinates or None) of these recordings."""
        out = []
        for r in indices:
            rec, q = problem.recordings[r], outcome.q[r]
            frame_cost = problem.reprojection(r, q, outcome.scales, outcome.offsets,
                                              jacobians=False).frame_cost()
            fit = recording_fit(model, rig, rec.name, rec.keypoints, q, outcome.scales, outcome.offsets,
                                verdict, solved=(rec.weights > 0).any(axis=(0, 2)), config=health,
                                held=[model.coordinate_names[i] for i in np.flatnonzero(problem.held[r])],
                                diagnostics={**screening[rec.name], "frame_cost": frame_cost})
            message = None
            if uncertainty is not None:
                fit, uncertain = with_standard_deviations(model, fit, uncertainty.coordinate_sd[r], health)
                if uncertain:
                    message = uncertain_coordinates_message(rec.name, uncertain, health)
            points = _chirality_points(rig, rec.name, rec.keypoints, chirality_names, start, two_stage_config)
            pushes = limit_pushes(model, rig, rec.keypoints, fit, outcome.scales, outcome.offsets, health)
            out.append((with_warnings(fit, plausibility_warnings(
                model, fit, outcome.scales, config.scale_bounds if config.fit_scales else None,
                chirality=[hand_chirality(model, points, chirality_names, side) for side in model.sides],
                pushes=pushes, scale_sd=None if uncertainty is None else uncertainty.scale_sd, config=health)
                + camera_warnings(coverage[rec.name], health) + disagreements.get(rec.name, ())), message))
        return out

    with threadpool_limits(limits=1):  # (in worker processes with config.workers > 1)
        checks = map_in_groups(checked, range(len(problem.recordings)), config.workers,
                               [r.keypoints.n_frames for r in problem.recordings])
    messages.extend(message for _, message in checks if message)
    return [fit for fit, _ in checks]


def _chirality_points(rig: CameraRig, name: str, keypoints: Keypoints2D, names: list, start: _Start,
                      two_stage_config: TwoStageConfig) -> np.ndarray:
    """(F, len(names), 3) m: the keypoints ``names`` triangulated; the start's triangulation of them
    where it read these same observations (each keypoint triangulates alone), else made here."""
    if not names:
        return np.zeros((keypoints.n_frames, 0, 3))
    read = start.keypoints.get(name)
    if read is not None and name in start.triangulated:
        columns = [read.keypoint_names.index(n) for n in names]
        own = [keypoints.keypoint_names.index(n) for n in names]
        if np.array_equal(read.data[:, :, columns], keypoints.data[:, :, own], equal_nan=True):
            return start.triangulated[name][:, columns]
    return triangulate(rig, keypoints.select(keypoints=names), two_stage_config.triangulation).points


def _problem(model: ArmHandModel, rig: CameraRig, recordings: Mapping[str, Keypoints2D],
             config: EndToEndConfig):
    """The problem, with what the keypoints do not determine held (drakehand.model.observability):
    coordinates no keypoint measures at their neutral value, those held for trading against others
    at the initialisation's estimate (its median over the recording). Returns (problem, holds per
    recording as (held, at_neutral), held scales)."""
    observed = {name: observed_markers(kp, min_confidence=config.min_confidence) for name, kp in recordings.items()}
    holds = [held_coordinates(model, model.default_scales(), model.default_offsets(), markers, at_neutral=True)
             for markers in observed.values()]
    held = [h for h, _ in holds]
    unmeasured = held_scales(model, model.default_scales(), model.default_offsets(),
                             sorted(set().union(*observed.values())), np.logical_and.reduce(held))
    return EndToEndProblem(model, rig, recordings, config, held=held, held_scales=unmeasured), holds, unmeasured


def _undo_side_swaps(model: ArmHandModel, rig: CameraRig, recordings: Mapping[str, Keypoints2D],
                     trajectories: Mapping[str, np.ndarray], scales: np.ndarray, offsets: np.ndarray,
                     two_stage_config: TwoStageConfig, triangulated: Mapping[str, np.ndarray] | None = None):
    """Keypoints relabelled where a camera's sides are swapped against the model markers of
    ``trajectories`` (name -> (F, n_coordinates), NaN rows unsolved: there, and for recordings
    without a trajectory, the keypoints' triangulation predicts: ``triangulated``'s (name -> (F, K, 3)
    m, e.g. the two-stage start's, made after its own swap undo), else one made here), and per
    recording the (F,) count of swaps undone per frame."""
    out, swaps = {}, {}
    for name, keypoints in recordings.items():
        names = list(keypoints.keypoint_names)
        q = trajectories.get(name)
        solved = np.zeros(keypoints.n_frames, bool) if q is None else np.isfinite(q).all(axis=1)
        predicted = np.full((keypoints.n_frames, len(names), 3), np.nan)
        if solved.any():
            predicted[solved] = model.marker_kinematics(q[solved], scales, offsets, markers=names,
                                                        with_jacobians=False).positions
        if not solved.all():
            points = (triangulated or {}).get(name)
            if points is None:
                points = triangulate(rig, keypoints, two_stage_config.triangulation).points
            predicted[~solved] = points[~solved]
        assignment = assign_sides(model, rig, keypoints, predicted)
        out[name] = assignment.keypoints
        swaps[name] = assignment.swaps_per_frame
    return out, swaps


def _initial_trajectories(model: ArmHandModel, problem: EndToEndProblem, initial: Reconstruction
                          ) -> tuple[list[np.ndarray], list[str]]:
    """Per-recording starting trajectories (failed frames filled); names of weak recordings."""
    q0, weak = [], []
    for rec in problem.recordings:
        fit = initial.recording(rec.name)
        q = np.array(fit.coordinates)
        valid = np.isfinite(q).all(axis=1)
        if fit.severity == "failure" or not valid.all():
            if fit.severity == "failure":
                weak.append(rec.name)
            if valid.any():
                frames = np.arange(len(q))
                for i in range(q.shape[1]):
                    q[~valid, i] = np.interp(frames[~valid], frames[valid], q[valid, i])
            else:
                q[:] = model.neutral_coordinates()
        q0.append(np.clip(q, model.lower_limits, model.upper_limits))
    return q0, weak
