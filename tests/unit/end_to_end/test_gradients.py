"""Every cost and residual of the end-to-end problem against central finite differences:
the LM gradient, the square-root residual Jacobians (the Ceres blocks), the program's costs."""

import numpy as np
import pytest

from drakehand import synthetic as syn
from drakehand.end_to_end import ceres_lowering, linearization
from drakehand.end_to_end.losses import RobustLoss
from drakehand.end_to_end.problem import EndToEndConfig, EndToEndProblem
from drakehand.end_to_end.program_lowering import _ReprojectionCost, build_program


@pytest.fixture(scope="module", params=["huber", "cauchy"])
def setup(request, right_model):
    rig = syn.make_rig(seed=1)
    participant = syn.make_participant(right_model, "P01", seed=2)
    rec = syn.simulate_recording(right_model, rig, participant, "grasp_ball", duration=0.3,
                                 repetitions=1, seed=3)  # 9 frames, noisy, outliers possible
    config = EndToEndConfig(loss=RobustLoss(request.param, 4.0))
    problem = EndToEndProblem(right_model, rig, {rec.name: rec.keypoints}, config)
    rng = np.random.default_rng(0)
    q = rec.coordinates + np.radians(2) * rng.normal(size=rec.coordinates.shape)
    scales = participant.scales + 0.01 * rng.normal(size=6)
    offsets = participant.offsets + 0.002 * rng.normal(size=participant.offsets.shape)
    return problem, q, scales, offsets


def relative_error(a, b):
    return np.max(np.abs(a - b)) / np.max(np.abs(b))


def test_lm_gradient_matches_the_objective(setup):
    problem, q, scales, offsets = setup
    G = 6
    y = np.r_[scales, offsets.ravel()]
    lin = linearization.linearize(problem, [q], y, G)

    def half_cost(q_, y_):
        return 0.5 * problem.cost([q_], y_[:G], y_[G:].reshape(-1, 3))

    h = 1e-6
    for f in (0, 4):
        numeric = np.array([(half_cost(q + h * _unit(q.shape, f, i), y) -
                             half_cost(q - h * _unit(q.shape, f, i), y)) / (2 * h) for i in range(34)])
        assert relative_error(lin.g_vars[0][f], numeric) < 1e-6
    idx = np.concatenate([np.arange(G), (G + 3 * problem.marker_index[[0, 8, 20]][:, None]
                                         + np.arange(3)).ravel()])
    numeric = np.array([(half_cost(q, y + h * np.eye(y.size)[i]) - half_cost(q, y - h * np.eye(y.size)[i]))
                        / (2 * h) for i in idx])
    assert relative_error(lin.g_y[idx], numeric) < 1e-6


def _unit(shape, f, i):
    e = np.zeros(shape)
    e[f, i] = 1.0
    return e


def test_ceres_frame_block_jacobians(setup):
    problem, q, scales, offsets = setup
    cache = ceres_lowering._Cache(problem)
    f = 4
    cost = ceres_lowering._FrameCost(cache, problem, 0, f, q.shape[0])
    params = [q[f - 1].copy(), q[f].copy(), q[f + 1].copy(), scales.copy(), offsets.ravel().copy()]

    def evaluate(p, jac=None):
        cache.compute([np.r_[q[:f - 1], p[0][None], p[1][None], p[2][None], q[f + 2:]]], p[3], p[4],
                      jac is not None)
        r = np.zeros(cost.n_res)
        cost.Evaluate(p, r, jac)
        return r

    sizes = [34, 34, 34, 6, offsets.size]
    jac = [np.zeros(cost.n_res * n) for n in sizes]
    residuals = evaluate(params, jac)
    # |r~|^2 of the reprojection rows equals the robust objective of the frame
    batch = problem.reprojection(0, q[f][None], scales, offsets, np.array([f]), jacobians=False)
    assert np.sum(residuals[:cost.n_reprojection] ** 2) == pytest.approx(batch.cost(), rel=1e-12)
    h = 1e-6
    for b, n in enumerate(sizes):
        J = jac[b].reshape(cost.n_res, n)
        columns = range(n) if n <= 34 else 3 * problem.marker_index[[1, 12]][:, None] + np.arange(3)
        for i in np.ravel(list(columns)):
            plus = [p.copy() for p in params]
            minus = [p.copy() for p in params]
            plus[b][i] += h
            minus[b][i] -= h
            numeric = (evaluate(plus) - evaluate(minus)) / (2 * h)
            assert np.max(np.abs(J[:, i] - numeric)) < 1e-6 * max(1.0, np.max(np.abs(numeric)))


