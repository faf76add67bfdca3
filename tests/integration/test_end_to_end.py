"""The end-to-end fit on synthetic ground truth: accuracy, convergence, and agreement between
its lowerings (structured LM, Ceres, SNOPT, IPOPT)."""

import numpy as np
import pytest

from drakehand import synthetic as syn
from drakehand.end_to_end import fit_end_to_end
from drakehand.end_to_end.ceres_lowering import solve_with_ceres
from drakehand.end_to_end.lm_solver import solve_lm
from drakehand.end_to_end.problem import EndToEndConfig, EndToEndProblem
from drakehand.end_to_end.program_lowering import build_program, hold_shared_parameters
from drakehand.end_to_end.program_solver import solve_program
from drakehand.keypoints import Keypoints2D
from drakehand.two_stage import TwoStageConfig, fit_two_stage

NOISE_ONLY = syn.KeypointNoise(pixel_sigma=1.0, finger_swap_probability=0, hand_swap_probability=0,
                               dropout_probability=0, occluded_displacement_probability=0)
WELL_OBSERVED_SCALES = [2, 3, 4, 5]  # upper arm, forearm, hand, fingers


def test_noise_only_keypoints_recover_coordinates_scales_and_offsets(right_model):
    rig = syn.make_rig(seed=5)
    participant = syn.make_participant(right_model, "P01", seed=9, offset_sd=0.0)
    recordings = [syn.simulate_recording(right_model, rig, participant, task, duration=8.0,
                                         noise=NOISE_ONLY, seed=i)
                  for i, task in enumerate(("asl_b", "asl_o", "grasp_ball", "drinking"))]
    result = fit_end_to_end(right_model, rig, {r.name: r.keypoints for r in recordings})
    assert result.converged and result.method == "end_to_end"
    errors = np.concatenate([np.degrees(np.abs(f.coordinates - r.coordinates))[:, 3:]
                             for f, r in zip(result.recordings, recordings)])
    assert errors.mean() < 1.0
    relative = np.abs(result.scales / participant.scales - 1)
    # within 1 %: the finger scale trades with the fingertip markers' offsets (0.5 mm on a 45 mm
    # phalanx), which only the weak offset and ratio priors pin (measured 0.8 %; the others < 0.4 %)
    assert relative[WELL_OBSERVED_SCALES].max() < 0.01
    assert relative.max() < 0.05  # thorax and girdle scales rest on three trunk keypoints
    observed = right_model.marker_index(recordings[0].keypoints.keypoint_names)
    # the trunk markers' offsets trade with the shoulder girdle's and upper arm's scales, which only
    # the priors decide (measured 2.2 mm at the shoulder, 1.9 mm at the clavicle; the rest < 1.2 mm)
    names = recordings[0].keypoints.keypoint_names
    offset_error_mm = dict(zip(names, 1e3 * np.linalg.norm(result.offsets - participant.offsets, axis=1)[observed]))
    trunk = ("sternum", "clavicle", "shoulder")
    assert max(offset_error_mm[n] for n in trunk) < 3.5
    assert max(e for n, e in offset_error_mm.items() if n not in trunk) < 1.5


@pytest.fixture(scope="module")
def realistic_study(right_model):
    return syn.make_study(right_model, n_participants=1, tasks=syn.TASKS, duration=5.0, seed=21)


def test_every_task_converges_with_noise_outliers_and_occlusion(right_model, realistic_study):
    """Every task well below the error of its two-stage start (the default initialisation, given
    here to measure it): measured 0.46-0.68 of the start's mean error (start 2.8-4.7 deg, fit
    1.4-2.7 deg; 0.39-0.53 of a 3.5-6.3 deg start before the two-stage IK's DIP-PIP prior)."""
    recordings = {r.name: r.keypoints for r in realistic_study.recordings}
    start = fit_two_stage(right_model, realistic_study.rig, recordings, TwoStageConfig(uncertainty=False))
    result = fit_end_to_end(right_model, realistic_study.rig, recordings, initial=start)
    assert result.converged
    for fit, initial, rec in zip(result.recordings, start.recordings, realistic_study.recordings, strict=True):
        assert fit.converged and np.isfinite(fit.coordinates).all()
        solved = np.isfinite(initial.coordinates).all(axis=1)
        assert solved.mean() > 0.9, rec.name
        start_error = np.degrees(np.abs(initial.coordinates - rec.coordinates))[solved][:, 6:].mean()
        error = np.degrees(np.abs(fit.coordinates - rec.coordinates))[:, 6:].mean()
        assert error < 0.75 * start_error and error < 3.0, (rec.name, error, start_error)
        assert np.nanmedian(fit.diagnostics["reprojection_error_px"]) < 6.0


