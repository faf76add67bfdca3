"""Metric tables against hand-computed answers: PCK's strict confidence and inclusive pixel
thresholds, failed frames as misses, angle units from the model, errors, limits, jerk."""

import numpy as np
import pandas as pd
import pytest

from drakehand import synthetic as syn
from drakehand.keypoints import Keypoints2D
from drakehand.model.reprojection import project_markers
from drakehand.result import Reconstruction, RecordingFit, SolverReport
from drakehand.study import metrics

MARKERS = ("wrist", "index_tip", "elbow_lateral")


def reconstruction(model, fits, method="end_to_end", scales=None):
    return Reconstruction(method=method, participant="P01", side=model.side,
                          scale_group_names=model.scale_group_names,
                          scales=model.default_scales() if scales is None else scales,
                          marker_names=model.marker_names, offsets=model.default_offsets(),
                          recordings=tuple(fits),
                          report=SolverReport(method, "CONVERGENCE", 1, 0.0, 0.0, True))


def fit(model, name, q, frame_ok=None, status="converged", message=""):
    q = np.array(q, float)
    ok = np.isfinite(q).all(axis=1) if frame_ok is None else np.asarray(frame_ok)
    return RecordingFit(name, np.arange(len(q)) / 30.0, q, model.coordinate_names, ok,
                        status=status, message=message)


@pytest.fixture(scope="module")
def scene(right_model):
    """Three frames of a task seen by two cameras; the keypoints are the exact projections moved
    along u by 0 px (wrist), 10 px (index tip) and 12 px (lateral elbow)."""
    model = right_model
    rig = syn.make_rig(2, seed=3)
    q, _ = syn.task_coordinates(model, "asl_b", np.arange(3) / 30.0)
    uv = project_markers(model, rig, q, model.default_scales(), model.default_offsets(), MARKERS)
    assert np.isfinite(uv).all()
    moved = uv.copy()
    moved[..., 1, 0] += 10.0
    moved[..., 2, 0] += 12.0
    # (u + 10) - u is exact when both lie in one binade: then the index tip is exactly at 10 px.
    u = uv[..., 1, 0]
    assert (np.floor(np.log2(u)) == np.floor(np.log2(u + 10.0))).all()
    confidence = np.full(uv.shape[:3], 0.9)
    confidence[1, :, 0] = 0.5  # camera 2's wrist: at the threshold, so not counted (strict >)
    keypoints = Keypoints2D(np.concatenate([moved, confidence[..., None]], -1), rig.names, MARKERS, 30.0)
    failed = q.copy()
    failed[2] = np.nan  # the method failed on the last frame
    result = reconstruction(model, [fit(model, "rec", failed)])
    return model, rig, keypoints, result


def test_pck_counts_strictly_confident_keypoints_and_failed_frames_as_misses(scene):
    model, rig, keypoints, result = scene
    table = metrics.pck_table(model, rig, result, {"rec": keypoints}).set_index(["camera", "keypoint"])
    expected = {  # (n_total, n_correct): 3 frames, the last failed (a miss); 10 px is correct, 12 px not
        ("cam_1", "wrist"): (3, 2), ("cam_1", "index_tip"): (3, 2), ("cam_1", "elbow_lateral"): (3, 0),
        ("cam_2", "wrist"): (0, 0), ("cam_2", "index_tip"): (3, 2), ("cam_2", "elbow_lateral"): (3, 0),
    }
    for key, (total, correct) in expected.items():
        assert (table.loc[key, "n_total"], table.loc[key, "n_correct"]) == (total, correct), key
    assert np.isnan(table.loc[("cam_2", "wrist"), "pck"])
    assert table.loc[("cam_1", "index_tip"), "pck"] == pytest.approx(200 / 3)
    pooled = metrics.pck_per_recording(table.reset_index())
    assert pooled["n_total"].item() == 15 and pooled["n_correct"].item() == 6
    assert pooled["pck"].item() == pytest.approx(40.0)
    strict = metrics.pck_table(model, rig, result, {"rec": keypoints}, threshold_px=9.999)
    assert strict["n_correct"].sum() == 2  # the four 10 px hits are misses now


