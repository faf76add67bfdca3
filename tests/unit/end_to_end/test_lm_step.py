"""The Gauss-Newton step of the structured LM solver against a dense solve of the same damped
normal equations: exact for one arm (block Cholesky + Schur complement), and for two arms the
decoupled-preconditioned conjugate gradients converging to it."""

from dataclasses import replace

import numpy as np
import pytest

from drakehand import synthetic as syn
from drakehand.end_to_end import linearization as lz
from drakehand.end_to_end import lm_solver, step_system
from drakehand.end_to_end.losses import RobustLoss
from drakehand.end_to_end.problem import EndToEndConfig, EndToEndProblem
from drakehand.end_to_end.shared_blocks import SharedBlocks, layout_of
from drakehand.end_to_end.step_system import StepSystem, solve_step


def scene(model, task, seed, frames_s=1.0):
    rig = syn.make_rig(seed=seed)
    participant = syn.make_participant(model, "P01", seed=seed + 1)
    rec = syn.simulate_recording(model, rig, participant, task, duration=frames_s, seed=seed + 2)
    return EndToEndProblem(model, rig, {rec.name: rec.keypoints}, EndToEndConfig()), rec, participant


def linearization(model, task, seed, frames_s=1.0):
    problem, rec, participant = scene(model, task, seed, frames_s)
    rng = np.random.default_rng(seed)
    q = rec.coordinates + np.radians(3) * rng.normal(size=rec.coordinates.shape)
    y = np.r_[participant.scales + 0.02 * rng.normal(size=model.n_scale_groups),
              (participant.offsets + 0.003 * rng.normal(size=participant.offsets.shape)).ravel()]
    return problem, lz.linearize(problem, [q], y, model.n_scale_groups)


def dense_step(lin, free_v, free_y, damping):
    """The damped system assembled densely on the free variables and solved by numpy."""
    Hb, g, Hvy, free = lin.H_bands[0], lin.g_vars[0], lin.H_vy[0].dense(), free_v[0]
    n, n_q = g.shape
    K = np.zeros((n * n_q, n * n_q))
    for d, block in enumerate(Hb):
        for i in range(n - d):
            K[i * n_q:(i + 1) * n_q, (i + d) * n_q:(i + d + 1) * n_q] = block[i]
            if d:
                K[(i + d) * n_q:(i + d + 1) * n_q, i * n_q:(i + 1) * n_q] = block[i].T
    K[np.diag_indices_from(K)] += damping * np.clip(np.diag(K), 1e-6, 1e32)
    y_diag = np.diag(lin.H_yy)
    H_yy = lin.H_yy + np.diag(damping * np.clip(y_diag, 1e-6, 1e32))
    A = np.block([[K, Hvy.reshape(n * n_q, -1)], [Hvy.reshape(n * n_q, -1).T, H_yy]])
    b = -np.r_[g.ravel(), lin.g_y]
    keep = np.r_[free.ravel(), free_y]
    x = np.zeros_like(b)
    x[keep] = np.linalg.solve(A[np.ix_(keep, keep)], b[keep])
    return x[:n * n_q].reshape(n, n_q), x[n * n_q:], A, b


@pytest.fixture(scope="module")
def two_arms(both_model):
    return linearization(both_model, "bottle_cap", seed=4)


@pytest.mark.parametrize("damping", [1e-6, 1e-3, 1e-1])
def test_one_arm_step_is_the_exact_solution(right_model, damping):
    problem, lin = linearization(right_model, "grasp_ball", seed=7, frames_s=0.8)
    free_v = [np.ones_like(lin.g_vars[0], bool)]
    free_y = np.ones(lin.g_y.size, bool)
    assert len(problem.coordinate_blocks) == 1
    dV, dy, decrease = solve_step(lin, free_v, free_y, damping, lz.step_blocks(problem))
    dV_ref, dy_ref, _, _ = dense_step(lin, free_v, free_y, damping)
    np.testing.assert_allclose(dV[0], dV_ref, atol=1e-8 * np.abs(dV_ref).max())
    np.testing.assert_allclose(dy, dy_ref, atol=1e-8 * np.abs(dy_ref).max())
    # the undamped model's decrease from the solve's own quantities is the one the Hessian gives
    assert decrease == pytest.approx(lz.predicted_decrease(lin, dV, dy), rel=1e-8)


