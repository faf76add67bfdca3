"""Reconstruction files: the JSON round trip keeps every field (NaN too), .trc holds the model's
markers in mm, .mot the coordinates in degrees (translations in m), damaged files are refused."""

import dataclasses
import json

import numpy as np
import pytest

from drakehand.io.results_files import (
    SCHEMA,
    angles_table,
    read_reconstruction_json,
    write_mot,
    write_reconstruction_json,
    write_trc,
)
from drakehand.result import Reconstruction, RecordingFit, SolverReport


@pytest.fixture
def result(right_model):
    model = right_model
    rng = np.random.default_rng(0)
    q = np.tile(model.neutral_coordinates(), (5, 1)) + 0.01 * rng.normal(size=(5, model.n_coordinates))
    q[2] = np.nan  # a failed frame
    fit = RecordingFit("rec", np.arange(5) / 30.0, q, model.coordinate_names, np.isfinite(q).all(axis=1),
                       diagnostics={"reprojection_error_px": np.array([1.0, 2.0, np.nan, 3.0, 4.0]),
                                    "frame_flags": np.array([0.0, 0, 1, 0, 0])},
                       status="frames_flagged", message="frames_flagged: 1 of 5 frames not trusted")
    return Reconstruction("two_stage", "P01", "right", model.scale_group_names,
                          np.linspace(0.9, 1.1, model.n_scale_groups), model.marker_names,
                          0.001 * rng.normal(size=(model.n_markers, 3)), (fit,),
                          SolverReport("two-stage (least_squares)", "1 of 1 recordings not converged", 12, 0.5,
                                       1.25, True, "scaling fitted"))


def test_json_round_trip_keeps_every_field(result, tmp_path):
    back = read_reconstruction_json(write_reconstruction_json(result, tmp_path / "r.json"))
    assert (back.method, back.participant, back.side, back.report) == (
        result.method, result.participant, result.side, result.report)
    np.testing.assert_array_equal(back.scales, result.scales)
    np.testing.assert_array_equal(back.offsets, result.offsets)
    a, b = back.recordings[0], result.recordings[0]
    assert (a.name, a.status, a.message, a.coordinate_names) == (b.name, b.status, b.message, b.coordinate_names)
    np.testing.assert_array_equal(a.coordinates, b.coordinates)  # NaN where failed, bit for bit elsewhere
    np.testing.assert_array_equal(a.frame_ok, b.frame_ok)
    np.testing.assert_array_equal(a.times, b.times)
    assert set(a.diagnostics) == set(b.diagnostics)
    for key in a.diagnostics:
        np.testing.assert_array_equal(a.diagnostics[key], b.diagnostics[key])


