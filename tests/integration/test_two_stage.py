"""The two-stage method on synthetic recordings: accuracy, scaling and convergence reporting."""

import numpy as np
import pytest

from drakehand import synthetic as syn
from drakehand.keypoints import Keypoints2D
from drakehand.two_stage import TwoStageConfig, fit_two_stage


@pytest.fixture(scope="module")
def clean_study(right_model):
    return syn.make_study(right_model, n_participants=1, tasks=("asl_b", "grasp_disk"), duration=5.0,
                          noise=syn.KeypointNoise.none(), seed=7)


def test_clean_keypoints_recover_coordinates_within_two_degrees(right_model, clean_study):
    participant = clean_study.participants[0]
    recordings = {r.name: r.keypoints for r in clean_study.recordings}
    result, stages = fit_two_stage(right_model, clean_study.rig, recordings, participant="P01",
                                   scales=participant.scales, offsets=participant.offsets,
                                   config=TwoStageConfig(filter=_no_filter(), ik=_markers_alone()), return_stages=True)
    assert result.method == "two_stage" and result.converged
    for fit, rec in zip(result.recordings, clean_study.recordings):
        truth = rec.markers_W[:, right_model.marker_index(rec.keypoints.keypoint_names)]
        tri_error_mm = 1e3 * np.linalg.norm(stages.triangulations[fit.name].points - truth, axis=-1)
        assert np.nanmax(tri_error_mm) < 1e-6  # exact keypoints: exact points (measured 3e-13 mm)
        assert fit.frame_ok.all()
        error_deg = np.degrees(np.abs(fit.coordinates - rec.coordinates))[:, ~right_model.is_translation]
        assert error_deg.max() < 1e-3  # and exact angles (measured 1.3e-5 deg)
        assert np.nanmax(fit.diagnostics["reprojection_error_px"]) < 1e-5  # (measured 3e-7 px)


def _markers_alone():
    from drakehand.two_stage.inverse_kinematics import IKConfig
    return IKConfig(continuity_weight=0.0)  # (no pull towards the frames around: exact)


def _no_filter():
    from drakehand.two_stage.filtering import FilterConfig
    return FilterConfig(median_window=1)


def test_scaling_recovers_scales_without_offsets(right_model):
    from dataclasses import replace
    rig = syn.make_rig(seed=0)
    participant = syn.make_participant(right_model, "P01", seed=11)
    participant = replace(participant, offsets=np.zeros_like(participant.offsets))
    recordings = {t: syn.simulate_recording(right_model, rig, participant, t, duration=4.0,
                                            noise=syn.KeypointNoise.none(), seed=i).keypoints
                  for i, t in enumerate(("asl_l", "drinking"))}
    from drakehand.two_stage.scaling import ScalingConfig
    config = TwoStageConfig(filter=_no_filter(), scaling=ScalingConfig(fit_offsets=False))
    result = fit_two_stage(right_model, rig, recordings, config=config)
    np.testing.assert_allclose(result.scales, participant.scales, atol=1e-3)


def test_fitting_offsets_reduces_marker_error_when_markers_are_offset(right_model):
    rig = syn.make_rig(seed=0)
    participant = syn.make_participant(right_model, "P01", seed=12, offset_sd=0.004)
    recordings = {t: syn.simulate_recording(right_model, rig, participant, t, duration=4.0,
                                            noise=syn.KeypointNoise.none(), seed=i).keypoints
                  for i, t in enumerate(("asl_b", "grasp_ball"))}
    from drakehand.two_stage.scaling import ScalingConfig
    errors = {}
    for fit_offsets in (False, True):
        config = TwoStageConfig(filter=_no_filter(), scaling=ScalingConfig(fit_offsets=fit_offsets))
        result = fit_two_stage(right_model, rig, recordings, config=config)
        errors[fit_offsets] = np.mean([np.nanmedian(f.diagnostics["marker_error_mm"]) for f in result.recordings])
    assert errors[True] < 0.5 * errors[False]


def test_a_recording_with_most_keypoints_missing_is_not_converged(right_model, clean_study):
    rec = clean_study.recordings[0]
    data = rec.keypoints.data.copy()
    data[:, 30:, 5:] = np.nan  # after frame 30 only 5 keypoints remain
    broken = Keypoints2D(data, rec.keypoints.camera_names, rec.keypoints.keypoint_names, 30)
    participant = clean_study.participants[0]
    result = fit_two_stage(right_model, clean_study.rig,
                           {"broken": broken, "fine": clean_study.recordings[1].keypoints},
                           scales=participant.scales, offsets=participant.offsets)
    broken_fit, fine_fit = result.recordings
    assert broken_fit.status == "too_many_frames_flagged" and "120 not solved" in broken_fit.message
    assert np.isnan(broken_fit.coordinates[30:]).all()
    assert fine_fit.converged
    assert not result.converged and "1 of 2 recordings not converged" in result.report.status


