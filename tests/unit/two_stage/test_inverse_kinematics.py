"""Per-frame IK: exact recovery on clean targets; least squares and SNOPT reach the same optimum."""

import numpy as np
import pytest

from drakehand.two_stage.inverse_kinematics import IKConfig, initial_pose, initial_poses, solve_ik, solve_ik_together


@pytest.fixture(scope="module")
def clean(clean_grasp):
    return clean_grasp[1:]


def test_least_squares_recovers_the_coordinates(right_model, clean):
    participant, rec, names, targets = clean
    sol = solve_ik(right_model, targets, names, participant.scales, participant.offsets,
                   IKConfig(continuity_weight=0.0))  # (the markers alone: exact)
    assert sol.ok.all()
    error_deg = np.degrees(np.abs(sol.q - rec.coordinates))
    assert error_deg[:, 3:].max() < 0.01  # well inside the required 2 degrees
    assert 1e3 * np.abs(sol.q - rec.coordinates)[:, :3].max() < 0.01  # thorax translation, mm
    assert np.all(sol.q >= right_model.lower_limits) and np.all(sol.q <= right_model.upper_limits)


def test_the_continuity_pass_moves_clean_poses_little(right_model, clean):
    """On exact targets the pull towards the 9-frame median costs the fingers at most a degree or two
    where the grasp turns, the arm far less, and on average next to nothing."""
    participant, rec, names, targets = clean
    sol = solve_ik(right_model, targets, names, participant.scales, participant.offsets, IKConfig(dip_pip_weight=0.0))
    error_deg = np.degrees(np.abs(sol.q - rec.coordinates))[:, ~right_model.is_translation]
    arm = right_model.coordinate_index(["elv_angle", "shoulder_elv", "shoulder_rot", "elbow_flexion", "pro_sup"])
    assert sol.ok.all()
    assert error_deg.max() < 2.5 and error_deg.mean() < 0.2
    assert np.degrees(np.abs(sol.q - rec.coordinates))[:, arm].max() < 1.0
    # with the DIP-PIP prior too (the default): this grasp's DIPs are not 2/3 of its PIPs, and the
    # prior moves them by up to 2.8 deg, the arm not at all
    sol = solve_ik(right_model, targets, names, participant.scales, participant.offsets)
    error_deg = np.degrees(np.abs(sol.q - rec.coordinates))[:, ~right_model.is_translation]
    dips = [i for i, n in enumerate(np.array(right_model.coordinate_names)[~right_model.is_translation])
            if n.startswith(("dip", "pip"))]
    assert error_deg.max() < 3.5 and error_deg.mean() < 0.3, (error_deg.max(), error_deg.mean())
    assert np.delete(error_deg, dips, axis=1).max() < 2.5
    assert np.degrees(np.abs(sol.q - rec.coordinates))[:, arm].max() < 1.0


def test_the_continuity_pass_stops_a_barely_seen_joint_jumping(right_model):
    """A participant whose little finger's DIP and tip markers sit 5 mm apart (offsets of 2 sd): with
    1.5 mm of noise on each target, the per-frame optimum of the DIP jumps by more than 60 degrees
    between frames; pulled towards its 9-frame median it does not, and is nearer the truth."""
    from drakehand import synthetic as syn

    participant = syn.make_participant(right_model, "P01", seed=0)
    rig = syn.make_rig(seed=0)
    rec = syn.simulate_recording(right_model, rig, participant, "asl_a", duration=6.0,
                                 noise=syn.KeypointNoise.none(), seed=1)
    names = rec.keypoints.keypoint_names
    markers = right_model.marker_index(names)
    tip, dip = names.index("little_tip"), names.index("little_dip")
    assert 1e3 * np.linalg.norm(rec.markers_W[0, markers[tip]] - rec.markers_W[0, markers[dip]]) < 6.0
    noisy = rec.markers_W[:, markers] + np.random.default_rng(3).normal(scale=0.0015, size=(len(rec.coordinates),
                                                                                           len(names), 3))
    i = right_model.coordinate_index("dip5_flex")
    results = {}
    for weight in (0.0, IKConfig().continuity_weight):
        sol = solve_ik(right_model, noisy, names, participant.scales, participant.offsets,
                       IKConfig(continuity_weight=weight))
        assert sol.ok.all()
        results[weight] = (np.degrees(np.abs(np.diff(sol.q[:, i]))).max(),
                           np.degrees(np.abs(sol.q[:, i] - rec.coordinates[:, i])).mean())
    (jump_off, error_off), (jump_on, error_on) = results.values()
    assert jump_off > 60.0 and jump_on < 60.0
    assert error_on < 0.7 * error_off


