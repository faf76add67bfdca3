"""The phases of ``fit_end_to_end``: one triangulation (the two-stage start's) serves the start, the
swap undo and the chirality check, and what it serves is what a triangulation made there would be."""

import numpy as np

from drakehand import synthetic as syn
from drakehand.end_to_end import fit as fit_module
from drakehand.end_to_end import fit_end_to_end
from drakehand.end_to_end.problem import EndToEndConfig
from drakehand.model.chirality import chirality_markers
from drakehand.two_stage import TwoStageConfig
from drakehand.two_stage import pipeline as two_stage_pipeline


def recording(model, seed=3, duration=2.0):
    rig = syn.make_rig(seed=seed)
    participant = syn.make_participant(model, "P01", seed=seed + 1)
    rec = syn.simulate_recording(model, rig, participant, "grasp_ball", duration=duration, seed=seed + 2)
    return rig, rec


def counted(module, monkeypatch) -> list:
    """Count the calls of ``module.triangulate``."""
    calls, real = [], module.triangulate

    def triangulate(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(module, "triangulate", triangulate)
    return calls


def test_one_triangulation_serves_the_start_and_the_chirality_check(right_model, monkeypatch):
    rig, rec = recording(right_model)
    in_start, in_fit = counted(two_stage_pipeline, monkeypatch), counted(fit_module, monkeypatch)
    result = fit_end_to_end(right_model, rig, {rec.name: rec.keypoints}, EndToEndConfig(uncertainty=False))
    assert result.recordings[0].n_frames == rec.keypoints.n_frames
    assert len(in_start) == 1 and len(in_fit) == 0


def test_the_chirality_points_are_the_ones_a_triangulation_there_makes(both_model):
    rig, rec = recording(both_model, seed=5)
    name, keypoints = rec.name, rec.keypoints.screened(rig)[0]
    config = TwoStageConfig(uncertainty=False)
    start = fit_module._start(both_model, rig, {name: keypoints}, EndToEndConfig(), None, config, "P01",
                              fit_module.HealthConfig())
    names = [n for n in keypoints.keypoint_names if n in {m for side in both_model.sides
                                                           for m in chirality_markers(both_model, side)}]
    assert names
    nothing = fit_module._Start(start.initial, {}, {})
    fresh = fit_module._chirality_points(rig, name, start.keypoints[name], names, nothing, config)
    reused = fit_module._chirality_points(rig, name, start.keypoints[name], names, start, config)
    assert np.isfinite(fresh).any()
    np.testing.assert_array_equal(reused, fresh)
    # keypoints the start did not read (a camera's observations moved in some frames) are triangulated anew
    data = start.keypoints[name].data.copy()
    column = start.keypoints[name].keypoint_names.index(names[0])
    data[0, :20, column, :2] += 15.0
    moved = type(keypoints)(data, keypoints.camera_names, keypoints.keypoint_names, keypoints.fps)
    own = fit_module._chirality_points(rig, name, moved, names, start, config)
    np.testing.assert_array_equal(own, fit_module._chirality_points(rig, name, moved, names, nothing, config))
    assert not np.allclose(own[:20, 0], reused[:20, 0], equal_nan=True)


def test_standard_deviations_with_every_shared_parameter_held(right_model):
    """Scales and offsets held (given): the coordinates' standard deviations are still estimated, and no
    shared parameter is named as explaining them."""
    rig, rec = recording(right_model, seed=7, duration=1.0)
    result = fit_end_to_end(right_model, rig, {rec.name: rec.keypoints},
                            EndToEndConfig(fit_scales=False, fit_offsets=False))
    fit = result.recordings[0]
    assert "standard deviations (Laplace approximation)" in result.report.message
    assert "barely tell apart" not in result.report.message
    assert fit.coordinate_sd is not None and np.isfinite(fit.coordinate_sd).any()


def test_the_start_computes_no_standard_deviations_even_when_its_config_asks(right_model, monkeypatch):
    """``drakehand fit`` hands the methods file's two-stage options (standard deviations on) to the
    start, which reads only its angles, scales and offsets: 8 % of a 10,000-frame fit went there."""
    rig, rec = recording(right_model)

    def refused(*args, **kwargs):
        raise AssertionError("the start computed the two-stage standard deviations")

    monkeypatch.setattr(two_stage_pipeline, "ik_coordinate_covariance", refused)
    monkeypatch.setattr(two_stage_pipeline, "triangulation_covariance", refused)
    result = fit_end_to_end(right_model, rig, {rec.name: rec.keypoints}, EndToEndConfig(uncertainty=False),
                            two_stage_config=TwoStageConfig())
    assert TwoStageConfig().uncertainty and result.recordings[0].n_frames == rec.keypoints.n_frames
