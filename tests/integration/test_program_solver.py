"""Solver "al": the end-to-end MathematicalProgram with the user's costs and constraints, by an
augmented Lagrangian around the structured LM. Known answers: the LM's optimum (no user terms),
the LM with a coordinate fixed by its bounds (a linear equality or an active inequality on that
coordinate is the same problem), and constraints checked with the model's kinematics."""

import numpy as np
import pytest
from pydrake.autodiffutils import AutoDiffXd, ExtractGradient, ExtractValue, InitializeAutoDiff

from drakehand import synthetic as syn
from drakehand.end_to_end import fit_end_to_end
from drakehand.end_to_end.augmented_lagrangian import solve_augmented_lagrangian
from drakehand.end_to_end.frame_constraints import add_marker_distance
from drakehand.end_to_end.lm_solver import Bounds, solve_lm
from drakehand.end_to_end.problem import EndToEndConfig, EndToEndProblem
from drakehand.end_to_end.program_lowering import build_program, hold_shared_parameters
from drakehand.end_to_end.program_solver import solve_program, solve_with_augmented_lagrangian, solve_with_program


@pytest.fixture(scope="module")
def recording(right_model):
    rig = syn.make_rig(seed=2)
    participant = syn.make_participant(right_model, "P01", seed=4)
    rec = syn.simulate_recording(right_model, rig, participant, "grasp_ball", duration=12 / 30,
                                 repetitions=1, seed=6)
    q0 = rec.coordinates + np.radians(2) * np.random.default_rng(1).normal(size=rec.coordinates.shape)
    return rig, participant, rec, q0


def _held_program(model, rig, participant, rec, q_start):
    problem = EndToEndProblem(model, rig, {rec.name: rec.keypoints}, EndToEndConfig(fit_scales=False,
                                                                                    fit_offsets=False))
    program = build_program(problem)
    hold_shared_parameters(program, participant.scales, participant.offsets, hold_scales=True, hold_offsets=True)
    program.set_initial_guess(q_start, participant.scales, participant.offsets)
    return problem, program


def test_without_user_terms_it_reaches_the_lm_optimum(right_model, recording):
    rig, participant, rec, q0 = recording
    problem = EndToEndProblem(right_model, rig, {rec.name: rec.keypoints}, EndToEndConfig())
    scales0, offsets0 = np.ones(right_model.n_scale_groups), right_model.default_offsets()
    lm = solve_lm(problem, [q0], scales0, offsets0)
    program = build_program(problem, start=([q0], scales0, offsets0))
    result = solve_augmented_lagrangian(program)
    assert lm.converged and result.is_success()
    assert abs(result.get_optimal_cost() - lm.final_cost) / lm.final_cost < 1e-6
    np.testing.assert_allclose(result.GetSolution(program.q[0]), result.outcome.q[0])
    np.testing.assert_allclose(result.GetSolution(program.scales), lm.scales, atol=1e-3)
    assert result.kkt["stationarity_scaled"] < 1e-3 and result.kkt["primal"] == 0.0
    fitted = fit_end_to_end(right_model, rig, {rec.name: rec.keypoints}, EndToEndConfig(solver="al"))
    assert fitted.report.converged and fitted.report.solver == "al"


def test_a_linear_equality_or_an_active_inequality_is_the_bound_it_states(right_model, recording):
    """q[f][elbow] == v and q[f][elbow] <= v (v below the optimum) are the LM with that
    coordinate's bounds [v, v] / [lower, v]: same optimum, multiplier = minus the gradient there."""
    rig, participant, rec, q0 = recording
    problem, program = _held_program(right_model, rig, participant, rec, [q0])
    lm = solve_lm(problem, [q0], participant.scales, participant.offsets)
    f, i = 5, right_model.coordinate_index("elbow_flexion")
    v = lm.q[0][f, i] - 0.1
    for kind in ("equality", "inequality"):
        _, program = _held_program(right_model, rig, participant, rec, lm.q)
        x = program.q[0][f, i]
        if kind == "equality":  # (the matrix forms: an expression of one variable becomes a bounding box)
            program.prog.AddLinearEqualityConstraint(np.ones((1, 1)), [v], [x])
        else:
            program.prog.AddLinearConstraint(np.ones((1, 1)), [-np.inf], [v], [x])
        result = solve_augmented_lagrangian(program)
        lo, hi = right_model.lower_limits.copy(), right_model.upper_limits.copy()
        v_lo, v_hi = np.tile(lo, (rec.keypoints.n_frames, 1)), np.tile(hi, (rec.keypoints.n_frames, 1))
        v_hi[f, i] = v
        if kind == "equality":
            v_lo[f, i] = v
        G, M = right_model.n_scale_groups, right_model.n_markers
        y = np.r_[participant.scales, participant.offsets.ravel()]
        bounded = solve_lm(problem, lm.q, participant.scales, participant.offsets,
                           bounds=Bounds([v_lo], [v_hi], y, y), function_tolerance=1e-10)
        assert result.is_success(), result.outcome.message
        assert abs(result.GetSolution(x) - v) < 1e-8
        assert abs(result.get_optimal_cost() - bounded.final_cost) / bounded.final_cost < 1e-6
        assert result.get_optimal_cost() > lm.final_cost  # the constraint costs something
        np.testing.assert_allclose(result.outcome.q[0], bounded.q[0], atol=2e-3)
        assert G + 3 * M == len(y) and result.multipliers[0][0] > 0  # pushes x down: active upper bound
        assert result.kkt["stationarity_scaled"] < 1e-3