def test_reprojection_table_over_reconstructed_frames(scene):
    model, rig, keypoints, result = scene
    row = metrics.reprojection_table(model, rig, result, {"rec": keypoints}).iloc[0]
    # frames 0-1: camera 1 sees 0, 10, 12 px; camera 2 (wrist at 0.5 >= 0.25 counts) 0, 10, 12 px
    errors = np.array([0, 10, 12] * 4, float)
    assert row["n"] == 12
    assert row["mean_px"] == pytest.approx(errors.mean(), abs=1e-6)
    assert row["median_px"] == pytest.approx(10.0, abs=1e-6)
    assert row["p90_px"] == pytest.approx(np.percentile(errors, 90), abs=1e-6)


def test_angle_differences_use_the_models_units_and_shared_frames(right_model):
    model = right_model
    q = np.tile(model.neutral_coordinates(), (4, 1))
    delta = np.where(model.is_translation, 0.002, 0.01)  # 2 mm, 0.01 rad
    other = q + delta
    other[1] = np.nan  # failed in b: frame 1 is left out
    a = reconstruction(model, [fit(model, "rec", q), fit(model, "only_in_a", q)])
    b = reconstruction(model, [fit(model, "rec", other)], method="two_stage")
    table = metrics.angle_differences(model, a, b)
    assert set(table["recording"]) == {"rec"} and (table["n"] == 3).all()
    by_joint = table.set_index("joint")
    assert by_joint.loc["thorax_tx", "unit"] == "m" and by_joint.loc["pro_sup", "unit"] == "deg"
    assert by_joint.loc["thorax_tx", "abs_diff"] == pytest.approx(0.002)
    assert by_joint.loc["pro_sup", "abs_diff"] == pytest.approx(np.degrees(0.01))
    assert by_joint.loc["dip3_flex", "group"] == "middle"


def test_errors_against_truth_mae_and_rmse(right_model):
    model = right_model
    truth = np.tile(model.neutral_coordinates(), (3, 1))
    q = truth.copy()
    i = model.coordinate_index("elbow_flexion")
    q[:, i] += np.radians([1.0, -1.0, 3.0])
    q[:, model.coordinate_index("thorax_ty")] += [0.001, 0.002, 0.003]
    table = metrics.errors_against_truth(model, reconstruction(model, [fit(model, "rec", q)]),
                                         {"rec": truth}).set_index("joint")
    assert table.loc["elbow_flexion", "mae"] == pytest.approx(5 / 3)
    assert table.loc["elbow_flexion", "rmse"] == pytest.approx(np.sqrt(11 / 3))
    assert table.loc["thorax_ty", "mae"] == pytest.approx(0.002)  # metres, not degrees
    assert table.loc["pro_sup", "mae"] == 0.0


def test_the_coverage_of_the_intervals_is_counted_per_frame_and_group(right_model):
    """Errors of 1, -1, 3 deg against standard deviations of 0.6, 0.4, 2 deg: the 95 % intervals
    (+-1.96 sd: 1.18, 0.78, 3.92 deg) hold the truth in frames 0 and 2; the group pools frames."""
    model = right_model
    truth = np.tile(model.neutral_coordinates(), (3, 1))
    q = truth.copy()
    i, j = model.coordinate_index("elbow_flexion"), model.coordinate_index("pro_sup")
    q[:, i] += np.radians([1.0, -1.0, 3.0])
    sd = np.zeros_like(q)
    sd[:, i] = np.radians([0.6, 0.4, 2.0])
    sd[:, j] = np.radians([1.0, 1.0, np.nan])  # no error: covered where known
    f = RecordingFit("rec", np.arange(3) / 30.0, q, model.coordinate_names, np.ones(3, bool), status="converged",
                     coordinate_sd=sd)
    table = metrics.errors_against_truth(model, reconstruction(model, [f]), {"rec": truth})
    by_joint = table.set_index("joint")
    assert by_joint.loc["elbow_flexion", "coverage_95"] == pytest.approx(2 / 3)
    assert by_joint.loc["elbow_flexion", "median_sd"] == pytest.approx(0.6)
    assert by_joint.loc["pro_sup", "coverage_95"] == 1.0 and by_joint.loc["pro_sup", "n_with_sd"] == 2
    assert np.isnan(by_joint.loc["mcp2_flex", "coverage_95"])  # sd 0: held, no interval
    groups = metrics.coverage_by_group(table).set_index("group")
    arm = model.coordinate_group_of[i]
    assert model.coordinate_group_of[j] == arm
    assert groups.loc[arm, "coverage_95"] == pytest.approx(4 / 5) and groups.loc[arm, "n"] == 5
    no_sd = metrics.errors_against_truth(model, reconstruction(model, [fit(model, "rec", q)]), {"rec": truth})
    assert no_sd["coverage_95"].isna().all() and metrics.coverage_by_group(no_sd).empty


