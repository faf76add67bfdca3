"""The Laplace covariance of the end-to-end fit against the dense inverse of its Hessian."""

from dataclasses import replace

import numpy as np
import pytest

from drakehand import synthetic as syn
from drakehand.end_to_end.linearization import linearize
from drakehand.end_to_end.lm_solver import solve_lm
from drakehand.end_to_end.problem import EndToEndConfig, EndToEndProblem
from drakehand.end_to_end.uncertainty import laplace_covariance
from drakehand.model.anthropometry import ratio_prior_rows
from drakehand.model.keypoint_placement import chain_end_markers


def _dense_hessian(lin, n: int, n_q: int) -> np.ndarray:
    m = lin.H_yy.shape[0]
    H = np.zeros((n * n_q + m, n * n_q + m))
    for d, band in enumerate(lin.H_bands[0]):
        for i in range(n - d):
            a, b = slice(i * n_q, (i + 1) * n_q), slice((i + d) * n_q, (i + d + 1) * n_q)
            H[a, b] = band[i]
            H[b, a] = band[i].T
    H[:n * n_q, n * n_q:] = lin.H_vy[0].dense().reshape(n * n_q, m)
    H[n * n_q:, :n * n_q] = H[:n * n_q, n * n_q:].T
    H[n * n_q:, n * n_q:] = lin.H_yy
    return H


@pytest.mark.parametrize("n_frames", [7, 8])  # an odd count pads the last group of frames
def test_selected_inversion_matches_the_dense_inverse(right_model, n_frames):
    rig = syn.make_rig(seed=3)
    participant = syn.make_participant(right_model, "P01", seed=3)
    rec = syn.simulate_recording(right_model, rig, participant, "asl_l", duration=n_frames / 30, repetitions=1,
                                 seed=3)
    problem = EndToEndProblem(right_model, rig, {rec.name: rec.keypoints}, EndToEndConfig())
    out = solve_lm(problem, [rec.coordinates], participant.scales, participant.offsets)
    uncertainty = laplace_covariance(problem, out)

    G, n_q = right_model.n_scale_groups, right_model.n_coordinates
    y = np.r_[out.scales, out.offsets.ravel()]
    factor = uncertainty.residual_variance_px2 / problem.n_observations
    # the Hessian without the priors; the priors the objective has (P_o) and the precision they
    # claim (P_d), in the units of H = factor x the posterior's
    config = problem.config
    bare = EndToEndProblem(right_model, rig, {rec.name: rec.keypoints}, replace(
        config, offset_prior_weight_px2_per_m2=0.0, scale_prior_weight_px2=0.0, ratio_prior_weight=0.0))
    H_data = _dense_hessian(linearize(bare, out.q, y, G), n_frames, n_q)
    ratio_A, _ = ratio_prior_rows(right_model, config.priors.ratio_sd)
    m, v = len(y), n_frames * n_q
    P_d, P_o = np.zeros((m, m)), np.zeros((m, m))
    P_d[:G, :G] = factor * (np.eye(G) / config.priors.scale_sd**2 + ratio_A.T @ ratio_A)
    P_o[:G, :G] = config.scale_prior_weight_px2 * np.eye(G) + config.ratio_prior_weight * ratio_A.T @ ratio_A
    P_d[np.arange(G, m), np.arange(G, m)] = factor / config.priors.offset_sd_m**2
    P_o[np.arange(G, m), np.arange(G, m)] = config.offset_prior_weight_px2_per_m2
    for i, (along, _) in chain_end_markers(right_model.table).items():  # a fingertip: tighter across its axis
        rows = slice(G + 3 * i, G + 3 * i + 3)
        P_d[rows, rows] += factor * (1 / config.priors.tip_across_sd_m**2 - 1 / config.priors.offset_sd_m**2) * (
            np.eye(3) - np.outer(along, along))
    H_objective, pull = H_data.copy(), H_data.copy()
    H_objective[v:, v:] += P_o
    pull[v:, v:] += P_o @ np.linalg.inv(P_d) @ P_o  # the penalised estimate's error, averaged over the prior
    H = H_objective
    box = problem.bounds()
    lo, hi = box["q"]
    q = out.q[0]
    held = np.broadcast_to(problem.held[0], q.shape)
    at_bound = ~held & ((q <= lo + 1e-9) | (q >= hi - 1e-9))
    y_lo, y_hi = np.r_[box["scales"][0], box["offsets"][0]], np.r_[box["scales"][1], box["offsets"][1]]
    at_bound_y = (y <= y_lo + 1e-9) | (y >= y_hi - 1e-9)
    free = np.r_[~held.ravel(), np.ones(len(y), bool)]  # at a bound: free in the Hessian, NaN reported
    free_q, free_y = ~held & ~at_bound, ~at_bound_y
    assert free_q.sum() > 0.8 * q.size  # the comparison covers most coordinates
    dense = np.zeros_like(H)
    inverse = np.linalg.inv(H[np.ix_(free, free)])
    dense[np.ix_(free, free)] = factor * inverse @ pull[np.ix_(free, free)] @ inverse

    blocks = uncertainty.coordinate_covariance[0]
    for f in range(n_frames):
        expected = dense[f * n_q:(f + 1) * n_q, f * n_q:(f + 1) * n_q]
        ok = free_q[f][:, None] & free_q[f][None, :]
        np.testing.assert_allclose(blocks[f][ok], expected[ok], rtol=1e-5, atol=1e-14)
    shared = uncertainty.shared_covariance
    np.testing.assert_allclose(shared[np.ix_(free_y, free_y)], dense[n_frames * n_q:, n_frames * n_q:][
        np.ix_(free_y, free_y)], rtol=1e-5, atol=1e-16)
    assert np.isnan(np.diag(shared)[~free_y]).all()  # at a bound: not a Laplace estimate
    cross = uncertainty.coordinate_shared_covariance[0]
    for f in range(n_frames):
        expected = dense[f * n_q:(f + 1) * n_q, n_frames * n_q:]
        ok = free_q[f][:, None] & free_y[None, :]
        np.testing.assert_allclose(cross[f][ok], expected[ok], rtol=1e-5, atol=1e-14)
    assert np.isnan(uncertainty.coordinate_sd[0][at_bound]).all()
    assert (uncertainty.coordinate_sd[0][held] == 0).all()