def test_nonlinear_user_constraints_hold_at_the_solution(right_model, recording):
    """Fingertip on a sphere (equality per frame) and a thumb-index distance of at least 4 cm
    (inequality), checked with the model's kinematics; a user quadratic cost is minimised too."""
    rig, participant, rec, q0 = recording
    problem, program = _held_program(right_model, rig, participant, rec, [q0])
    lm = solve_lm(problem, [q0], participant.scales, participant.offsets)
    program.set_initial_guess(lm.q, participant.scales, participant.offsets)
    frames = [2, 3, 4]
    tips = right_model.marker_kinematics(lm.q[0][frames], participant.scales, participant.offsets,
                                         markers=["index_tip", "thumb_tip"], with_jacobians=False).positions
    center = tips[:, 0] + np.array([0.0, 0.0, 0.05])  # the sphere's surface 1 cm from the fitted tip
    radius = 0.04

    def distance_constraint(markers, target):
        def constraint(x):
            ad = x.dtype == object
            q = ExtractValue(x).ravel() if ad else np.asarray(x, float)
            kin = right_model.marker_kinematics(q, participant.scales, participant.offsets, markers=markers)
            p = kin.positions[0]
            d = p[0] - (target if target is not None else p[1])
            dist = np.linalg.norm(d)
            if not ad:
                return np.array([dist])
            J = kin.d_coordinates[0, 0] - (0 if target is not None else kin.d_coordinates[0, 1])
            return np.array([AutoDiffXd(dist, ((d / dist) @ J) @ ExtractGradient(x))])
        return constraint

    for k, f in enumerate(frames):
        program.prog.AddConstraint(distance_constraint(["index_tip"], center[k]), [radius], [radius],
                                   program.q[0][f])
    program.prog.AddConstraint(distance_constraint(["index_tip", "thumb_tip"], None), [0.04], [np.inf],
                               program.q[0][3])
    i = right_model.coordinate_index("flexion")
    program.prog.AddQuadraticCost(np.eye(1) * 10.0, np.zeros(1), 0.0, program.q[0][6, i:i + 1])
    result = solve_augmented_lagrangian(program)
    assert result.is_success(), result.outcome.message
    q = result.outcome.q[0]
    at = right_model.marker_kinematics(q, participant.scales, participant.offsets,
                                       markers=["index_tip", "thumb_tip"], with_jacobians=False).positions
    gaps = np.linalg.norm(at[frames, 0] - center, axis=1) - radius
    assert np.abs(gaps).max() < 1e-6
    assert np.linalg.norm(at[3, 0] - at[3, 1]) > 0.04 - 1e-6
    assert result.kkt["primal"] < 1e-6 and result.kkt["stationarity_scaled"] < 1e-3
    assert result.kkt["complementarity"] < 1e-6
    cost = problem.cost([q], participant.scales, participant.offsets) + 5.0 * q[6, i] ** 2
    assert abs(result.get_optimal_cost() - cost) < 1e-9 * cost
    assert cost > lm.final_cost