def test_recordings_prepared_elsewhere_give_the_same_reconstruction(right_model, clean_study):
    """The first stage of one recording done apart (as a cluster does it, beside the others) and
    handed in: the reconstruction is bit for bit the one fitted in one go."""
    from drakehand.two_stage.pipeline import prepare_recording

    rig, recordings = clean_study.rig, {r.name: r.keypoints for r in clean_study.recordings}
    first = next(iter(recordings))
    whole = fit_two_stage(right_model, rig, recordings)
    apart = fit_two_stage(right_model, rig, recordings,
                          prepared={first: prepare_recording(right_model, rig, recordings[first])})
    np.testing.assert_array_equal(whole.scales, apart.scales)
    for a, b in zip(whole.recordings, apart.recordings, strict=True):
        np.testing.assert_array_equal(a.coordinates, b.coordinates)
        np.testing.assert_array_equal(a.coordinate_sd, b.coordinate_sd)


def test_its_steps_run_apart_give_the_same_reconstruction(right_model, clean_study):
    """Each recording prepared, the participant scaled and each recording solved on its own (as on a
    cluster), then gathered: bit for bit the fit of one call."""
    from drakehand.two_stage.pipeline import prepare_recording, scale_participant, solve_recording

    recordings = {r.name: r.keypoints for r in clean_study.recordings}
    whole = fit_two_stage(right_model, clean_study.rig, recordings, participant="P01")
    prepared = {n: prepare_recording(right_model, clean_study.rig, k) for n, k in recordings.items()}
    scaling = scale_participant(right_model, prepared)
    solved = {n: solve_recording(right_model, clean_study.rig, n, prepared[n], scaling) for n in recordings}
    gathered = fit_two_stage(right_model, clean_study.rig, recordings, participant="P01", prepared=prepared,
                             scaling=scaling, solved=solved)
    np.testing.assert_array_equal(gathered.scales, whole.scales)
    np.testing.assert_array_equal(gathered.offsets, whole.offsets)
    for a, b in zip(gathered.recordings, whole.recordings, strict=True):
        np.testing.assert_array_equal(a.coordinates, b.coordinates)
        np.testing.assert_array_equal(a.coordinate_sd, b.coordinate_sd)
        assert (a.status, a.warnings) == (b.status, b.warnings)
    assert gathered.report.seconds >= sum(s.seconds for s in solved.values()) + scaling.seconds


def test_worker_processes_give_the_same_reconstruction(right_model, clean_study):
    """workers = 2: the recordings' own steps shared by two processes; bit for bit the fit of one."""
    rig, recordings = clean_study.rig, {r.name: r.keypoints for r in clean_study.recordings}
    assert len(recordings) >= 2
    one = fit_two_stage(right_model, rig, recordings, participant="P01")
    two = fit_two_stage(right_model, rig, recordings, TwoStageConfig(workers=2), participant="P01")
    np.testing.assert_array_equal(two.scales, one.scales)
    np.testing.assert_array_equal(two.offsets, one.offsets)
    for a, b in zip(two.recordings, one.recordings, strict=True):
        assert a.name == b.name
        np.testing.assert_array_equal(a.coordinates, b.coordinates)
        np.testing.assert_array_equal(a.coordinate_sd, b.coordinate_sd)
        assert (a.status, a.warnings) == (b.status, b.warnings)
    with pytest.raises(ValueError, match="workers: expected an integer >= 1, got 0"):
        TwoStageConfig(workers=0)


def test_recordings_prepared_together_need_the_same_keypoints(right_model, clean_study):
    """Their IK starts are found in one batch of one marker set: other keypoints are refused."""
    from drakehand.two_stage.pipeline import prepare_recordings

    first, second = (r.keypoints for r in clean_study.recordings[:2])
    fewer = second.select(keypoints=list(second.keypoint_names[:-1]))
    with pytest.raises(ValueError, match="every recording must have the same keypoints"):
        prepare_recordings(right_model, clean_study.rig, {"a": first, "b": fewer})