def test_limit_proximity_leaves_out_the_floating_base(right_model):
    model = right_model
    q = np.tile(model.neutral_coordinates(), (4, 1))
    i = model.coordinate_index("pip2_flex")
    q[0, i] = model.lower_limits[i] + np.radians(1.0)  # within 2 deg of the limit
    q[1, i] = model.lower_limits[i] + np.radians(3.0)  # not
    table = metrics.limit_proximity_table(model, reconstruction(model, [fit(model, "rec", q)]))
    by_joint = table.set_index("joint")["near_limit_fraction"]
    assert by_joint["pip2_flex"] == pytest.approx(0.25)
    assert not set(model.coordinate_groups[model.base_group]) & set(by_joint.index)
    assert by_joint["shoulder_elv"] == 1.0  # neutral is its lower limit (0 deg)


def test_smoothness_is_the_rms_jerk_in_degrees(right_model):
    model = right_model
    t = np.arange(10) / 30.0
    q = np.tile(model.neutral_coordinates(), (10, 1))
    i = model.coordinate_index("pro_sup")
    q[:, i] = 0.5 * t**3  # jerk 3 rad/s^3 everywhere
    table = metrics.smoothness_table(model, reconstruction(model, [fit(model, "rec", q)]))
    by_joint = table.set_index("joint")["rms_jerk"]
    assert by_joint["pro_sup"] == pytest.approx(np.degrees(3.0), rel=1e-6)
    assert by_joint["elbow_flexion"] == pytest.approx(0.0, abs=1e-6)
    assert "thorax_tx" not in by_joint.index  # translations have no jerk in degrees


def test_convergence_scales_and_extension(right_model):
    model = right_model
    q = np.tile(model.neutral_coordinates(), (4, 1))
    dip = model.coordinate_index("dip3_flex")
    q[:, dip] = np.radians([30.0, 10.0, 20.0, 50.0])
    result = reconstruction(model, [fit(model, "b1", q), fit(model, "x", q, status="not_converged",
                                                               message="iteration limit")],
                            scales=np.r_[1.1, np.ones(model.n_scale_groups - 1)])
    convergence = metrics.convergence_table([result]).set_index("recording")
    assert bool(convergence.loc["b1", "converged"]) and not bool(convergence.loc["x", "converged"])
    assert convergence.loc["x", "message"] == "iteration limit"
    assert (convergence.loc["x", "status"], convergence.loc["x", "severity"]) == ("not_converged", "failure")
    scales = metrics.scale_errors(result, np.ones(model.n_scale_groups)).set_index("group")
    assert scales.loc[model.scale_group_names[0], "error_percent"] == pytest.approx(10.0)
    hold = {"b1": np.array([False, True, True, False])}
    extension = metrics.extension_table(result, hold, {"b1": "asl_b", "x": "asl_b"})
    row = extension.set_index("joint").loc["dip3_flex"]
    assert row["level"] == "distal IP" and row["flexion"] == pytest.approx(15.0)
    assert set(extension["recording"]) == {"b1"}  # no hold frames known for "x"


def test_tables_refuse_a_result_of_another_model(right_model):
    model = right_model
    q = np.zeros((2, 3))
    alien = Reconstruction("end_to_end", "P01", "right", model.scale_group_names, model.default_scales(),
                           model.marker_names, model.default_offsets(),
                           (RecordingFit("rec", np.arange(2) / 30, q, ("a", "b", "c"), np.ones(2, bool)),),
                           SolverReport("lm", "CONVERGENCE", 1, 0.0, 0.0, True))
    with pytest.raises(ValueError, match="its coordinates are not the model's"):
        metrics.smoothness_table(model, alien)
    assert isinstance(metrics.convergence_table([]), pd.DataFrame)