def test_what_it_cannot_take_is_named(right_model, recording):
    rig, participant, rec, q0 = recording
    _, program = _held_program(right_model, rig, participant, rec, [q0])
    ball = program.prog.NewContinuousVariables(1, "ball_x")
    program.prog.SetInitialGuess(ball, [0.0])
    with pytest.raises(ValueError, match=r"decision variables the end-to-end problem does not have \(ball_x"):
        solve_augmented_lagrangian(program)
    _, program = _held_program(right_model, rig, participant, rec, [q0])
    program.prog.AddLinearEqualityConstraint(program.q[0][0, 0] - program.q[0][5, 0] == 0)
    with pytest.raises(ValueError, match="couples frames 5 apart"):
        solve_augmented_lagrangian(program)


def test_frame_constraints_match_per_frame_ones_and_finite_differences(right_model, recording):
    """add_marker_distance: the per-frame binding's AutoDiff gradient against central differences
    of its value, and the same optimum as the hand-written per-frame constraints of the test above."""
    rig, participant, rec, q0 = recording
    problem, program = _held_program(right_model, rig, participant, rec, [q0])
    lm = solve_lm(problem, [q0], participant.scales, participant.offsets)
    frames = [2, 3, 4]
    tips = right_model.marker_kinematics(lm.q[0][frames], participant.scales, participant.offsets,
                                         markers=["index_tip"], with_jacobians=False).positions[:, 0]
    center, radius = tips + np.array([0.0, 0.0, 0.05]), 0.04
    results = []
    for coding in ("frame constraint", "per frame"):
        _, program = _held_program(right_model, rig, participant, rec, lm.q)
        if coding == "frame constraint":
            sphere = add_marker_distance(program, "index_tip", points=center, frames=frames, lower=radius,
                                         upper=radius)
            evaluator = sphere.bindings[1].evaluator()
            x = np.r_[lm.q[0][3], participant.scales, participant.offsets[right_model.marker_index("index_tip")]]
            gradient = ExtractGradient(evaluator.Eval(InitializeAutoDiff(x)))[0]
            h = 1e-6
            numeric = [(evaluator.Eval(x + h * e)[0] - evaluator.Eval(x - h * e)[0]) / (2 * h) for e in np.eye(len(x))]
            np.testing.assert_allclose(gradient, numeric, atol=1e-7)
        else:
            for k, f in enumerate(frames):
                def on_sphere(z, k=k):
                    ad = z.dtype == object
                    q = ExtractValue(z).ravel() if ad else np.asarray(z, float)
                    kin = right_model.marker_kinematics(q, participant.scales, participant.offsets,
                                                        markers=["index_tip"])
                    d = kin.positions[0, 0] - center[k]
                    dist = np.linalg.norm(d)
                    if not ad:
                        return np.array([dist])
                    return np.array([AutoDiffXd(dist, ((d / dist) @ kin.d_coordinates[0, 0]) @ ExtractGradient(z))])
                program.prog.AddConstraint(on_sphere, [radius], [radius], program.q[0][f])
        result = solve_augmented_lagrangian(program)
        assert result.is_success(), result.outcome.message
        results.append(result)
    a, b = results
    assert abs(a.get_optimal_cost() - b.get_optimal_cost()) < 1e-6 * b.get_optimal_cost()
    np.testing.assert_allclose(a.outcome.q[0], b.outcome.q[0], atol=2e-3)
    at = right_model.marker_kinematics(a.outcome.q[0][frames], participant.scales, participant.offsets,
                                       markers=["index_tip"], with_jacobians=False).positions[:, 0]
    assert np.abs(np.linalg.norm(at - center, axis=1) - radius).max() < 1e-6