def test_program_costs_match_the_problem_and_their_gradients(setup):
    problem, q, scales, offsets = setup
    program = build_program(problem)
    x = np.r_[q.ravel(), scales, offsets.ravel()]
    values = np.zeros(program.prog.num_vars())
    for v, value in zip(np.r_[program.q[0].ravel(), program.scales, program.offsets.ravel()], x):
        values[program.prog.FindDecisionVariableIndex(v)] = value
    total = sum(program.prog.EvalBinding(b, values)[0] for b in program.prog.GetAllCosts())
    assert total == pytest.approx(problem.cost([q], scales, offsets), rel=1e-10)
    cost = _ReprojectionCost(problem, 0, np.array([3, 4]))  # a run of two frames
    z = np.r_[q[3:5].ravel(), scales, offsets.ravel()]
    _, gradient = cost.value_and_gradient(z)
    h = 1e-6
    n = 2 * q.shape[1] + scales.size  # both frames' coordinates, the scales, two markers' offsets
    idx = np.concatenate([np.arange(n), (n + 3 * problem.marker_index[[4, 27]][:, None] + np.arange(3)).ravel()])
    numeric = np.array([(cost(z + h * np.eye(z.size)[i]) - cost(z - h * np.eye(z.size)[i])) / (2 * h)
                        for i in idx])
    assert relative_error(gradient[idx], numeric) < 1e-6


def test_lm_gradient_in_bspline_control_points(right_model):
    rig = syn.make_rig(seed=1)
    participant = syn.make_participant(right_model, "P01", seed=2)
    rec = syn.simulate_recording(right_model, rig, participant, "asl_b", duration=0.5,
                                 repetitions=1, seed=3)
    problem = EndToEndProblem(right_model, rig, {rec.name: rec.keypoints},
                              EndToEndConfig(trajectory="bspline", knot_spacing_frames=3))
    V = problem.bases[0].fit(rec.coordinates) + np.radians(1) * np.random.default_rng(0).normal(
        size=(problem.bases[0].n_variables, 34))
    y = np.r_[participant.scales, participant.offsets.ravel()]
    lin = linearization.linearize(problem, [V], y, 6)
    h = 1e-6

    def half_cost(V_):
        return 0.5 * problem.cost([V_], y[:6], y[6:].reshape(-1, 3))

    for i in (0, 2):
        numeric = np.array([(half_cost(V + h * _unit(V.shape, i, j)) - half_cost(V - h * _unit(V.shape, i, j)))
                            / (2 * h) for j in range(34)])
        assert relative_error(lin.g_vars[0][i], numeric) < 1e-6


def test_compiled_normal_terms_equal_the_reprojection_batch(setup):
    """The problem's compiled reprojection pass gives the cost and Gauss-Newton terms of its
    NumPy ReprojectionBatch (Ceres' robust-loss model, irls_form)."""
    problem, q, scales, offsets = setup
    cost, JtJ, Jte, _ = problem.normal_terms(0, q, scales, offsets)
    batch = problem.reprojection(0, q, scales, offsets)
    res, A = batch.irls_form()  # (F, C, K, 2), (F, C, K, 2, 3)
    assert cost == pytest.approx(batch.cost(), rel=1e-13)
    assert problem.reprojection_cost(0, q, scales, offsets) == pytest.approx(batch.cost(), rel=1e-13)
    assert relative_error(JtJ, np.einsum("fckai,fckaj->fkij", A, A)) < 1e-13
    assert relative_error(Jte, np.einsum("fckai,fcka->fki", A, res)) < 1e-12


@pytest.mark.parametrize("side", ["right", "both"])
def test_the_linearisation_by_chunks_of_frames_is_the_one_batch_exactly(side, right_model, both_model, monkeypatch):
    """Frames linearised a chunk at a time (bounded temporaries) give every block bit for bit as all
    frames at once: 7-frame and 3-frame chunks of a 20-frame recording, one arm and two arms."""
    model = right_model if side == "right" else both_model
    rig = syn.make_rig(seed=1)
    participant = syn.make_participant(model, "P01", seed=2)
    task = "grasp_ball" if side == "right" else "bottle_cap"
    rec = syn.simulate_recording(model, rig, participant, task, duration=20 / 30, repetitions=1, seed=3)
    problem = EndToEndProblem(model, rig, {rec.name: rec.keypoints}, EndToEndConfig())
    G = model.n_scale_groups
    y = np.r_[participant.scales, participant.offsets.ravel()]
    q = rec.coordinates + np.radians(1) * np.random.default_rng(0).normal(size=rec.coordinates.shape)
    monkeypatch.setattr(linearization, "FRAME_CHUNK", 10**9)
    whole = linearization.linearize(problem, [q], y, G)
    for chunk in (7, 3):
        monkeypatch.setattr(linearization, "FRAME_CHUNK", chunk)
        parts = linearization.linearize(problem, [q], y, G)
        for a, b in [*zip(whole.H_bands[0], parts.H_bands[0]), (whole.g_vars[0], parts.g_vars[0]),
                     (whole.H_yy, parts.H_yy), (whole.g_y, parts.g_y), (whole.H_vy[0].buffer, parts.H_vy[0].buffer)]:
            assert np.array_equal(a, b), chunk
    assert np.abs(whole.H_yy).max() > 0 and np.abs(whole.H_vy[0].buffer).max() > 0
