"""``fit_end_to_end``: the end-to-end fit of one recording or a whole participant session."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Callable, Mapping

import numpy as np
from threadpoolctl import threadpool_limits

from drakehand.base.forked_map import map_in_groups
from drakehand.camera import CameraRig
from drakehand.end_to_end.lm_solver import solve_lm
from drakehand.end_to_end.problem import EndToEndConfig, EndToEndProblem
from drakehand.end_to_end.program_lowering import solve_with_program
from drakehand.end_to_end.program_solver import solve_with_augmented_lagrangian
from drakehand.end_to_end.uncertainty import laplace_covariance, prior_dominated_directions, strong_correlations
from drakehand.health import (
    HealthConfig,
    SolverVerdict,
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
from drakehand.result import Reconstruction, SolverReport, status_summary
from drakehand.side_assignment import assign_sides, swap_groups
from drakehand.two_stage import TwoStageConfig, fit_two_stage
from drakehand.two_stage.triangulation import triangulate

if TYPE_CHECKING:
    from drakehand.end_to_end.outcome import SolverOutcome

# Every solver takes (problem, q0, scales0, offsets0) and returns a SolverOutcome; "ceres" is
# imported when asked for (:func:`_solver`).
_SOLVE = {"lm": solve_lm, "snopt": solve_with_program, "ipopt": solve_with_program,
          "al": solve_with_augmented_lagrangian}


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
        two_stage_config: options of the two-stage initialisation (default ``TwoStageConfig``
            without its standard deviations).
        health: the checks a recording passes before it is called converged (``drakehand.health``).

    Returns:
        a Reconstruction (method "end_to_end"); ``report.converged`` says whether the solver
        reached its tolerance; each recording's ``status`` says whether it also passed the health
        checks, and names what happened otherwise.

    Raises:
        ValueError: for solver "ceres" without pyceres (the ``ceres`` extra), before any fit.

    Keypoints far outside their image are rejected first and scores above 1 count as 1
    (``Keypoints2D.screened``; the counts are per-frame diagnostics).

    Initialisation: the two-stage result (triangulation, scaling, IK), its failed frames filled
    from their valid neighbours. Recordings where the two-stage method did not converge first get a
    coarse fit with the digits held (thorax, arm and wrist placed), then the full fit.
    """
    solve = _solver(config.solver)  # (a solver that is not installed fails here, before any fit)
    screening = {}
    recordings = dict(recordings)
    for name, keypoints in recordings.items():
        recordings[name], screening[name] = keypoints.screened(rig)
    start = time.perf_counter()
    triangulated = {}  # name -> (F, K, 3) the two-stage start's triangulated keypoints (its swaps undone)
    with threadpool_limits(limits=1):
        if initial is None:
            if config.initialization == "given":
                raise ValueError("initialization 'given' needs an initial reconstruction")
            # (its standard deviations are not needed here: the fit computes its own)
            initial, stages = fit_two_stage(model, rig, recordings,
                                            two_stage_config or TwoStageConfig(uncertainty=False,
                                                                               workers=config.workers),
                                            participant=participant, health=health, return_stages=True)
            triangulated = {name: t.points for name, t in stages.triangulations.items()}
            del stages  # (its other arrays are not needed: freed before the fit)
        init_seconds = time.perf_counter() - start
        two_arms = config.undo_side_swaps and bool(swap_groups(model, next(iter(recordings.values())).keypoint_names))
        if two_arms:  # left-right label swaps undone against the initialisation's markers
            solved = {f.name: np.where(f.frame_ok[:, None], f.coordinates, np.nan) for f in initial.recordings}
            recordings, swaps = _undo_side_swaps(model, rig, recordings, solved, initial.scales,
                                                 initial.offsets, two_stage_config, triangulated)
        problem, holds, unmeasured = _problem(model, rig, recordings, config)
        q0, weak = _initial_trajectories(model, problem, initial)
        neutral = model.neutral_coordinates()
        for q, (mask, at_neutral) in zip(q0, holds):
            q[:, at_neutral] = neutral[at_neutral]
            estimated = mask & ~at_neutral
            q[:, estimated] = np.median(q[:, estimated], axis=0)  # one estimate per recording
        scales0, offsets0 = np.asarray(initial.scales).copy(), np.asarray(initial.offsets)
        scales0[unmeasured] = 1.0
        messages = [f"initialised from {initial.method} in {init_seconds:.1f} s"]
        if weak:
            digits = model.coordinates_in(*model.digit_groups)
            coarse = solve_lm(problem, q0, scales0, offsets0, hold_coordinates=digits)
            q0 = coarse.q
            messages.append(f"coarse start (digits held) for {len(weak)} recording(s) the "
                            f"initialisation did not solve: {', '.join(weak)}")
        outcome: SolverOutcome = solve(problem, q0, scales0, offsets0, verbose=verbose)
        if two_arms:  # and once more against the fit's own markers: refit where labels changed
            fitted = {rec.name: q for rec, q in zip(problem.recordings, outcome.q)}
            relabelled, more = _undo_side_swaps(model, rig, recordings, fitted, outcome.scales,
                                                outcome.offsets, two_stage_config)
            if sum(int(n.sum()) for n in more.values()):
                recordings = relabelled
                swaps = {name: swaps[name] + more[name] for name in swaps}
                problem, holds, unmeasured = _problem(model, rig, recordings, config)
                outcome = solve(problem, outcome.q, outcome.scales, outcome.offsets, verbose=verbose)
                messages.append(f"refitted after {sum(int(n.sum()) for n in more.values())} more "
                                "left-right label swaps were undone")
            for name in recordings:
                screening[name]["n_side_swaps"] = swaps[name]
    messages.append(outcome.message)
    uncertainty = None
    if config.uncertainty and config.trajectory == "per_frame":
        try:
            with threadpool_limits(limits=1):
                uncertainty = laplace_covariance(problem, outcome)
        except (np.linalg.LinAlgError, ValueError) as error:
            messages.append(f"standard deviations not estimated: {error}")
        if uncertainty is not None:
            messages.append(f"standard deviations (Laplace approximation) in {uncertainty.seconds:.2f} s"
                            + (f", the Hessian singular: damped by {uncertainty.regularised:g}"
                               if uncertainty.regularised else ""))
            traded = strong_correlations(uncertainty, model.coordinate_names, model.scale_group_names,
                                         model.marker_names)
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
    verdict = SolverVerdict.from_history(outcome.converged, f"{config.solver}: {outcome.message}",
                                         outcome.history, health)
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
            points = np.zeros((rec.keypoints.n_frames, 0, 3)) if not chirality_names else triangulate(
                rig, rec.keypoints.select(keypoints=chirality_names),
                (two_stage_config or TwoStageConfig()).triangulation).points
            out.append((with_warnings(fit, plausibility_warnings(
                model, fit, outcome.scales, config.scale_bounds if config.fit_scales else None,
                chirality=[hand_chirality(model, points, chirality_names, side) for side in model.sides],
                config=health)), message))
        return out

    with threadpool_limits(limits=1):  # (in worker processes with config.workers > 1)
        checks = map_in_groups(checked, range(len(problem.recordings)), config.workers,
                               [r.keypoints.n_frames for r in problem.recordings])
    fits = [fit for fit, _ in checks]
    messages.extend(message for _, message in checks if message)
    report = SolverReport(solver=config.solver, status=f"{outcome.status}; {status_summary(fits)}",
                          iterations=outcome.iterations, final_cost=outcome.final_cost,
                          seconds=time.perf_counter() - start, converged=outcome.converged,
                          message="; ".join(messages))
    return Reconstruction(method="end_to_end", participant=participant, side=model.side,
                          scale_group_names=model.scale_group_names, scales=outcome.scales,
                          marker_names=model.marker_names, offsets=outcome.offsets,
                          recordings=tuple(fits), report=report,
                          scale_sd=None if uncertainty is None else uncertainty.scale_sd,
                          offset_sd=None if uncertainty is None else uncertainty.offset_sd)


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
                     two_stage_config: TwoStageConfig | None, triangulated: Mapping[str, np.ndarray] | None = None):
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
                points = triangulate(rig, keypoints, (two_stage_config or TwoStageConfig()).triangulation).points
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
