"""The end-to-end program from the public API (build_program, add_marker_distance,
solve_program): the four solvers on one program. Known answers: SNOPT, IPOPT and "al" reach the
same optimum and multipliers of a small constrained program (three solvers, three methods: an
active-set SQP, an interior point and an augmented Lagrangian), constraints checked with the
model's kinematics, and a solver stopped by its iteration limit says so."""

import numpy as np
import pytest

import drakehand
from drakehand import add_marker_distance, build_program, solve_program
from drakehand import synthetic as syn
from drakehand.end_to_end.problem import EndToEndConfig, EndToEndProblem

FREE = ("elv_angle", "shoulder_elv", "shoulder_rot", "elbow_flexion", "pro_sup", "deviation", "flexion",
        "mcp2_flex", "mcp2_abd", "pip2_flex", "dip2_flex")


@pytest.fixture(scope="module")
def small(right_model):
    """3 frames; the arm and the index finger free (33 variables), everything else held; an index
    fingertip contact (3 cm from a point) and a thumb-index aperture at most 2 mm below the truth."""
    rig = syn.make_rig(seed=2)
    participant = syn.make_participant(right_model, "P01", seed=4)
    rec = syn.simulate_recording(right_model, rig, participant, "grasp_ball", duration=3 / 30, repetitions=1,
                                 seed=6)
    q0 = rec.coordinates + np.radians(2) * np.random.default_rng(1).normal(size=rec.coordinates.shape)
    problem = EndToEndProblem(right_model, rig, {rec.name: rec.keypoints},
                              EndToEndConfig(fit_scales=False, fit_offsets=False))
    true = right_model.marker_kinematics(rec.coordinates, participant.scales, participant.offsets,
                                         markers=["index_tip", "thumb_tip"], with_jacobians=False).positions
    centre = true[:, 0] + np.array([0.0, 0.0, 0.03])
    aperture = np.linalg.norm(true[:, 0] - true[:, 1], axis=1) - 0.002
    held = np.setdiff1d(np.arange(right_model.n_coordinates), right_model.coordinate_index(list(FREE)))

    def program(constraints: bool = True):
        program = build_program(problem, start=([q0], participant.scales, participant.offsets))
        program.prog.AddBoundingBoxConstraint(q0[:, held].ravel(), q0[:, held].ravel(), program.q[0][:, held].ravel())
        if constraints:
            add_marker_distance(program, "index_tip", points=centre, lower=0.03, upper=0.03, name="contact")
            add_marker_distance(program, "index_tip", other="thumb_tip", lower=0.0, upper=aperture, name="aperture")
        return program

    def violation(result) -> float:
        q = result.outcome.q[0]
        tips = right_model.marker_kinematics(q, participant.scales, participant.offsets,
                                             markers=["index_tip", "thumb_tip"], with_jacobians=False).positions
        contact = np.abs(np.linalg.norm(tips[:, 0] - centre, axis=1) - 0.03)
        above = np.maximum(np.linalg.norm(tips[:, 0] - tips[:, 1], axis=1) - aperture, 0.0)
        return float(max(contact.max(), above.max()))

    return program, violation


def test_the_three_names_are_public():
    assert {"build_program", "add_marker_distance", "solve_program", "ProgramResult"} <= set(drakehand.__all__)


def test_snopt_ipopt_and_al_agree_on_a_small_constrained_program(small):
    program, violation = small
    results = {}
    for solver, options in [("al", {}), ("snopt", {"tolerance": 1e-8}), ("ipopt", {})]:
        p = program()
        results[solver] = solve_program(p, solver, constraint_tolerance=1e-10, **options)
        r = results[solver]
        assert r.is_success(), (solver, r.get_solution_result(), r.outcome.message)
        assert r.get_solver_id() == solver
        assert violation(r) < 1e-8, solver
        assert r.kkt["primal"] < 1e-8 and r.kkt["stationarity_scaled"] < 1e-4, (solver, r.kkt)
        np.testing.assert_allclose(r.GetSolution(p.q[0]), r.outcome.q[0])
    best = min(r.get_optimal_cost() for r in results.values())
    for solver, r in results.items():
        assert (r.get_optimal_cost() - best) / best < 1e-6, solver
    # the same multipliers (Drake's duals have the opposite sign): the contact rows and the
    # aperture rows, active or not
    reference = np.concatenate(results["snopt"].multipliers)
    assert np.abs(reference[:3]).min() > 10  # the contact holds against the detections
    for solver in ("al", "ipopt"):
        np.testing.assert_allclose(np.concatenate(results[solver].multipliers), reference, rtol=1e-3, atol=0.05)
    assert results["snopt"].get_solver_details().info == 1 and results["ipopt"].get_solver_details().status == 0


@pytest.mark.parametrize("solver", ["lm", "al", "snopt", "ipopt"])
def test_a_solver_stopped_by_its_iteration_limit_is_not_converged(small, solver):
    program, _ = small
    p = program(constraints=solver != "lm")
    result = solve_program(p, solver, max_iterations=2)
    assert not result.is_success() and not result.outcome.converged
    assert result.outcome.final_cost < result.outcome.initial_cost  # it did move
    expected = {"lm": "NO_CONVERGENCE", "al": "NO_CONVERGENCE", "snopt": "kIterationLimit",
                "ipopt": "kIterationLimit"}[solver]
    assert result.get_solution_result() == expected, result.outcome.message


def test_lm_takes_no_constraints_and_unknown_solvers_are_named(small):
    program, _ = small
    with pytest.raises(ValueError, match="solver 'lm': the program has constraints"):
        solve_program(program(), "lm")
    with pytest.raises(ValueError, match="solver"):
        solve_program(program(), "newton")