def test_damaged_or_foreign_files_are_refused(result, tmp_path):
    path = write_reconstruction_json(result, tmp_path / "r.json")
    text = path.read_text()
    path.write_text(text[:len(text) // 2])
    with pytest.raises(ValueError, match=r"r\.json: not a readable reconstruction JSON"):
        read_reconstruction_json(path)
    document = json.loads(text)
    document["schema"] = "drakehand.reconstruction/1"
    path.write_text(json.dumps(document))
    with pytest.raises(ValueError, match=rf"r\.json: schema: expected '{SCHEMA}', got 'drakehand.reconstruction/1'"):
        read_reconstruction_json(path)
    document = json.loads(text)
    document["recordings"][0]["status"] = "fine"
    path.write_text(json.dumps(document))
    with pytest.raises(ValueError, match=r"r\.json: RecordingFit 'rec': status: expected one of"):
        read_reconstruction_json(path)
    document = json.loads(text)
    document["recordings"][0]["coordinates"][0][3] = "x"
    path.write_text(json.dumps(document))
    with pytest.raises(ValueError, match=r"r\.json: recordings\[0\]\.coordinates: expected numbers"):
        read_reconstruction_json(path)
    document = json.loads(text)
    del document["recordings"][0]["frame_ok"]
    path.write_text(json.dumps(document))
    with pytest.raises(ValueError, match=r"r\.json: recordings\[0\]: missing field 'frame_ok'"):
        read_reconstruction_json(path)


def test_mot_is_in_degrees_and_trc_is_the_models_markers_in_mm(result, right_model, tmp_path):
    model = right_model
    fit = result.recordings[0]
    lines = write_mot(model, fit, tmp_path / "a.mot").read_text().splitlines()
    coupled = model.table.coupled_joints
    columns = model.n_coordinates + len(coupled)
    assert lines[:6] == ["a", "version=1", "nRows=5", f"nColumns={columns + 1}", "inDegrees=yes", "endheader"]
    header = lines[6].split("\t")
    assert header == ["time", *model.coordinate_names, *(c.name for c in coupled)]  # the .osim's coordinates
    row = np.array(lines[8].split("\t"), float)  # frame 1
    i, t = header.index("pro_sup"), header.index("thorax_tx")
    assert row[i] == pytest.approx(np.degrees(fit.coordinates[1, model.coordinate_index("pro_sup")]), abs=1e-6)
    assert row[t] == pytest.approx(fit.coordinates[1, model.coordinate_index("thorax_tx")], abs=1e-6)
    for c in coupled:  # the plant's coupled joint positions, in degrees
        plant_q = model.plant_positions_from_coordinates(fit.coordinates[1])
        joint = model.plant.GetJointByName(c.name)
        assert row[header.index(c.name)] == pytest.approx(np.degrees(plant_q[joint.position_start()]), abs=1e-5)
    assert lines[9].split("\t")[1:] == ["NaN"] * columns  # the failed frame
    table = angles_table(model, fit)
    assert list(table.columns) == ["time", *model.coordinate_names, "frame_ok"]
    trc = write_trc(model, fit, result.scales, result.offsets, tmp_path / "a.trc").read_text().splitlines()
    assert trc[2].split("\t")[3:5] == [str(model.n_markers), "mm"]
    values = np.array(trc[6].split("\t")[2:], float).reshape(-1, 3)
    expected = model.marker_kinematics(fit.coordinates[0], result.scales, result.offsets,
                                       with_jacobians=False).positions[0]
    np.testing.assert_allclose(values, 1e3 * expected, atol=1e-4)
    assert trc[8].split("\t")[2:] == ["NaN"] * (3 * model.n_markers)


def test_standard_deviations_reach_the_json_and_the_angle_table(result, right_model, tmp_path):
    model = right_model
    fit = result.recordings[0]
    sd = np.full(fit.coordinates.shape, np.radians(1.5))
    sd[:, 0] = 0.002  # a translation, in m
    sd[2] = np.nan  # the failed frame
    sd[:, 5] = 0.0  # held
    with_sd = dataclasses.replace(result, recordings=(dataclasses.replace(fit, coordinate_sd=sd),),
                                  scale_sd=np.linspace(0.01, 0.06, model.n_scale_groups),
                                  offset_sd=np.full((model.n_markers, 3), 0.004))
    back = read_reconstruction_json(write_reconstruction_json(with_sd, tmp_path / "r.json"))
    np.testing.assert_array_equal(back.recordings[0].coordinate_sd, sd)
    np.testing.assert_array_equal(back.scale_sd, with_sd.scale_sd)
    np.testing.assert_array_equal(back.offset_sd, with_sd.offset_sd)
    table = angles_table(model, back.recordings[0])
    name = model.coordinate_names[7]
    np.testing.assert_allclose(table[f"{name}_sd"].to_numpy()[[0, 1, 3, 4]], 1.5)  # degrees, as the angles
    assert table[f"{model.coordinate_names[0]}_sd"].iloc[0] == pytest.approx(0.002)  # metres
    assert np.isnan(table[f"{name}_sd"].iloc[2])
    # and without standard deviations: none in the file, no columns
    plain = read_reconstruction_json(write_reconstruction_json(result, tmp_path / "p.json"))
    assert plain.scale_sd is None and plain.recordings[0].coordinate_sd is None
    assert not any(c.endswith("_sd") for c in angles_table(model, plain.recordings[0]).columns)
    document = json.loads((tmp_path / "r.json").read_text())
    document["scale_sd"] = [0.1]
    (tmp_path / "r.json").write_text(json.dumps(document))
    with pytest.raises(ValueError, match=r"r\.json: scale_sd: expected shape \(6,\), got \(1,\)"):
        read_reconstruction_json(tmp_path / "r.json")