@pytest.mark.parametrize("task", ["asl_a", "grasp_bottle"])
def test_the_dip_pip_prior_steadies_a_barely_seen_dip(right_model, task):
    """The participant whose little DIP and tip markers sit 5 mm apart, 1.5 mm of noise per target:
    the DIP pulled towards 2/3 of its PIP (the default ``dip_pip_weight``) is nearer the truth (5.4 /
    6.1 deg against 6.9 / 9.9 deg measured), jumps less, and the fingers as a whole gain."""
    from drakehand import synthetic as syn

    participant = syn.make_participant(right_model, "P01", seed=0)
    rec = syn.simulate_recording(right_model, syn.make_rig(seed=0), participant, task, duration=6.0,
                                 noise=syn.KeypointNoise.none(), seed=1)
    names = rec.keypoints.keypoint_names
    noisy = rec.markers_W[:, right_model.marker_index(names)] + np.random.default_rng(3).normal(
        scale=0.0015, size=(len(rec.coordinates), len(names), 3))
    i = right_model.coordinate_index("dip5_flex")
    fingers = np.concatenate([right_model.coordinates_in(g) for g in ("index", "middle", "ring", "little")])
    out = []
    for weight in (0.0, IKConfig().dip_pip_weight):
        sol = solve_ik(right_model, noisy, names, participant.scales, participant.offsets,
                       IKConfig(dip_pip_weight=weight))
        error = np.degrees(np.abs(sol.q - rec.coordinates))
        out.append((error[:, i].mean(), np.degrees(np.abs(np.diff(sol.q[:, i]))).max(), error[:, fingers].mean()))
    (dip_off, jump_off, fingers_off), (dip_on, jump_on, fingers_on) = out
    assert dip_on < 0.85 * dip_off and jump_on < jump_off and fingers_on < fingers_off, out


def test_the_robust_continuity_pass_lets_an_outlying_target_go(right_model, clean):
    """Exact targets but the index tip's 3 cm off in every fifth frame (a wrong view's): with Huber's
    weights at 5 mm from the median pose (``robust_scale_m``) the index finger's joints in those frames
    stay nearer the truth than with every marker at full weight (5.1 against 10.0 deg measured); the
    clean frames pay where the grasp moves away from its median (0.83 against 0.55 deg): why it is
    not the default."""
    participant, rec, names, targets = clean
    bad = targets.copy()
    tip = list(names).index("index_tip")
    frames = np.arange(2, len(bad) - 2, 5)
    bad[frames, tip] += np.array([0.0, 0.03, 0.0])
    index = right_model.coordinates_in("index")
    errors = {}
    for scale in (0.0, 0.005):
        sol = solve_ik(right_model, bad, names, participant.scales, participant.offsets, IKConfig(robust_scale_m=scale))
        assert sol.ok.all()
        error = np.degrees(np.abs(sol.q - rec.coordinates))[:, index]
        errors[scale] = (error[frames].mean(), np.delete(error, frames, axis=0).mean())
    (bad_full, clean_full), (bad_robust, clean_robust) = errors.values()
    assert bad_robust < 0.6 * bad_full, errors
    assert clean_robust < clean_full + 0.5, errors


def test_snopt_and_least_squares_reach_the_same_per_frame_optimum(right_model, clean):
    participant, rec, names, targets = clean
    rng = np.random.default_rng(0)
    noisy = targets[::12] + rng.normal(scale=0.003, size=targets[::12].shape)
    noisy[2, 5] = np.nan  # a missing marker is dropped from the costs
    start = rec.coordinates[0]
    ls = solve_ik(right_model, noisy, names, participant.scales, participant.offsets,
                  IKConfig(tolerance=1e-12, continuity_weight=0.0), q_start=start)
    snopt = solve_ik(right_model, noisy, names, participant.scales, participant.offsets,
                     IKConfig(solver="snopt", tolerance=1e-12), q_start=start)
    assert ls.ok.all() and snopt.solver_success.all()
    np.testing.assert_allclose(snopt.cost, ls.cost, rtol=1e-5)
    assert np.degrees(np.abs(snopt.q - ls.q)).max() < 0.05


def test_frames_at_the_iteration_limit_are_reported_not_converged(right_model, clean):
    """A frame that stops at max_iterations has not met the tolerance: ``converged`` says so (and
    the pipeline's "ik_converged" diagnostic), while a frame that met it says converged."""
    participant, rec, names, targets = clean
    rng = np.random.default_rng(2)
    start = rec.coordinates[0] + np.radians(20) * rng.normal(size=rec.coordinates.shape[1])
    for limit in (2, 100):
        sol = solve_ik(right_model, targets[::20], names, participant.scales, participant.offsets,
                       IKConfig(max_iterations=limit, chunk_frames=1, continuity_weight=0.0), q_start=start)
        assert np.all(sol.iterations <= limit)
        assert np.all(sol.converged[sol.iterations < limit])  # (stopped by the tolerance)
        if limit == 2:
            assert not sol.converged[sol.iterations == limit].all()
        else:
            assert sol.converged.all() and sol.ok.all()