@pytest.mark.parametrize("chunk", [1, 4])
def test_one_arm_step_made_a_chunk_of_blocks_at_a_time_is_the_exact_solution(right_model, chunk, monkeypatch):
    """L^{-1} H_vy of the exact chain made ``chunk`` blocks at a time (each from the previous one's
    last block), some variables held."""
    monkeypatch.setattr(step_system, "FORWARD_CHUNK", chunk)
    problem, lin = linearization(right_model, "grasp_ball", seed=7, frames_s=0.8)
    rng = np.random.default_rng(chunk)
    free_v = [rng.random(lin.g_vars[0].shape) > 0.1]
    free_y = rng.random(lin.g_y.size) > 0.1
    dV, dy, decrease = solve_step(lin, free_v, free_y, 1e-3, lz.step_blocks(problem))
    dV_ref, dy_ref, _, _ = dense_step(lin, free_v, free_y, 1e-3)
    np.testing.assert_allclose(dV[0], dV_ref, atol=1e-8 * np.abs(dV_ref).max())
    np.testing.assert_allclose(dy, dy_ref, atol=1e-8 * np.abs(dy_ref).max())
    assert decrease == pytest.approx(lz.predicted_decrease(lin, dV, dy), rel=1e-8)


@pytest.mark.parametrize("damping", [1e-6, 1e-3, 1e-1])
def test_two_arm_step_converges_to_the_exact_solution(two_arms, damping):
    problem, lin = two_arms
    blocks = lz.step_blocks(problem)
    model = problem.model
    sides = np.array(model.coordinate_sides)
    thorax = np.flatnonzero(sides == "")
    assert [list(cols) for cols, _, _ in blocks] == [list(np.flatnonzero(sides == s)) for s in ("",) + model.sides]
    assert all(list(seen) == list(thorax) for _, seen, _ in problem.coordinate_blocks[1:])  # each arm on the thorax
    rng = np.random.default_rng(1)
    free_v = [rng.random(lin.g_vars[0].shape) > 0.05]  # some coordinates held at a bound
    free_y = np.ones(lin.g_y.size, bool)
    dV_ref, dy_ref, A, b = dense_step(lin, free_v, free_y, damping)
    x_ref = np.r_[dV_ref.ravel(), dy_ref]

    # (eta = 0: on until the model decrease stops growing, at rounding); the double factorisation
    # (the fallback) to rounding, the float32 one (the default) to its backward error: n eps of float32
    # in P (2e-3 at damping 1e-6), far below the truncation of the LM's eta = 0.1 (3-55 %)
    for precision, tolerance in (("float64", 1e-6), ("float32", 5e-3)):
        system = StepSystem(lin, free_v, free_y, damping, blocks, precision=precision)
        assert system.decoupled and all(c.L.dtype == np.dtype(precision) for chains in system.factors for c in chains)
        # the iterations' right-hand side L_P^{-1} b, from the factorisation's own forward substitution of b,
        # is the half-solve of b by the factors (to their rounding), and not that half-solve made again
        from_factorisation = np.concatenate([c.Yb.ravel() for chains in system.factors for c in chains]
                                            + [system._schur_triangular(system.b_y, False)])
        half_solved = system.half_forward(system.b)
        np.testing.assert_allclose(from_factorisation, half_solved, rtol=0,
                                   atol=(1e-4 if precision == "float32" else 1e-10) * np.abs(half_solved).max())
        x_cg, Q = system.conjugate_gradients(eta=0.0, max_iterations=400)
        first = system.preconditioned_rhs()
        for x_prime, tol in ((x_cg, tolerance), (first, None)):
            dV, dy = system.unpack(x_prime)
            x = np.r_[dV[0].ravel(), dy]
            assert np.all(dV[0][~free_v[0]] == 0)
            decrease, best = b @ x - 0.5 * x @ A @ x, b @ x_ref - 0.5 * x_ref @ A @ x_ref
            if tol is None:  # the preconditioner alone is already a good step
                assert 0.7 * best < decrease <= best * (1 + 1e-9)
            else:
                assert np.linalg.norm(x - x_ref) < tol * np.linalg.norm(x_ref)
                assert decrease > (1 - 1e-6) * best
        # the undamped model decrease from the iterations' own Q is the Hessian's for their step
        x_prime, damped = system.conjugate_gradients()
        dV, dy = system.unpack(x_prime)
        assert system.model_decrease(damped, dV, dy) == pytest.approx(
            lz.predicted_decrease(lin, dV, dy), rel=1e-3 if precision == "float32" else 1e-8)

    # the default rule (eta = 0.1) stops within a few percent of the exact step's model decrease
    dV, dy, decrease = solve_step(lin, free_v, free_y, damping, blocks)
    x = np.r_[dV[0].ravel(), dy]
    assert b @ x - 0.5 * x @ A @ x > 0.9 * (b @ x_ref - 0.5 * x_ref @ A @ x_ref)
    assert decrease == pytest.approx(lz.predicted_decrease(lin, dV, dy), rel=1e-3)


