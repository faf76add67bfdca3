"""OpenSim side by side: the written outputs (scaled .osim, .mot, .trc) load together in OpenSim
and agree; OpenSim's InverseKinematicsTool, as a back end of the two-stage method, solves the same
problem as the least-squares IK (same optimum on noisy targets, the truth on clean ones), with the
thorax lock and held coordinates, into the common result type."""

import dataclasses

import numpy as np
import pytest

from drakehand.io.results_files import write_reconstruction_outputs
from drakehand.two_stage import TwoStageConfig, fit_two_stage
from drakehand.two_stage.inverse_kinematics import IKConfig, solve_ik


@pytest.fixture(scope="module")
def recording(clean_grasp):
    return clean_grasp


def read_mot(path):
    lines = path.read_text().splitlines()
    end = lines.index("endheader")
    return lines[end + 1].split("\t"), np.array([line.split("\t") for line in lines[end + 2:]], float)


def test_the_written_model_markers_and_motion_load_together_in_opensim(opensim, right_model, recording, tmp_path):
    """OpenSim poses the participant's scaled_model.osim with the .mot's angles, and its markers
    land on the .trc's (which Drake computed), frame after frame."""
    rig, participant, rec, names, _ = recording
    keypoints = rec.keypoints.select(frames=slice(0, 40))
    result = fit_two_stage(right_model, rig, {"trial": keypoints}, participant="P01")
    folder = write_reconstruction_outputs(right_model, result, tmp_path)
    model = opensim.Model(str(folder / "scaled_model.osim"))
    state = model.initSystem()
    columns, motion = read_mot(folder / "trial.mot")
    markers = opensim.TimeSeriesTableVec3(str(folder / "trial_markers.trc"))
    labels = list(markers.getColumnLabels())
    coordinates = model.getCoordinateSet()
    compared = 0
    for f in range(0, 40, 5):
        if not np.isfinite(motion[f, 1:]).all():
            continue
        for name, value in zip(columns[1:], motion[f, 1:]):
            c = coordinates.get(name)
            rotational = c.getMotionType() == opensim.Coordinate.Rotational
            c.setValue(state, float(np.radians(value) if rotational else value), False)
        model.realizePosition(state)
        row = markers.getRowAtIndex(f)
        for m in right_model.marker_names:
            p = model.getMarkerSet().get(m).getLocationInGround(state)
            trc = row[labels.index(m)]
            assert np.allclose([p.get(k) * 1e3 for k in range(3)], [trc.get(k) for k in range(3)], atol=1e-3)
        compared += 1
    assert compared >= 6


def test_opensim_ik_finds_the_truth_on_clean_targets(opensim, right_model, recording):
    _, participant, rec, names, targets = recording
    frames = slice(0, 120, 12)
    solution = solve_ik(right_model, targets[frames], names, participant.scales, participant.offsets,
                        IKConfig(solver="opensim", tolerance=1e-12), q_start=rec.coordinates[0])
    assert solution.ok.all() and solution.solver == "opensim"
    # OpenSim's accuracy (1e-6 here, its tightest useful) stops a fraction of a millimetre short
    assert np.median(solution.rms_error_mm) < 0.3
    error_deg = np.degrees(np.abs(solution.q - rec.coordinates[frames]))
    assert np.median(error_deg[:, right_model.base_rotation_index]) < 0.1
    assert np.median(error_deg[:, 6:]) < 0.5


def test_opensim_and_least_squares_ik_reach_the_same_optimum_on_noisy_targets(opensim, right_model, recording):
    _, participant, rec, names, targets = recording
    noisy = targets[::12] + np.random.default_rng(0).normal(scale=0.003, size=targets[::12].shape)
    noisy[2, 5] = np.nan  # a missing marker is dropped from the costs
    options = dict(tolerance=1e-12)
    ls = solve_ik(right_model, noisy, names, participant.scales, participant.offsets,
                  IKConfig(continuity_weight=0.0, **options), q_start=rec.coordinates[0])  # (the same problem)
    osim = solve_ik(right_model, noisy, names, participant.scales, participant.offsets,
                    IKConfig(solver="opensim", **options), q_start=rec.coordinates[0])
    assert osim.ok.all()
    assert np.median(osim.cost / ls.cost) < 1.02  # OpenSim stops at its accuracy, a little short
    assert np.abs(osim.rms_error_mm - ls.rms_error_mm).max() < 0.3


def test_opensim_ik_locks_the_thorax_and_holds_coordinates(opensim, right_model, recording):
    _, participant, rec, names, targets = recording
    held = np.zeros(right_model.n_coordinates, bool)
    held[right_model.coordinate_index("pro_sup")] = True
    start = rec.coordinates[0]
    solution = solve_ik(right_model, targets[:12], names, participant.scales, participant.offsets,
                        IKConfig(solver="opensim", lock_thorax_after_frames=4), q_start=start, held=held)
    thorax = np.r_[right_model.base_translation_index, right_model.base_rotation_index]
    assert np.ptp(solution.q[4:, thorax], axis=0).max() < 1e-9
    assert np.ptp(rec.coordinates[4:12, thorax], axis=0).max() > 1e-4  # the truth did move
    np.testing.assert_allclose(solution.q[:, held][:, 0], start[held][0], atol=1e-9)


def test_the_two_stage_method_with_opensim_ik_gives_the_common_result(opensim, right_model, recording):
    rig, participant, rec, names, _ = recording
    keypoints = rec.keypoints.select(frames=slice(0, 30))
    config = TwoStageConfig(ik=IKConfig(solver="opensim"), uncertainty=False)
    result = fit_two_stage(right_model, rig, {"trial": keypoints}, config, participant="P01")
    reference = fit_two_stage(right_model, rig, {"trial": keypoints},
                              dataclasses.replace(config, ik=IKConfig()), participant="P01")
    assert result.method == "two_stage" and "opensim" in result.report.solver
    fit, other = result.recording("trial"), reference.recording("trial")
    assert fit.frame_ok.mean() > 0.9
    both = fit.frame_ok & other.frame_ok
    difference = np.degrees(np.abs(fit.coordinates[both] - other.coordinates[both]))
    assert np.median(difference[:, right_model.base_rotation_index]) < 1.0


def test_without_the_extra_the_opensim_solver_says_how_to_install_it(right_model, recording, monkeypatch):
    import sys

    _, participant, rec, names, targets = recording
    monkeypatch.setitem(sys.modules, "opensim", None)  # as if not installed: import raises ImportError
    with pytest.raises(ValueError, match=r"^solver 'opensim': the opensim package is not installed "
                                         r"\(pip install 'drakehand\[opensim\]'\)$"):
        solve_ik(right_model, targets[:3], names, participant.scales, participant.offsets, IKConfig(solver="opensim"))