def test_converges_where_the_two_stage_method_failed(right_model, realistic_study):
    rec = realistic_study.recordings[realistic_study.recordings.index(
        next(r for r in realistic_study.recordings if r.task == "grasp_bottle"))]
    data = rec.keypoints.data.copy()
    # in the second half the hand is seen by camera 0 only: nothing to triangulate there
    data[1:, 75:, :21] = np.nan
    sparse = Keypoints2D(data, rec.keypoints.camera_names, rec.keypoints.keypoint_names, 30)
    other = realistic_study.recordings[0]
    recordings = {"sparse": sparse, other.name: other.keypoints}
    two_stage = fit_two_stage(right_model, realistic_study.rig, recordings)
    assert two_stage.recording("sparse").status == "too_many_frames_flagged"
    result = fit_end_to_end(right_model, realistic_study.rig, recordings, initial=two_stage)
    assert result.report.converged and result.recording(other.name).converged
    fit = result.recording("sparse")
    arm = right_model.coordinates_in("arm")
    error = np.degrees(np.abs(fit.coordinates - rec.coordinates))[:, arm]
    # below the two-stage start's error on the frames it solved (measured 1.51 vs 3.90 deg: 0.39)
    start = two_stage.recording("sparse").coordinates
    solved = np.isfinite(start).all(axis=1)
    start_error = np.degrees(np.abs(start - rec.coordinates))[solved][:, arm].mean()
    assert np.isfinite(fit.coordinates).all() and error.mean() < 0.6 * start_error
    assert error[~solved].mean() < 0.6 * start_error  # and where it solved nothing (frames 75-149)
    assert "coarse start" in result.report.message
    # The solver converged, but a hand seen by one camera is not trusted: said, not hidden.
    assert fit.status == "too_many_frames_flagged" and not fit.converged
    assert "seen by fewer than two cameras" in fit.message and not fit.frame_ok[75:].any()
    assert fit.frame_ok[:70].mean() > 0.95


def test_worker_processes_give_the_same_fit(right_model):
    """workers = 2 (the initialisation's and the checks' per-recording steps in two processes): bit
    for bit the fit of one process."""
    study = syn.make_study(right_model, n_participants=1, tasks=("asl_b",), recordings_per_task=2,
                           duration=2.0, seed=8)
    recordings = {r.name: r.keypoints for r in study.recordings}
    one = fit_end_to_end(right_model, study.rig, recordings)
    two = fit_end_to_end(right_model, study.rig, recordings, EndToEndConfig(workers=2))
    np.testing.assert_array_equal(two.scales, one.scales)
    np.testing.assert_array_equal(two.offsets, one.offsets)
    assert two.report.iterations == one.report.iterations and two.converged == one.converged
    for a, b in zip(two.recordings, one.recordings, strict=True):
        np.testing.assert_array_equal(a.coordinates, b.coordinates)
        assert (a.status, a.warnings) == (b.status, b.warnings)


@pytest.fixture(scope="module")
def small_problem(right_model):
    """20 frames, every parameter free: LM from a perturbed start."""
    rig = syn.make_rig(seed=2)
    participant = syn.make_participant(right_model, "P01", seed=4)
    rec = syn.simulate_recording(right_model, rig, participant, "asl_l", duration=20 / 30,
                                 repetitions=1, seed=6)
    problem = EndToEndProblem(right_model, rig, {rec.name: rec.keypoints}, EndToEndConfig())
    rng = np.random.default_rng(1)
    q0 = rec.coordinates + np.radians(2) * rng.normal(size=rec.coordinates.shape)
    lm = solve_lm(problem, [q0], np.ones(6), right_model.default_offsets())
    return problem, q0, lm


@pytest.fixture(scope="module")
def program_problem(right_model):
    """10 frames with scales and offsets held (the programs SNOPT / IPOPT handle in seconds)."""
    rig = syn.make_rig(seed=2)
    participant = syn.make_participant(right_model, "P01", seed=4)
    rec = syn.simulate_recording(right_model, rig, participant, "asl_l", duration=10 / 30,
                                 repetitions=1, seed=6)
    config = EndToEndConfig(fit_scales=False, fit_offsets=False)
    problem = EndToEndProblem(right_model, rig, {rec.name: rec.keypoints}, config)
    q0 = rec.coordinates + np.radians(2) * np.random.default_rng(1).normal(size=rec.coordinates.shape)
    lm = solve_lm(problem, [q0], participant.scales, participant.offsets)
    return problem, participant, q0, lm


def _program(problem, participant):
    program = build_program(problem)
    hold_shared_parameters(program, participant.scales, participant.offsets, hold_scales=True,
                           hold_offsets=True)
    return program


def test_ceres_reaches_the_lm_optimum(small_problem, right_model):
    problem, q0, lm = small_problem
    warm = solve_with_ceres(problem, lm.q, lm.scales, lm.offsets)
    assert abs(warm.final_cost - lm.final_cost) / lm.final_cost < 1e-6
    cold = solve_with_ceres(problem, [q0], np.ones(6), right_model.default_offsets())
    assert lm.converged and cold.converged
    assert abs(cold.final_cost - lm.final_cost) / lm.final_cost < 1e-3
    assert cold.details["cache_misses"] == 0  # every frame block was served from the batch