def test_joint_limits_hold_when_targets_ask_for_more(right_model, clean):
    participant, rec, names, targets = clean
    q = rec.coordinates[:1].copy()
    i = right_model.coordinate_index("dip2_flex")
    q[0, i] = np.radians(130)  # beyond the 90 deg limit: unreachable targets
    far = right_model.marker_kinematics(q, participant.scales, participant.offsets, markers=names,
                                        with_jacobians=False).positions
    for solver in ("least_squares", "snopt"):
        sol = solve_ik(right_model, far, names, participant.scales, participant.offsets,
                       IKConfig(solver=solver, dip_pip_weight=0.0), q_start=rec.coordinates[0])
        assert np.degrees(sol.q[0, i]) == pytest.approx(90.0, abs=1e-4)


def test_thorax_lock_holds_the_thorax(right_model, clean):
    participant, rec, names, targets = clean
    sol = solve_ik(right_model, targets[:40], names, participant.scales, participant.offsets,
                   IKConfig(lock_thorax_after_frames=5))
    thorax = right_model.coordinate_index(["thorax_tx", "thorax_ty", "thorax_tz", "thorax_rx",
                                           "thorax_ry", "thorax_rz"])
    locked = sol.q[5:, thorax]
    assert np.ptp(locked, axis=0).max() < 1e-12
    assert np.ptp(rec.coordinates[5:40, thorax], axis=0).max() > 1e-3  # the truth did move


def test_failed_frames_are_marked_not_filled(right_model, clean):
    participant, rec, names, targets = clean
    sparse = targets[:20].copy()
    sparse[10:, 4:] = np.nan  # only 4 markers left in frames 10..19
    sol = solve_ik(right_model, sparse, names, participant.scales, participant.offsets)
    assert sol.ok[:10].all() and not sol.ok[10:].any()
    assert np.isnan(sol.q[10:]).all()
    assert sol.failed_fraction == pytest.approx(0.5)


def test_recordings_solved_together_equal_one_by_one(right_model, clean):
    """Recordings of different lengths (so their chunks run out in different rounds), starting
    frames, held coordinates and thorax locks: the batched solve gives each the result of its own."""
    participant, rec, names, targets = clean
    rng = np.random.default_rng(1)
    first = targets[:75] + rng.normal(scale=0.002, size=targets[:75].shape)
    first[:6, 3:] = np.nan  # too few markers: the solve starts at frame 6 and goes back
    second = targets[80:120] + rng.normal(scale=0.002, size=targets[80:120].shape)
    held = np.zeros(right_model.n_coordinates, bool)
    held[right_model.coordinate_index("dip2_flex")] = True
    config = IKConfig(lock_thorax_after_frames=20, chunk_frames=16)
    together = solve_ik_together(right_model, [first, second], names, participant.scales, participant.offsets, config,
                                 q_starts=[rec.coordinates[6], None], held=[held, None])
    alone = [solve_ik(right_model, first, names, participant.scales, participant.offsets, config,
                      q_start=rec.coordinates[6], held=held),
             solve_ik(right_model, second, names, participant.scales, participant.offsets, config)]
    assert not together[0].ok[:6].any() and together[0].ok[6:].all() and together[1].ok.all()
    for a, b in zip(together, alone):
        np.testing.assert_array_equal(a.q, b.q)
        np.testing.assert_array_equal(a.iterations, b.iterations)
        np.testing.assert_array_equal(a.cost, b.cost)
    thorax = np.r_[right_model.base_translation_index, right_model.base_rotation_index]
    assert np.ptp(together[0].q[6 + 20:, thorax], axis=0).max() < 1e-12  # its thorax locked after 20 frames
    assert np.ptp(together[0].q[6:, held]) == 0.0


def test_starting_poses_found_together_equal_one_by_one(right_model, clean):
    participant, rec, names, targets = clean
    frames = [targets[0], targets[60].copy(), targets[119]]
    frames[1][:-2] = np.nan  # two markers: the neutral pose
    neutral = np.zeros(right_model.n_coordinates, bool)
    neutral[right_model.coordinate_index("pro_sup")] = True
    masks = [None, None, neutral]
    together = initial_poses(right_model, frames, names, participant.scales, participant.offsets, neutral=masks)
    for pose, frame, mask in zip(together, frames, masks):
        np.testing.assert_array_equal(pose, initial_pose(right_model, frame, names, participant.scales,
                                                         participant.offsets, neutral=mask))
    np.testing.assert_array_equal(together[1], right_model.neutral_coordinates())