def test_the_residual_variance_recovers_the_pixel_noise(right_model):
    """Gaussian pixel noise of 2 px only: sigma^2 per unit weight is the mean weight times 4 px^2
    (weights act as precisions). Over 2 s; in a 0.7 s repetition the smoothness term pulls the fit
    off the keypoints and sigma^2 is 1.8 x that."""
    rig = syn.make_rig(seed=4)
    participant = syn.make_participant(right_model, "P01", seed=4)
    noise = syn.KeypointNoise(pixel_sigma=2.0, confidence_sd=0.0, occluded_displacement_probability=0.0,
                              finger_swap_probability=0.0, hand_swap_probability=0.0, dropout_probability=0.0)
    rec = syn.simulate_recording(right_model, rig, participant, "asl_l", duration=60 / 30, repetitions=1,
                                 noise=noise, seed=4)
    problem = EndToEndProblem(right_model, rig, {rec.name: rec.keypoints}, EndToEndConfig())
    out = solve_lm(problem, [rec.coordinates], participant.scales, participant.offsets)
    uncertainty = laplace_covariance(problem, out)
    w = problem.recordings[0].weights
    expected = 4.0 * float(w[w > 0].mean())
    assert uncertainty.residual_variance_px2 == pytest.approx(expected, rel=0.1)


def test_the_distal_gauge_is_named(right_model):
    """A DIP flexion and the offsets of the markers around it (across the flexion plane: body y,
    the axis is x, the phalanx along -z) trade: the fit names them. The keypoints say nothing about
    the fingertip's offset across the plane: its posterior standard deviation is the declared
    prior's (1 mm)."""
    from drakehand.end_to_end.uncertainty import strong_correlations

    rig = syn.make_rig(seed=5)
    participant = syn.make_participant(right_model, "P01", seed=5)
    rec = syn.simulate_recording(right_model, rig, participant, "asl_l", duration=12 / 30, repetitions=1, seed=5)
    problem = EndToEndProblem(right_model, rig, {rec.name: rec.keypoints}, EndToEndConfig())
    out = solve_lm(problem, [rec.coordinates], participant.scales, participant.offsets)
    uncertainty = laplace_covariance(problem, out)
    pairs = strong_correlations(uncertainty, right_model.coordinate_names, right_model.scale_group_names,
                                right_model.marker_names)
    from drakehand.end_to_end import uncertainty as module
    for chunk in (1, 5):  # the shares made a few frames at a time: the same lines
        with pytest.MonkeyPatch.context() as patch:
            patch.setattr(module, "SHARE_CHUNK", chunk)
            assert strong_correlations(uncertainty, right_model.coordinate_names, right_model.scale_group_names,
                                       right_model.marker_names) == pairs
    dip = [p for p in pairs if p.startswith("dip2_flex vs ")]
    assert len(dip) == 1 and "offset[index_" in dip[0], pairs
    assert float(dip[0].rsplit("R^2", 1)[1]) >= 0.81
    G, tip = right_model.n_scale_groups, right_model.marker_names.index("index_tip")
    across = G + 3 * tip + 1
    posterior_sd = np.sqrt(uncertainty.shared_posterior_covariance[across, across])
    assert posterior_sd == pytest.approx(problem.config.priors.tip_across_sd_m, rel=0.1)
    # the estimate's error spreads wider: the objective's offset prior is weaker than the declared
    # one on 12 frames, so the fitted offset follows the noise more than the prior allows
    assert uncertainty.offset_sd[tip, 1] > posterior_sd


def test_the_directions_left_to_the_priors_are_the_gauges(right_model):
    """Generalised eigen-directions of the shared covariance against the priors': the fingertips'
    offsets across their flexion planes (body y) trade exactly with the DIP / IP angles, so the
    keypoints leave all of their prior variance; a knuckle's offset, seen from every camera
    with no joint to trade with, keeps little of it."""
    from drakehand.end_to_end.uncertainty import prior_dominated_directions

    rig = syn.make_rig(seed=5)
    participant = syn.make_participant(right_model, "P01", seed=5)
    rec = syn.simulate_recording(right_model, rig, participant, "asl_l", duration=2.0, repetitions=1, seed=5)
    problem = EndToEndProblem(right_model, rig, {rec.name: rec.keypoints}, EndToEndConfig())
    out = solve_lm(problem, [rec.coordinates], participant.scales, participant.offsets)
    uncertainty = laplace_covariance(problem, out)
    directions = prior_dominated_directions(uncertainty, problem, threshold=0.0, components=1)
    fractions = np.array([f for f, _ in directions])
    assert np.all((fractions > 0) & (fractions <= 1 + 1e-9))
    named = {text.split(" ")[0]: f for f, text in directions}
    for finger in ("thumb", "index", "middle", "ring", "little"):
        assert named.get(f"offset[{finger}_tip][1]", 0.0) > 0.95, directions[:8]
    assert max(f for f, text in directions if text.startswith("offset[middle_mcp]")) < 0.5
