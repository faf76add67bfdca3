"""Participant scaling on 3D markers the model itself generates: exact, robust to wrong
triangulations, keeps inconsistent markers out, and lets ratio priors decide what data leave open."""

import numpy as np
import pytest

from drakehand.io.keypoint_maps import load_keypoint_map
from drakehand.model import load_model
from drakehand.model.priors import PARTICIPANT_PRIORS, ParticipantPriors
from drakehand.two_stage.scaling import ScalingConfig, fit_scales

NO_RATIO_PRIORS = ParticipantPriors(ratio_sd={})


@pytest.fixture(scope="module")
def session(right_model):
    rng = np.random.default_rng(7)
    model = right_model
    scales = model.default_scales() * rng.uniform(0.9, 1.1, model.n_scale_groups)
    q = np.tile(model.neutral_coordinates(), (60, 1))
    moving = model.coordinates_in("arm", "wrist", *model.digit_groups)
    low, high = model.lower_limits[moving], model.upper_limits[moving]
    q[:, moving] = low + (high - low) * rng.uniform(0.2, 0.8, (60, len(moving)))
    points = model.marker_kinematics(q, scales, model.default_offsets(), with_jacobians=False).positions
    return scales, points


def test_exact_markers_give_the_scales(right_model, session):
    scales, points = session
    config = ScalingConfig(fit_offsets=False)
    result = fit_scales(right_model, [points], right_model.marker_names, config, priors=NO_RATIO_PRIORS)
    measured = [right_model.scale_group_names.index(g) for g in ("upper_arm", "forearm", "hand", "fingers")]
    np.testing.assert_allclose(result.scales[measured], scales[measured], rtol=2e-3)
    assert result.converged and result.rms_error_mm < 0.5


def test_wrong_triangulations_do_not_stretch_segments(right_model, session):
    scales, points = session
    rng = np.random.default_rng(1)
    noisy = points + rng.normal(scale=0.002, size=points.shape)
    wrong = rng.random(points.shape[:2]) < 0.08  # 8 % of the markers 3-8 cm off
    noisy[wrong] += rng.uniform(0.03, 0.08, (wrong.sum(), 1)) * rng.normal(size=(wrong.sum(), 3))
    config = ScalingConfig(fit_offsets=False)
    robust = fit_scales(right_model, [noisy], right_model.marker_names, config, priors=NO_RATIO_PRIORS)
    plain = fit_scales(right_model, [noisy], right_model.marker_names, ScalingConfig(
        fit_offsets=False, huber_m=10.0), priors=NO_RATIO_PRIORS)  # a threshold no error reaches: least squares
    measured = [right_model.scale_group_names.index(g) for g in ("upper_arm", "forearm", "hand", "fingers")]
    robust_error = np.abs(robust.scales / scales - 1)[measured]
    plain_error = np.abs(plain.scales / scales - 1)[measured]
    # measured: fingers 2.3 % off with the Huber loss, 15 % with least squares
    assert robust_error.max() < 0.03 and robust_error.max() < 0.2 * plain_error.max()


def test_markers_from_too_few_views_are_left_out(right_model, session):
    scales, points = session
    shifted = points.copy()
    fingers = [right_model.marker_names.index(n) for n in right_model.marker_names if n.endswith("_tip")]
    shifted[:, fingers, 2] -= 0.02  # fingertips 2 cm off, as two disagreeing views would put them
    views = np.full(points.shape[:2], 4)
    views[:, fingers] = 2
    config = ScalingConfig(fit_offsets=False)
    kept = fit_scales(right_model, [shifted], right_model.marker_names, config, views_per_recording=[views],
                      priors=NO_RATIO_PRIORS)
    used_all = fit_scales(right_model, [shifted], right_model.marker_names, config, priors=NO_RATIO_PRIORS)
    fingers_group = right_model.scale_group_names.index("fingers")
    assert abs(kept.scales[fingers_group] / scales[fingers_group] - 1) < 5e-3
    assert abs(used_all.scales[fingers_group] / scales[fingers_group] - 1) > 0.02