def test_the_second_order_correction_leaves_a_third_order_constraint_error(right_model, recording):
    """A step h along a direction moves a nonlinear constraint off its linearisation by O(h^2);
    after the correction of the step (solver "al"), by O(h^3): halving h divides it by about 8."""
    from drakehand.end_to_end import augmented_lagrangian, linearization

    rig, participant, rec, q0 = recording
    problem, program = _held_program(right_model, rig, participant, rec, [q0])
    tips = right_model.marker_kinematics(q0[[2, 3, 4]], participant.scales, participant.offsets,
                                         markers=["index_tip"], with_jacobians=False).positions[:, 0]
    add_marker_distance(program, "index_tip", points=tips + [0.0, 0.0, 0.05], frames=[2, 3, 4], lower=0.04,
                        upper=0.04)
    layout = augmented_lagrangian._layout(program)
    costs, constraints = augmented_lagrangian._user_terms(program, layout)
    terms = augmented_lagrangian._UserTerms(layout, costs, constraints, 1e4)
    V, y = layout.scatter(program.prog.GetInitialGuess(program.prog.decision_variables()))
    lin = linearization.linearize(problem, V, y, right_model.n_scale_groups, terms)
    free = [np.ones_like(V[0], bool)]
    x0 = layout.gather(V, y)
    c0 = np.concatenate(terms.constraint_values(x0)).ravel()
    (g, _, _, J, _), = terms._linearized[1]
    direction = np.random.default_rng(3).normal(size=V[0].shape)
    errors = {"plain": [], "corrected": []}
    for h in (1e-3, 5e-4, 2.5e-4, 1.25e-4):
        V_new = [V[0] + h * direction]
        x1 = layout.gather(V_new, y)
        predicted = c0 + np.einsum("brk,bk->br", J, x1[g.index] - x0[g.index]).ravel()
        corrected = terms.correct_step(V, y, V_new, y, lin.H_bands, free)
        for kind, W in (("plain", V_new), ("corrected", corrected)):
            c = np.concatenate(terms.constraint_values(layout.gather(W, y))).ravel()
            errors[kind].append(np.abs(c - predicted).max())
    plain, fixed = np.array(errors["plain"]), np.array(errors["corrected"])
    np.testing.assert_allclose(plain[:-1] / plain[1:], 4.0, rtol=0.25)
    np.testing.assert_allclose(fixed[:-1] / fixed[1:], 8.0, rtol=0.3)
    assert fixed[-1] < 0.1 * plain[-1]


# -------------------------------------------------------------------------------------------------
# Failure said, not hidden: an infeasible constraint and the iteration limit
# -------------------------------------------------------------------------------------------------
def _contradiction(program, right_model, f=4):
    """elbow flexion + forearm rotation at frame f equal to two values 0.2 rad apart."""
    i, j = right_model.coordinate_index("elbow_flexion"), right_model.coordinate_index("pro_sup")
    x = [program.q[0][f, i], program.q[0][f, j]]
    program.prog.AddLinearEqualityConstraint(np.ones((1, 2)), [1.0], x)
    program.prog.AddLinearEqualityConstraint(np.ones((1, 2)), [1.2], x)


def test_al_reports_an_infeasible_constraint(right_model, recording):
    rig, participant, rec, q0 = recording
    _, program = _held_program(right_model, rig, participant, rec, [q0])
    _contradiction(program, right_model)
    result = solve_augmented_lagrangian(program, max_outer_iterations=6)
    assert not result.is_success() and result.get_solution_result() == "INFEASIBLE_OR_NOT_CONVERGED"
    assert not result.outcome.converged and result.outcome.status == "INFEASIBLE_OR_NOT_CONVERGED"
    assert result.kkt["primal"] > 0.05  # the two rows cannot both be within 0.1 of their values
    assert "constraint violation" in result.outcome.message and "after 6 multiplier updates" in result.outcome.message


@pytest.mark.parametrize("solver", ["al", "snopt"])
def test_the_iteration_limit_is_not_convergence(right_model, recording, solver):
    """Two iterations from 2 deg off: the solver says it stopped short, and the fit's recordings
    are "not_converged" (a failure), not converged."""
    rig, participant, rec, q0 = recording
    config = EndToEndConfig(solver=solver, max_iterations=2, fit_scales=False, fit_offsets=False)
    problem = EndToEndProblem(right_model, rig, {rec.name: rec.keypoints}, config)
    solve = solve_with_augmented_lagrangian if solver == "al" else solve_with_program
    outcome = solve(problem, [q0], participant.scales, participant.offsets)
    assert not outcome.converged and outcome.status != "CONVERGENCE"
    assert outcome.final_cost < outcome.initial_cost  # it did move
    if solver == "snopt":
        assert outcome.status == "kIterationLimit"
    fitted = fit_end_to_end(right_model, rig, {rec.name: rec.keypoints},
                            EndToEndConfig(solver=solver, max_iterations=2, uncertainty=False))
    assert not fitted.report.converged
    assert fitted.recordings[0].status == "not_converged" and fitted.recordings[0].severity == "failure"


def test_snopt_reports_an_infeasible_constraint(right_model, recording):
    rig, participant, rec, q0 = recording
    _, program = _held_program(right_model, rig, participant, rec, [q0])
    _contradiction(program, right_model)
    result = solve_program(program, solver="snopt", max_iterations=200)
    assert not result.is_success()
    assert str(result.get_solution_result()).endswith("kInfeasibleConstraints"), result.get_solution_result()
