"""``fit_end_to_end``: the end-to-end fit of one recording or a whole participant session."""

from __future__ import annotations

import time
from typing import Mapping

import numpy as np
from threadpoolctl import threadpool_limits

from drakehand.camera import CameraRig
from drakehand.fit.lm_solver import solve_lm
from drakehand.fit.problem import EndToEndConfig, EndToEndProblem
from drakehand.keypoints import Keypoints2D
from drakehand.model import ArmHandModel
from drakehand.reprojection import mean_over_keypoints
from drakehand.result import Reconstruction, RecordingFit, SolverReport

HAND_FIRST_COORDINATE = "cmc1_flex"


def fit_end_to_end(rig: CameraRig, recordings: Mapping[str, Keypoints2D], model: ArmHandModel,
                   config: EndToEndConfig = EndToEndConfig(), *, participant: str = "participant",
                   initial: Reconstruction | None = None, two_stage_config=None,
                   verbose: bool = False) -> Reconstruction:
    """Fit trajectories of every recording and the participant's shared scales and offsets.

    Args:
        rig: the cameras, in the keypoints' camera order.
        recordings: name -> keypoints named after model markers (``Keypoints2D.to_markers``).
        config: options (solver, loss, priors, ...).
        initial: a reconstruction to start from (required when config.initialization == "given");
            by default the two-stage method provides it.
        two_stage_config: options of the two-stage initialisation.

    Returns:
        a Reconstruction (method "end_to_end"); ``report.converged`` says whether the solver
        reached its tolerance, and every recording carries that flag.

    Initialisation: the two-stage result (triangulation, scaling, IK), its failed frames filled
    from their valid neighbours. Recordings where the two-stage method did not converge first get a
    coarse fit with the hand held (thorax and arm placed), then the full fit.
    """
    problem = EndToEndProblem(model, rig, dict(recordings), config)
    start = time.perf_counter()
    with threadpool_limits(limits=1):
        if initial is None:
            if config.initialization == "given":
                raise ValueError("initialization 'given' needs an initial reconstruction")
            from drakehand.twostage.pipeline import TwoStageConfig, fit_two_stage
            initial = fit_two_stage(rig, recordings, model, two_stage_config or TwoStageConfig(),
                                    participant=participant)
        init_seconds = time.perf_counter() - start
        q0, weak = _initial_trajectories(model, problem, initial)
        scales0, offsets0 = np.asarray(initial.scales), np.asarray(initial.offsets)
        messages = [f"initialised from {initial.method} in {init_seconds:.1f} s"]
        if weak:
            hand = np.arange(model.coordinate_index(HAND_FIRST_COORDINATE), model.n_coordinates)
            coarse = solve_lm(problem, q0, scales0, offsets0, hold_coordinates=hand)
            q0 = coarse.q
            messages.append(f"coarse start (hand held) for {len(weak)} recording(s) the "
                            f"initialisation did not solve: {', '.join(weak)}")
        if config.solver == "ceres":
            from drakehand.fit.ceres_lowering import solve_with_ceres
            outcome = solve_with_ceres(problem, q0, scales0, offsets0, verbose=verbose)
        elif config.solver == "lm":
            outcome = solve_lm(problem, q0, scales0, offsets0, verbose=verbose)
        else:
            outcome = _solve_with_program(problem, q0, scales0, offsets0)
    messages.append(outcome.message)
    report = SolverReport(solver=config.solver, status=outcome.status, iterations=outcome.iterations,
                          final_cost=outcome.final_cost, seconds=time.perf_counter() - start,
                          converged=outcome.converged, message="; ".join(messages))
    fits = []
    for r, rec in enumerate(problem.recordings):
        q = outcome.q[r]
        batch = problem.reprojection(r, q, outcome.scales, outcome.offsets, jacobians=False)
        error = np.moveaxis(batch.error_px, 1, 0)  # (C, F, K)
        observed = (rec.weights > 0).sum(axis=(0, 2))
        fits.append(RecordingFit(
            name=rec.name, times=rec.keypoints.times, coordinates=q,
            coordinate_names=model.coordinate_names, frame_ok=observed > 0,
            diagnostics={"reprojection_error_px": mean_over_keypoints(error),
                         "n_observations": observed.astype(float),
                         "frame_cost": batch.frame_cost()},
            converged=outcome.converged,
            message="" if outcome.converged else f"solver did not converge: {outcome.message}"))
    return Reconstruction(method="end_to_end", participant=participant, side=model.side,
                          scale_group_names=model.scale_group_names, scales=outcome.scales,
                          marker_names=model.marker_names, offsets=outcome.offsets,
                          recordings=tuple(fits), report=report)


def _initial_trajectories(model: ArmHandModel, problem: EndToEndProblem, initial: Reconstruction
                          ) -> tuple[list[np.ndarray], list[str]]:
    """Per-recording starting trajectories (failed frames filled); names of weak recordings."""
    q0, weak = [], []
    for rec in problem.recordings:
        fit = initial.recording(rec.name)
        q = np.array(fit.coordinates)
        valid = np.isfinite(q).all(axis=1)
        if not fit.converged or not valid.all():
            if not fit.converged:
                weak.append(rec.name)
            if valid.any():
                frames = np.arange(len(q))
                for i in range(q.shape[1]):
                    q[~valid, i] = np.interp(frames[~valid], frames[valid], q[valid, i])
            else:
                q[:] = model.neutral_coordinates()
        q0.append(np.clip(q, model.lower_limits, model.upper_limits))
    return q0, weak


def _solve_with_program(problem, q0, scales0, offsets0):
    from drakehand.fit.lm_solver import LMOutcome
    from drakehand.fit.program_lowering import build_program, hold_shared_parameters, solve_program

    config = problem.config
    program = build_program(problem)
    hold_shared_parameters(program, scales0, offsets0, hold_scales=not config.fit_scales,
                           hold_offsets=not config.fit_offsets)
    program.set_initial_guess(q0, scales0, offsets0)
    result, seconds = solve_program(program, solver=config.solver, max_iterations=config.max_iterations)
    q, scales, offsets = program.solution(result)
    status = str(result.get_solution_result()).split(".")[-1]
    converged = bool(result.is_success())
    cost = problem.cost(q, scales, offsets)
    return LMOutcome(q, scales, offsets, converged, status, -1, problem.cost(q0, scales0, offsets0),
                     cost, seconds, f"{config.solver}: {status}")