def test_a_ratio_prior_decides_only_what_the_markers_leave_open(right_model, session):
    scales, points = session
    palm_only = points.copy()
    phalanges = [right_model.marker_names.index(n) for n in right_model.marker_names
                 if n.endswith(("_pip", "_dip", "_tip")) or n == "thumb_ip"]
    palm_only[:, phalanges] = np.nan  # the phalanges are no longer measured
    hand, fingers = (right_model.scale_group_names.index(g) for g in ("hand", "fingers"))
    with_prior = fit_scales(right_model, [palm_only], right_model.marker_names, ScalingConfig(fit_offsets=False))
    # the hand is measured and stays; the unmeasured fingers follow it (the ratio prior)
    assert with_prior.scales[hand] == pytest.approx(scales[hand], rel=2e-3)
    assert with_prior.scales[fingers] == pytest.approx(with_prior.scales[hand], rel=1e-3)
    measured = fit_scales(right_model, [points], right_model.marker_names, ScalingConfig(fit_offsets=False))
    # measured, the fingers' scale is the markers' (a ratio 12 % from 1 moves it by 0.26 %)
    np.testing.assert_allclose(measured.scales[[hand, fingers]], scales[[hand, fingers]], rtol=5e-3)


def test_the_offset_prior_is_the_keypoint_placements_precision(both_model):
    """W^T W of the offset prior's rows is the inverse of the placement covariance with spreads
    1 / sqrt(lambda): the fingertips' across their axis (the distal gauge) nine times tighter."""
    from drakehand.model.keypoint_placement import chain_end_markers, offset_covariances
    from drakehand.two_stage.scaling import _offset_prior_rows

    config = ScalingConfig()
    W = _offset_prior_rows(both_model, config, PARTICIPANT_PRIORS)
    covariances = offset_covariances(both_model.table, 1 / np.sqrt(config.offset_prior_weight_m2_per_m2),
                                     1 / np.sqrt(config.tip_across_prior_weight_m2_per_m2))
    M = both_model.n_markers
    for m in range(M):
        block = W[3 * m:3 * m + 3, 3 * m:3 * m + 3]
        np.testing.assert_allclose(block.T @ block, np.linalg.inv(covariances[m]), rtol=1e-12)
    tips = chain_end_markers(both_model.table)
    assert tips
    for m, (along, across) in tips.items():
        block = W[3 * m:3 * m + 3, 3 * m:3 * m + 3]
        assert np.linalg.norm(block @ across) == pytest.approx(np.sqrt(config.tip_across_prior_weight_m2_per_m2))
        assert np.linalg.norm(block @ along) == pytest.approx(np.sqrt(config.offset_prior_weight_m2_per_m2))
    assert config.tip_across_prior_weight_m2_per_m2 == pytest.approx(9 * config.offset_prior_weight_m2_per_m2)
    # a spread a keypoint map declares (here the shoulders' 10/15/10 mm) weakens those rows by the
    # priors' 3 mm over it, per axis
    placed = load_model("both", placement=load_keypoint_map("openpose_body25b").placement)
    W = _offset_prior_rows(placed, config, PARTICIPANT_PRIORS)
    for m in placed.marker_index(["shoulder_r", "shoulder_l"]):
        block = W[3 * m:3 * m + 3, 3 * m:3 * m + 3]
        spread = np.diag(placed.table.markers[m].spread)
        np.testing.assert_allclose(block.T @ block, config.offset_prior_weight_m2_per_m2 * np.diag(
            (PARTICIPANT_PRIORS.offset_sd_m / spread) ** 2), rtol=1e-12)


def test_many_recordings_get_frames_each(right_model, session):
    """The scaling uses the larger of n_frames and frames_per_recording per recording: 12
    recordings of 10 frames give 72 frames (40 would leave some recordings 3 frames), one
    recording of 60 frames gives 40; the exact markers' scales come back either way."""
    scales, points = session
    config = ScalingConfig(fit_offsets=False)
    many = fit_scales(right_model, [points[5 * k:5 * k + 10] for k in range(12)], right_model.marker_names, config,
                      priors=NO_RATIO_PRIORS)
    one = fit_scales(right_model, [points], right_model.marker_names, config, priors=NO_RATIO_PRIORS)
    assert (many.n_frames, one.n_frames) == (72, 40)
    np.testing.assert_allclose(many.scales, scales, atol=1e-4)
    with pytest.raises(ValueError, match="frames_per_recording"):
        ScalingConfig(frames_per_recording=-1)