def test_a_step_float32_cannot_factor_is_made_in_double(two_arms, monkeypatch):
    """Where the float32 factorisation fails (a block or S not positive definite at its rounding),
    the whole step is the double system's."""
    problem, lin = two_arms
    blocks = lz.step_blocks(problem)
    free_v, free_y = [np.ones(lin.g_vars[0].shape, bool)], np.ones(lin.g_y.size, bool)
    expected = StepSystem(lin, free_v, free_y, 1e-3, blocks, precision="float64")
    expected = expected.unpack(expected.conjugate_gradients()[0])
    original, made = StepSystem.__init__, []

    def float32_fails(self, *args, precision="float32", **kwargs):
        made.append(precision)
        if precision == "float32":
            raise np.linalg.LinAlgError("block 3: matrix not positive definite (potrf info 7)")
        original(self, *args, precision=precision, **kwargs)

    monkeypatch.setattr(StepSystem, "__init__", float32_fails)
    dV, dy, _ = solve_step(lin, free_v, free_y, 1e-3, blocks)
    assert made == ["float32", "float64"]
    np.testing.assert_array_equal(dV[0], expected[0][0])
    np.testing.assert_array_equal(dy, expected[1])


def test_a_schur_complement_float32_cannot_factor_makes_the_step_in_double(two_arms, monkeypatch):
    """S made from the float32 chains is within float32's rounding of the double one; where it is not
    numerically positive definite the whole step is the double system's."""
    problem, lin = two_arms
    blocks = lz.step_blocks(problem)
    free_v, free_y = [np.ones(lin.g_vars[0].shape, bool)], np.ones(lin.g_y.size, bool)
    single, double = (StepSystem(lin, free_v, free_y, 1e-3, blocks, precision=p).S[0] for p in ("float32", "float64"))
    single, double = (np.tril(c) @ np.tril(c).T for c in (single, double))
    assert 0 < np.abs(single - double).max() < 1e-5 * np.abs(double).max()
    expected = StepSystem(lin, free_v, free_y, 1e-3, blocks, precision="float64")
    expected = expected.unpack(expected.conjugate_gradients()[0])
    real, calls = step_system.cho_factor, []

    def failing_once(a, *args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            raise np.linalg.LinAlgError("2-th leading minor of the array is not positive definite")
        return real(a, *args, **kwargs)

    monkeypatch.setattr(step_system, "cho_factor", failing_once)
    dV, dy, _ = solve_step(lin, free_v, free_y, 1e-3, blocks)
    assert len(calls) == 2
    np.testing.assert_array_equal(dV[0], expected[0][0])
    np.testing.assert_array_equal(dy, expected[1])


def test_two_arm_fit_reaches_the_exact_steps_optimum(both_model):
    """The whole LM fit with the decoupled steps ends where the fit with exact steps ends."""
    problem, rec, _ = scene(both_model, "ball_pass", seed=9)
    q0 = rec.coordinates + np.radians(2) * np.random.default_rng(2).normal(size=rec.coordinates.shape)
    start = (np.ones(both_model.n_scale_groups), both_model.default_offsets())
    decoupled = lm_solver.solve_lm(problem, [q0], *start)
    problem.coordinate_blocks = [(np.arange(both_model.n_coordinates), np.zeros(0, int),
                                  np.arange(len(problem.keypoint_names)))]
    exact = lm_solver.solve_lm(problem, [q0], *start)
    assert decoupled.converged and exact.converged
    assert abs(decoupled.final_cost - exact.final_cost) < 1e-5 * exact.final_cost
    difference = np.degrees(np.abs(decoupled.q[0] - exact.q[0]))
    digits = both_model.coordinates_in(*both_model.digit_groups)
    arms = np.setdiff1d(np.arange(both_model.n_coordinates), digits)
    # the same optimum; fingers differ most along the DIP / fingertip-offset trade (only the offset
    # prior decides it, so the cost is flat there)
    assert difference[:, arms].max() < 0.5 and difference.mean() < 0.2


@pytest.mark.parametrize("arms", ["one", "two"])
def test_a_reused_workspace_gives_the_steps_of_fresh_memory(right_model, two_arms, arms):
    """The step's arrays kept from step to step (the LM's workspace, overwritten in place) change
    nothing: steps with other damping and other held variables one after another are bit for bit
    those made in fresh memory."""
    problem, lin = linearization(right_model, "grasp_ball", seed=7, frames_s=0.8) if arms == "one" else two_arms
    blocks = lz.step_blocks(problem)
    rng = np.random.default_rng(3)
    workspace = {}
    for damping in (1e-3, 1e-1, 1e-6):
        free_v = [rng.random(lin.g_vars[0].shape) > 0.1]
        free_y = rng.random(lin.g_y.size) > 0.1
        dV, dy, decrease = solve_step(lin, free_v, free_y, damping, blocks, workspace)
        dV_fresh, dy_fresh, decrease_fresh = solve_step(lin, free_v, free_y, damping, blocks)
        np.testing.assert_array_equal(dV[0], dV_fresh[0])
        np.testing.assert_array_equal(dy, dy_fresh)
        assert decrease == decrease_fresh
    # (one arm's exact chain makes L^{-1} H_vy a chunk at a time: no whole right-hand sides kept)
    assert {key[-1] for key in workspace} == ({"B", "D", "E"} if arms == "two" else {"D", "E"})
    # (the decoupled chains are assembled and factored in float32, the precision of their conjugate gradients)
    assert {a.dtype for a in workspace.values()} == {np.dtype(np.float32 if arms == "two" else np.float64)}


def test_a_linearisation_in_an_earlier_ones_arrays_equals_a_fresh_one(right_model):
    problem, rec, participant = scene(right_model, "grasp_ball", seed=5, frames_s=0.5)
    rng = np.random.default_rng(5)
    G = right_model.n_scale_groups

    def point():
        q = rec.coordinates + np.radians(3) * rng.normal(size=rec.coordinates.shape)
        y = np.r_[participant.scales, participant.offsets.ravel()]
        return [q], y + 0.002 * rng.normal(size=y.size)

    earlier = lz.linearize(problem, *point(), G)
    V, y = point()
    fresh = lz.linearize(problem, V, y, G)
    reused = lz.linearize(problem, V, y, G, None, earlier)
    assert reused.H_vy[0] is earlier.H_vy[0] and reused.H_bands[0][0] is earlier.H_bands[0][0]
    for a, b in [(reused.H_vy[0].dense(), fresh.H_vy[0].dense()), (reused.g_vars[0], fresh.g_vars[0]),
                 (reused.H_yy, fresh.H_yy)] + \
            list(zip(reused.H_bands[0], fresh.H_bands[0])):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("dense_off_bands", [False, True])
def test_predicted_decrease_is_the_dense_quadratic_models(two_arms, dense_off_bands):
    _, lin = two_arms
    rng = np.random.default_rng(3)
    lin = replace(lin, H_bands=[[h.copy() for h in lin.H_bands[0]]], dense_off_bands=dense_off_bands)
    if dense_off_bands:  # full blocks off the diagonal (cross-frame terms of a program)
        for h in lin.H_bands[0][1:]:
            h += 0.1 * rng.normal(size=h.shape)
    d_v, d_y = 1e-2 * rng.normal(size=lin.g_vars[0].shape), 1e-3 * rng.normal(size=lin.g_y.shape)
    *_, A, b = dense_step(lin, [np.ones_like(lin.g_vars[0], bool)], np.ones(lin.g_y.size, bool), 0.0)
    d = np.r_[d_v.ravel(), d_y]
    expected = float(b @ d - 0.5 * d @ A @ d)  # b = -g
    assert lz.predicted_decrease(lin, [d_v], d_y) == pytest.approx(expected, rel=1e-10)


def test_group_normal_terms_add_each_block_where_it_belongs():
    """The compiled per-group pass against einsum: H, g, and H_vy in three blocks of which only
    some hold a keypoint's offsets; entries already there are added to."""
    rng = np.random.default_rng(7)
    F, K, G, n_q = 4, 5, 2, 7
    A = rng.normal(size=(F, K, 3, 3))
    AtA, R, S, b = A @ A.transpose(0, 1, 3, 2), rng.normal(size=(F, K, 3, 3)), rng.normal(size=(F, K, 3, G)), \
        rng.normal(size=(F, K, 3))
    keys, cols = np.array([1, 2, 4]), np.array([0, 2, 3, 5, 6])  # the group's keypoints and coordinates
    J = rng.normal(size=(F, len(keys), 3, len(cols)))
    marker = np.array([0, 1, 2, 3, 4])  # keypoint k shows marker k: offsets at G + 3 k
    m = G + 3 * K
    layout = [(np.array([0, 1]), np.arange(m)),  # everything
              (np.array([2, 3, 5]), np.r_[0, 1, G + 3 * 2 + np.arange(3), G + 3 * 4 + np.arange(3)]),
              (np.array([4, 6]), np.r_[0, 1, G + 3 * 1 + np.arange(3)])]
    H_vy = SharedBlocks.zeros(F, layout, m)
    H_vy.buffer[...] = rng.normal(size=H_vy.buffer.shape)
    H, g = rng.normal(size=(F, n_q, n_q)), rng.normal(size=(F, n_q))
    expected_H, expected_g, expected_vy = H.copy(), g.copy(), H_vy.dense()
    T = np.einsum("fkab,fkbi->fkai", AtA[:, keys], J)  # AtA J (F, Kg, 3, n)
    expected_H[:, cols[:, None], cols] += np.einsum("fkai,fkaj->fij", J, T)
    expected_g[:, cols] += np.einsum("fkai,fka->fi", J, b[:, keys])
    dense = np.zeros((F, n_q, m))
    dense[:, cols, :G] = np.einsum("fkai,fkas->fis", T, S[:, keys])
    for k, key in enumerate(keys):
        dense[:, cols, G + 3 * marker[key] + np.arange(3)[:, None]] = np.einsum("fai,fac->fci", T[:, k], R[:, key])
    held = np.zeros((n_q, m), bool)
    for c, shared in layout:
        held[c[:, None], shared] = True
    expected_vy += np.where(held, dense, 0.0)  # (what no block holds is left out)
    lz.add_group_normal_terms(AtA, b, keys, J, S, R, cols, H, g, H_vy, H_vy.shared_columns(np.arange(G)),
                                      H_vy.shared_columns(G + 3 * marker[keys]))
    np.testing.assert_allclose(H, expected_H, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(g, expected_g, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(H_vy.dense(), expected_vy, rtol=1e-13, atol=1e-13)
    assert held.sum() < held.size and not held[4, G + 3 * 2]  # (the test has entries not held)
    with pytest.raises(ValueError, match="do not match"):
        lz.add_group_normal_terms(AtA, b, keys, J, S, R, cols, H, g, H_vy, H_vy.shared_columns(np.arange(G)),
                                          H_vy.shared_columns(G + 3 * marker[keys])[:, :2])


def test_group_normal_terms_visit_only_the_scale_groups_that_move_the_group():
    """Given the scale groups that move its keypoints, the per-group pass skips the others and adds the
    same terms as when it visits every group (S zero there)."""
    rng = np.random.default_rng(8)
    F, K, G, n_q = 3, 4, 5, 6
    A = rng.normal(size=(F, K, 3, 3))
    AtA, R, S, b = A @ A.transpose(0, 1, 3, 2), rng.normal(size=(F, K, 3, 3)), rng.normal(size=(F, K, 3, G)), \
        rng.normal(size=(F, K, 3))
    keys, cols, moving = np.array([0, 2, 3]), np.array([0, 1, 3, 4]), np.array([1, 3, 4])
    S[:, keys[:, None], :, np.setdiff1d(np.arange(G), moving)[None, :]] = 0.0  # (the group's keypoints)
    J = rng.normal(size=(F, len(keys), 3, len(cols)))
    m = G + 3 * K
    layout = [(np.arange(n_q), np.arange(m))]
    results = []
    for scales in (None, moving):
        H_vy = SharedBlocks.zeros(F, layout, m)
        H, g = np.zeros((F, n_q, n_q)), np.zeros((F, n_q))
        lz.add_group_normal_terms(AtA, b, keys, J, S, R, cols, H, g, H_vy, H_vy.shared_columns(np.arange(G)),
                                          H_vy.shared_columns(G + 3 * keys), scales)
        results.append((H, g, H_vy.dense()))
    for everything, visited in zip(*results):
        np.testing.assert_allclose(visited, everything, rtol=1e-13, atol=1e-14)
    assert np.abs(results[0][2][:, cols][:, :, moving]).min() > 0  # (the visited groups' terms are there)
    with pytest.raises(ValueError, match="do not match"):
        lz.add_group_normal_terms(AtA, b, keys, J, S, R, cols, H, g, H_vy, H_vy.shared_columns(np.arange(G)),
                                          H_vy.shared_columns(G + 3 * keys), np.array([G]))


@pytest.mark.parametrize("arms", ["one", "two"])
def test_linearisation_is_the_gauss_newton_hessian_of_the_residual_jacobians(right_model, both_model, arms):
    """H_f, H_vy and the reprojection part of H_yy against J^T J assembled from the residuals'
    own Jacobian factors (``ReprojectionBatch.irls_form``: Ceres' robust-loss model) at a point
    off the optimum, with a robust loss."""
    model = right_model if arms == "one" else both_model
    rig = syn.make_rig(seed=3)
    participant = syn.make_participant(model, "P01", seed=4)
    rec = syn.simulate_recording(model, rig, participant, "bottle_cap" if arms == "two" else "grasp_ball",
                                 duration=0.25, seed=5)
    problem = EndToEndProblem(model, rig, {rec.name: rec.keypoints},
                              EndToEndConfig(loss=RobustLoss("cauchy", 4.0)))
    rng = np.random.default_rng(6)
    q = rec.coordinates + np.radians(3) * rng.normal(size=rec.coordinates.shape)
    G, M = model.n_scale_groups, model.n_markers
    y = np.r_[participant.scales + 0.02 * rng.normal(size=G), (participant.offsets + 0.003 * rng.normal(
        size=participant.offsets.shape)).ravel()]
    H_f, _, H_qy, H_yy, _ = lz.frame_terms(problem, 0, q, y, G, lz.shared_layout(problem, 0))
    batch = problem.reprojection(0, q, y[:G], y[G:].reshape(M, 3))
    _, A = batch.irls_form()  # (F, C, K, 2, 3): sqrt(w rho') d e / d p
    F, K = q.shape[0], len(problem.keypoint_names)
    J_y = np.zeros((F, K, 3, G + 3 * M))  # d p / d y
    J_y[..., :G] = batch.dp_ds
    for k, mk in enumerate(problem.marker_index):
        J_y[:, k, :, G + 3 * mk:G + 3 * mk + 3] = batch.R_WB[:, k]
    Jq = np.einsum("fckap,fkpi->fckai", A, batch.dp_dq)
    Jy = np.einsum("fckap,fkpi->fckai", A, J_y)
    expected_f = np.einsum("fckai,fckaj->fij", Jq, Jq)
    expected_vy = np.einsum("fckai,fckaj->fij", Jq, Jy)
    assert np.abs(expected_vy).max() > 0
    np.testing.assert_allclose(H_f, expected_f, rtol=1e-10, atol=1e-10 * np.abs(expected_f).max())
    np.testing.assert_allclose(H_qy.dense(), expected_vy, rtol=1e-10, atol=1e-10 * np.abs(expected_vy).max())
    expected_yy = np.einsum("fckai,fckaj->ij", Jy, Jy)
    np.testing.assert_allclose(H_yy, expected_yy, rtol=1e-10, atol=1e-10 * np.abs(expected_yy).max())


def test_two_arm_shared_blocks_hold_every_entry_of_the_whole_hessian(two_arms, both_model):
    """H_vy by coordinate blocks (each arm's rows only on the scales and its own markers' offsets)
    equals the whole (n, n_q, m) array made by the same linearisation in one block, with about 40 %
    fewer entries stored."""
    problem, lin = two_arms
    assert len(lin.H_vy[0].rows) == 3  # thorax, right arm, left arm
    G, m = both_model.n_scale_groups, lin.H_yy.shape[0]
    rng = np.random.default_rng(2)
    q = np.clip(rng.normal(scale=0.2, size=(problem.recordings[0].keypoints.n_frames, both_model.n_coordinates)),
                both_model.lower_limits, both_model.upper_limits)
    y = np.r_[np.ones(G), 0.002 * rng.normal(size=m - G)]
    whole = layout_of(None, both_model.n_coordinates, m)
    grouped = lz.shared_layout(problem, 0)
    _, _, H_whole, _, _ = lz.frame_terms(problem, 0, q, y, G, whole)
    _, _, H_grouped, _, _ = lz.frame_terms(problem, 0, q, y, G, grouped)
    dense = H_whole.whole()
    assert np.abs(dense).max() > 0
    np.testing.assert_array_equal(H_grouped.dense(), dense)
    stored = sum(r.size for r in H_grouped.rows)
    assert stored < 0.65 * dense.size


def dense_operator(apply, size):
    return np.column_stack([apply(e) for e in np.eye(size)])


def exact_product(system, x):
    """W^T A W x' (A the damped Hessian on the free variables) from the linearisation itself: the system
    the step's conjugate gradients solve."""
    x_v, x_y = system.split(x)
    y_full = np.zeros(system.m)
    y_full[system.active] = x_y
    xs = [np.where(free, system.transform(xv, t), 0.0) for free, xv, t in zip(system.free_v, x_v, system.transforms)]
    Hx_v, Hx_y = lz.hessian_product(system.lin, xs, y_full)
    out_v = [system.transform(np.where(free, h + lam * xv, 0.0), t, transpose=True)
             for free, h, lam, xv, t in zip(system.free_v, Hx_v, system.diagonal_v, xs, system.transforms)]
    return system.pack(out_v, Hx_y[system.active] + system.damping_y * x_y)


def apply_preconditioner(system, r):
    """P^{-1} r = L_P^{-T} L_P^{-1} r by the system's two half-solves."""
    return system.half_backward(system.half_forward(r))


def preconditioned_conjugate_gradients(multiply, b, precondition, iterations):
    """Textbook preconditioned conjugate gradients from x = 0, a fixed number of iterations (the oracle
    of the split-preconditioned iterations the step makes)."""
    x, r = np.zeros_like(b), b.copy()
    z = precondition(r)
    p, rz = z.copy(), r @ z
    for _ in range(iterations):
        Ap = multiply(p)
        alpha = rz / (p @ Ap)
        x, r = x + alpha * p, r - alpha * Ap
        z = precondition(r)
        rz, rz_old = r @ z, rz
        p = z + (rz / rz_old) * p
    return x


def test_the_coupling_left_out_of_the_preconditioner_is_exactly_what_couple_adds(both_model):
    """W^T A W = P + Delta: the step system's product minus the preconditioner's matrix (dense,
    column by column) is the smoothness coupling :meth:`couple` applies."""
    problem, lin = linearization(both_model, "ball_pass", seed=6, frames_s=0.25)
    rng = np.random.default_rng(2)
    free_v = [rng.random(lin.g_vars[0].shape) > 0.05]
    system = StepSystem(lin, free_v, np.ones(lin.g_y.size, bool), 1e-3, lz.step_blocks(problem), precision="float64")
    size = len(system.b)
    keep = np.r_[free_v[0].ravel(), np.ones(len(system.active), bool)]  # (the system is on the free ones)
    on_free = np.ix_(keep, keep)
    A = dense_operator(lambda x: exact_product(system, x), size)[on_free]
    P = np.linalg.inv(dense_operator(lambda r: apply_preconditioner(system, r), size))[on_free]
    Delta = dense_operator(system.couple, size)[on_free]
    scale = np.abs(A).max()
    assert np.abs(Delta).max() > 1e-6 * scale  # (a coupling there is)
    np.testing.assert_allclose(A - P, Delta, atol=1e-9 * scale)


def test_split_preconditioned_iterates_are_the_preconditioned_ones(two_arms):
    problem, lin = two_arms
    free_v = [np.random.default_rng(5).random(lin.g_vars[0].shape) > 0.05]
    system = StepSystem(lin, free_v, np.ones(lin.g_y.size, bool), 1e-3, lz.step_blocks(problem), precision="float64")
    for iterations in (1, 3):
        split, _ = system.conjugate_gradients(eta=0.0, max_iterations=iterations)
        plain = preconditioned_conjugate_gradients(lambda x: exact_product(system, x), system.b,
                                                   lambda r: apply_preconditioner(system, r), iterations)
        np.testing.assert_allclose(split, plain, rtol=1e-7, atol=1e-9 * np.abs(plain).max())