@pytest.mark.parametrize("solver", ["snopt", "ipopt"])
def test_snopt_and_ipopt_stay_at_the_optimum(program_problem, solver):
    problem, participant, q0, lm = program_problem
    program = _program(problem, participant)
    program.set_initial_guess(lm.q, lm.scales, lm.offsets)
    result = solve_program(program, solver=solver, max_iterations=60, warm_start=True)
    warm = problem.cost(*program.solution(result))
    assert abs(warm - lm.final_cost) / lm.final_cost < 1e-6


def test_snopt_converges_from_a_cold_start_with_its_scaling(program_problem):
    """Variable scaling from the Gauss-Newton diagonal and a dense quasi-Newton Hessian (the
    defaults): SNOPT reaches its optimality tolerance and the LM's optimum from 2 deg off."""
    problem, participant, q0, lm = program_problem
    program = _program(problem, participant)
    program.set_initial_guess([q0], participant.scales, participant.offsets)
    result = solve_program(program, solver="snopt", max_iterations=1000)
    assert result.is_success(), result.get_solution_result()
    assert abs(problem.cost(*program.solution(result)) - lm.final_cost) / lm.final_cost < 1e-6
    assert len(program.prog.GetVariableScaling()) == program.prog.num_vars()  # every variable scaled


def test_ipopt_reports_a_cold_start_it_does_not_finish(program_problem):
    problem, participant, q0, lm = program_problem
    program = _program(problem, participant)
    program.set_initial_guess([q0], participant.scales, participant.offsets)
    result = solve_program(program, solver="ipopt", max_iterations=100)
    cold = problem.cost(*program.solution(result))
    start = problem.cost([q0], participant.scales, participant.offsets)
    # From a 2 deg perturbation in 100 iterations IPOPT's limited-memory quasi-Newton ends at 1.25x
    # the LM optimum: it must say so, and still have removed most of the cost.
    assert not result.is_success() and str(result.get_solution_result()).endswith("kIterationLimit")
    assert cold > lm.final_cost * (1 + 1e-3)
    assert (start - cold) / (start - lm.final_cost) > 0.9


def test_a_user_constraint_holds_in_the_program(program_problem, right_model):
    """Pinch: thumb and index fingertips 1 cm apart at frame 5, on top of the fit."""
    from pydrake.autodiffutils import AutoDiffXd, ExtractGradient, ExtractValue

    problem, participant, q0, lm = program_problem
    program = _program(problem, participant)
    names = ["thumb_tip", "index_tip"]

    def tip_distance(x):
        ad = x.dtype == object
        q = ExtractValue(x).ravel() if ad else np.asarray(x, float)
        kin = right_model.marker_kinematics(q, participant.scales, participant.offsets, markers=names)
        d = kin.positions[0, 0] - kin.positions[0, 1]
        distance = np.linalg.norm(d)
        if not ad:
            return np.array([distance])
        gradient = (d / distance) @ (kin.d_coordinates[0, 0] - kin.d_coordinates[0, 1])
        return np.array([AutoDiffXd(distance, gradient @ ExtractGradient(x))])

    f = 5
    program.prog.AddConstraint(tip_distance, [0.01], [0.01], program.q[0][f])
    program.set_initial_guess(lm.q, lm.scales, lm.offsets)
    result = solve_program(program, solver="snopt", max_iterations=300)
    q, scales, offsets = program.solution(result)
    tips = right_model.marker_kinematics(q[0][f], scales, offsets, markers=names,
                                         with_jacobians=False).positions[0]
    assert np.linalg.norm(tips[0] - tips[1]) == pytest.approx(0.01, abs=1e-6)
    before = right_model.marker_kinematics(lm.q[0][f], scales, offsets, markers=names,
                                           with_jacobians=False).positions[0]
    assert abs(np.linalg.norm(before[0] - before[1]) - 0.01) > 0.005  # the constraint was active
    assert problem.cost(q, scales, offsets) >= lm.final_cost * (1 - 1e-9)  # and it costs


def test_bspline_trajectories_fit_noise_only_keypoints(right_model):
    rig = syn.make_rig(seed=5)
    participant = syn.make_participant(right_model, "P01", seed=9, offset_sd=0.0)
    rec = syn.simulate_recording(right_model, rig, participant, "asl_o", duration=2.0,
                                 noise=NOISE_ONLY, repetitions=1, seed=3)
    config = EndToEndConfig(trajectory="bspline", knot_spacing_frames=2, fit_scales=False,
                            fit_offsets=False)
    problem = EndToEndProblem(right_model, rig, {rec.name: rec.keypoints}, config)
    start = rec.coordinates + np.radians(1) * np.random.default_rng(0).normal(size=rec.coordinates.shape)
    out = solve_lm(problem, [start], participant.scales, participant.offsets)
    assert out.converged
    rotations = ~right_model.is_translation
    start_error = np.degrees(np.abs(start - rec.coordinates))[:, rotations].mean()
    error = np.degrees(np.abs(out.q[0] - rec.coordinates))[:, rotations]
    assert start_error > 0.75 and error.mean() < 0.6 * start_error  # the fit removed most of the error
    assert np.all(out.q[0] >= right_model.lower_limits - 1e-12)
    assert np.all(out.q[0] <= right_model.upper_limits + 1e-12)
