"""The end-to-end standard deviations are calibrated: on synthetic recordings with Gaussian pixel
noise only, the 95 % intervals contain the true joint angles about 95 % of the time, across
participants, rigs and noise draws."""

import numpy as np
from threadpoolctl import threadpool_limits

from drakehand import synthetic as syn
from drakehand.base.keypoint_maps import KeypointPlacement
from drakehand.end_to_end.lm_solver import solve_lm
from drakehand.end_to_end.problem import EndToEndConfig, EndToEndProblem
from drakehand.end_to_end.uncertainty import laplace_covariance
from drakehand.model import load_model

NOISE_ONLY = syn.KeypointNoise(pixel_sigma=2.0, confidence_sd=0.0, occluded_displacement_probability=0.0,
                               finger_swap_probability=0.0, hand_swap_probability=0.0, dropout_probability=0.0)


def _end_to_end_coverage(model, fit_model=None, offset_sd: float = 0.003):
    """Per joint group, the 95 % intervals' hits (list of bools), and the scales': 16 participants
    whose keypoints sit ``offset_sd`` per component from ``model``'s markers, fitted by the
    structured LM from the truth with ``fit_model`` (default ``model``)."""
    groups = {g: model.coordinates_in(g) for g in model.coordinate_groups}
    inside = {g: [] for g in groups}
    scales_inside = []
    for seed in range(100, 116):  # 16 participants: an angle's errors are correlated within a recording
        rig = syn.make_rig(seed=seed)
        participant = syn.make_participant(model, "P01", seed=seed, offset_sd=offset_sd)
        rec = syn.simulate_recording(model, rig, participant, "asl_l", duration=2.0, repetitions=1,
                                     noise=NOISE_ONLY, seed=seed)
        problem = EndToEndProblem(fit_model or model, rig, {rec.name: rec.keypoints}, EndToEndConfig())
        with threadpool_limits(limits=1):
            outcome = solve_lm(problem, [rec.coordinates], participant.scales, participant.offsets)
            uncertainty = laplace_covariance(problem, outcome)
        sd = uncertainty.coordinate_sd[0]
        z = np.abs(outcome.q[0] - rec.coordinates) / sd
        for g, columns in groups.items():
            known = np.isfinite(z[:, columns]) & (sd[:, columns] > 0)
            inside[g] += (z[:, columns][known] <= 1.96).tolist()
        scales_inside += (np.abs(outcome.scales - participant.scales) <= 1.96 * uncertainty.scale_sd).tolist()
    return inside, scales_inside


def test_the_95_percent_intervals_cover_the_true_angles(right_model):
    inside, scales_inside = _end_to_end_coverage(right_model)
    pooled = np.concatenate(list(inside.values()))
    assert len(pooled) > 16 * 60 * 25
    assert 0.90 <= pooled.mean() <= 0.98, ({g: np.mean(v) for g, v in inside.items()}, pooled.mean())
    for g, values in inside.items():  # per group, fewer independent draws (the distal gauge: one per recording)
        assert 0.85 <= np.mean(values) <= 1.0, (g, np.mean(values))
    # the scales, with the objective's pull towards the prior mean in their error
    assert 0.90 <= np.mean(scales_inside) <= 0.99, np.mean(scales_inside)


def test_a_looser_detector_declared_in_its_map_keeps_the_intervals_calibrated(right_model):
    """Keypoints 8 mm per component from the markers (1 mm across a fingertip's axis): fitted with
    the priors' 3 mm the intervals are overconfident (0.79 measured); with the spread declared as a
    map's ``[placement] spread_m = 0.008`` does, they cover the truth about 95 % of the time (0.946)."""
    declared = load_model("right", placement=KeypointPlacement({}, spread_m=0.008, observed=right_model.marker_names))
    tight, _ = _end_to_end_coverage(right_model, offset_sd=0.008)
    inside, scales_inside = _end_to_end_coverage(right_model, declared, offset_sd=0.008)
    assert np.concatenate(list(tight.values())).mean() < 0.88
    pooled = np.concatenate(list(inside.values()))
    assert 0.93 <= pooled.mean() <= 0.98, ({g: np.mean(v) for g, v in inside.items()}, pooled.mean())
    for g, values in inside.items():
        assert 0.85 <= np.mean(values) <= 1.0, (g, np.mean(values))
    assert 0.90 <= np.mean(scales_inside) <= 1.0, np.mean(scales_inside)


def test_the_two_stage_intervals_cover_the_true_angles(right_model):
    """Triangulation covariance from the cameras' geometry and the views' spread, through the IK's
    sandwich: with the true scales and offsets and no filtering (the parts the propagation leaves
    out), the 95 % intervals cover the true angles about 95 % of the time."""
    from drakehand.model.priors import ParticipantPriors
    from drakehand.two_stage import fit_two_stage
    from drakehand.two_stage.filtering import FilterConfig
    from drakehand.two_stage.pipeline import TwoStageConfig

    model = right_model
    config = TwoStageConfig(priors=ParticipantPriors(offset_sd_m=0.0),
                            filter=FilterConfig(median_window=1, lowpass_hz=None))
    groups = {g: model.coordinates_in(g) for g in model.coordinate_groups}
    inside = {g: [] for g in groups}
    for seed in range(100, 103):
        rig = syn.make_rig(seed=seed)
        participant = syn.make_participant(model, "P01", seed=seed)
        rec = syn.simulate_recording(model, rig, participant, "asl_l", duration=2.0, repetitions=1,
                                     noise=NOISE_ONLY, seed=seed)
        fit = fit_two_stage(model, rig, {rec.name: rec.keypoints}, config, scales=participant.scales,
                            offsets=participant.offsets).recordings[0]
        sd = fit.coordinate_sd
        z = np.abs(fit.coordinates - rec.coordinates) / sd
        for g, columns in groups.items():
            known = np.isfinite(z[:, columns]) & (sd[:, columns] > 0)
            inside[g] += (z[:, columns][known] <= 1.96).tolist()
    pooled = np.concatenate([inside[g] for g in groups])
    assert len(pooled) > 3 * 60 * 25
    assert 0.92 <= pooled.mean() <= 0.98, {g: np.mean(v) for g, v in inside.items()}
    for g, values in inside.items():
        assert 0.88 <= np.mean(values) <= 0.99, (g, np.mean(values))
