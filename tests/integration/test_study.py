"""The study runner through files: both methods, outputs, report, resume, failures."""

import io
import json
import shutil
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from drakehand import synthetic as syn
from drakehand.io.results_files import read_reconstruction_json
from drakehand.study import engines
from drakehand.study.manifest import StudyManifest
from drakehand.study.runner import run_study
from drakehand.synthetic.files import write_synthetic_study


@pytest.fixture(scope="module")
def study_folder(right_model, tmp_path_factory):
    folder = tmp_path_factory.mktemp("study")
    study = syn.make_study(right_model, n_participants=2, tasks=("asl_b", "grasp_ball"),
                           duration=2.0, seed=4)
    manifest = write_synthetic_study(study, folder / "inputs")
    return manifest


@pytest.fixture(scope="module")
def first_run(study_folder, tmp_path_factory):
    out = tmp_path_factory.mktemp("results")
    status = run_study(study_folder, out, jobs=2, progress=False)
    return out, status


def test_runs_both_methods_and_writes_every_output(first_run):
    out, status = first_run
    for participant in ("P01", "P02"):
        info = status["participants"][participant]
        assert info["two_stage"]["state"] == "done" and info["end_to_end"]["state"] == "done"
        for method in ("two_stage", "end_to_end"):
            folder = out / participant / method
            assert (folder / "reconstruction.json").exists()
            assert (folder / f"{participant}_asl_b_1.mot").exists()
            assert (folder / f"{participant}_grasp_ball_1_markers.trc").exists()
    for name in ("pck", "differences", "errors_vs_truth", "convergence", "extension"):
        assert (out / "tables" / f"{name}.csv").exists() and (out / "tables" / f"{name}.parquet").exists()
    assert (out / "stats" / "joint_differences.txt").read_text().startswith("joint differences")
    page = (out / "report.html").read_text()
    for figure in ("difference_map", "asl_b_traces", "object_task_traces", "pck_by_task",
                   "error_vs_truth"):
        assert f"figures/{figure}.png" in page and (out / "figures" / f"{figure}.png").stat().st_size > 10_000
    convergence = pd.read_csv(out / "tables" / "convergence.csv", keep_default_na=False)
    end_to_end = convergence[convergence["method"] == "end_to_end"]
    assert f"end-to-end: {end_to_end['converged'].sum()} of 4 recordings converged" in page
    assert end_to_end["converged"].sum() >= 3  # at most a flat hand's fingers at a limit (a warning)
    assert ("Plausibility warnings" in page) == (convergence["warnings"] != "").any()
    assert set(convergence.loc[convergence["warnings"] != "", "status"]) <= {"implausible", "frames_flagged",
                                                                             "iteration_limit_small_change"}


def read_mot(path):
    """(header fields, table) of an OpenSim motion file."""
    text = path.read_text()
    assert "endheader\n" in text, f"{path.name}: no header"
    head, body = text.split("endheader\n", 1)
    fields = dict(line.split("=", 1) for line in head.splitlines()[1:] if "=" in line)
    return fields, pd.read_csv(io.StringIO(body), sep="\t")


def read_trc(path):
    """(header fields, marker names, (F,) times, (F, M, 3) mm) of an OpenSim marker file."""
    lines = path.read_text().splitlines()
    fields = dict(zip(lines[1].split("\t"), lines[2].split("\t")))
    names = [n for n in lines[3].split("\t")[2:] if n]
    rows = np.array([[float(v) for v in line.split("\t")] for line in lines[6:]])
    assert (rows[:, 0] == np.arange(1, len(rows) + 1)).all()  # Frame# 1, 2, ...
    return fields, names, rows[:, 1], rows[:, 2:].reshape(len(rows), len(names), 3)


def test_the_outputs_hold_the_reconstruction_and_are_near_the_truth(first_run, study_folder, right_model):
    """The angles CSV, .mot and .trc of every recording hold the reconstruction's values (to their
    printed digits), and these are near the synthetic truth: mean errors measured (2-s recordings
    with outliers) two-stage 8.4-12.6 deg and 10-15 mm, end-to-end 4.6-5.5 deg and 4.5-5.8 mm."""
    out, _ = first_run
    model = right_model
    rotation = ~model.is_translation
    bounds = {"two_stage": (16.0, 20.0), "end_to_end": (7.5, 8.0)}  # (deg, mm)
    for participant in ("P01", "P02"):
        for method in ("two_stage", "end_to_end"):
            folder = out / participant / method
            result = read_reconstruction_json(folder / "reconstruction.json")
            assert [f.name for f in result.recordings] == [f"{participant}_asl_b_1", f"{participant}_grasp_ball_1"]
            for fit in result.recordings:
                truth = np.load(study_folder.parent / "truth" / f"{fit.name}.npz")
                expected = fit.coordinates.copy()
                expected[:, rotation] = np.degrees(expected[:, rotation])
                F = len(fit.times)
                angles = pd.read_csv(folder / f"{fit.name}_angles.csv")
                assert list(angles.columns[:model.n_coordinates + 2]) == ["time", *model.coordinate_names, "frame_ok"]
                np.testing.assert_allclose(angles["time"], fit.times, rtol=1e-5, atol=1e-9)
                np.testing.assert_allclose(angles[list(model.coordinate_names)], expected, rtol=1e-5, atol=1e-9)
                assert (angles["frame_ok"].to_numpy() == fit.frame_ok).all()
                fields, motion = read_mot(folder / f"{fit.name}.mot")
                assert (fields["inDegrees"], int(fields["nRows"]), int(fields["nColumns"])) == (
                    "yes", F, motion.shape[1])
                coupled = model.table.coupled_joints
                assert list(motion.columns) == ["time", *model.coordinate_names, *(c.name for c in coupled)]
                np.testing.assert_allclose(motion[list(model.coordinate_names)], expected, atol=1e-6)
                for c in coupled:
                    np.testing.assert_allclose(motion[c.name], c.coefficient * expected[:, model.coordinate_names.index(
                        c.coordinate)] + c.offset, atol=1e-5)
                fields, names, times, markers_mm = read_trc(folder / f"{fit.name}_markers.trc")
                assert (fields["Units"], int(fields["NumFrames"]), int(fields["NumMarkers"])) == (
                    "mm", F, len(model.marker_names))
                assert names == list(model.marker_names)
                np.testing.assert_allclose(times, fit.times, atol=1e-6)
                kinematics = model.marker_kinematics(fit.coordinates, result.scales, result.offsets,
                                                     with_jacobians=False).positions
                np.testing.assert_allclose(markers_mm, 1e3 * kinematics, atol=1e-3)
                error_deg = np.abs(expected - model.to_display_units(truth["coordinates"]))[:, 6:].mean()
                error_mm = np.linalg.norm(markers_mm - 1e3 * truth["markers_W"], axis=2).mean()
                assert error_deg < bounds[method][0] and error_mm < bounds[method][1], (fit.name, method, error_deg,
                                                                                        error_mm)


def test_the_report_leaves_the_plotting_state_alone(first_run, study_folder):
    """Figures are drawn on matplotlib Figure objects: pyplot is never imported and the backend
    the user chose is kept."""
    out, _ = first_run
    code = ("import sys, matplotlib\nmatplotlib.use('svg')\n"
            "from drakehand.study.manifest import StudyManifest\n"
            "from drakehand.study.report import build_report\n"
            f"build_report(StudyManifest.from_toml({str(study_folder)!r}), {str(out)!r})\n"
            "print(matplotlib.get_backend(), 'matplotlib.pyplot' in sys.modules)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split() == ["svg", "False"]


def test_resume_skips_finished_participants(first_run, study_folder, monkeypatch, tmp_path):
    out = tmp_path / "results"
    shutil.copytree(first_run[0], out)  # the shared first run stays as it is for the other tests
    calls = []
    monkeypatch.setattr(engines, "run_method",
                        lambda *args: calls.append(args[1:3]) or {"state": "failed", "reason": "not run"})
    run_study(study_folder, out, jobs=1, progress=False, report=False)
    assert calls == []  # nothing re-run
    # an interrupted participant (no result on disk) runs again, alone
    shutil.rmtree(out / "P02" / "end_to_end")
    run_study(study_folder, out, jobs=1, progress=False, report=False)
    assert calls == [("P02", "two_stage"), ("P02", "end_to_end")]


def test_a_broken_recording_is_recorded_and_the_rest_run(study_folder, tmp_path):
    inputs = tmp_path / "inputs"
    shutil.copytree(study_folder.parent, inputs)
    broken = inputs / "keypoints" / "P01_grasp_ball_1" / "cam_3.json"
    broken.write_text("{ not json")
    manifest = inputs / "manifest.toml"
    status = run_study(manifest, tmp_path / "out", jobs=1, progress=False, report=False)
    info = status["participants"]["P01"]
    assert info["failures"][0]["recording"] == "P01_grasp_ball_1"
    assert "cam_3.json: not valid JSON" in info["failures"][0]["reason"]
    assert info["end_to_end"]["state"] == "done"
    saved = json.loads((tmp_path / "out" / "status.json").read_text())
    assert saved["participants"]["P01"]["failures"] == info["failures"]


def test_a_recording_no_method_can_use_is_set_aside_with_its_cause_and_the_rest_run(study_folder, tmp_path):
    inputs = tmp_path / "inputs"
    shutil.copytree(study_folder.parent, inputs)
    for path in (inputs / "keypoints" / "P01_grasp_ball_1").glob("cam_*.json"):  # scores of another scale
        document = json.loads(path.read_text())
        for frame in document["instance_info"]:
            for instance in frame["instances"]:
                instance["keypoint_scores"] = [0.1 * s for s in instance["keypoint_scores"]]
        path.write_text(json.dumps(document))
    status = run_study(inputs / "manifest.toml", tmp_path / "out", jobs=1, progress=False, report=False)
    info = status["participants"]["P01"]
    assert [f["recording"] for f in info["failures"]] == ["P01_grasp_ball_1"]
    assert "recording 'P01_grasp_ball_1': no keypoint has confidence >= 0.25" in info["failures"][0]["reason"]
    assert info["two_stage"]["state"] == "done" and info["end_to_end"]["state"] == "done"
    assert "P01_grasp_ball_1" not in info["end_to_end"]["recordings"] and info["end_to_end"]["recordings"]


def test_manifest_errors_name_file_and_field(tmp_path):
    path = tmp_path / "m.toml"
    path.write_text('[study]\nunit = "mm"\n[[recordings]]\nparticipant = "P1"\nname = "a"\n'
                    'task = "asl_b"\nparadigm = "postures"\nkeypoints = "k"\n')
    with pytest.raises(ValueError, match=r"m\.toml: \[\[recordings\]\] #1 \('a'\)\.paradigm: expected one of"):
        StudyManifest.from_toml(path)
    path.write_text('[study]\nunit = "mm"\n[[recordings]]\nparticipant = "P1"\nname = "a"\n'
                    'task = "asl_b"\nparadigm = "posture"\nkeypoints = "k"\n')
    with pytest.raises(ValueError, match=r"calibration: missing"):
        StudyManifest.from_toml(path)


def test_the_participant_among_several_people_is_a_study_option(tmp_path):
    path = tmp_path / "m.toml"
    recording = 'participant = "P1"\ntask = "asl_b"\nparadigm = "posture"\ncalibration = "c.toml"\n'
    path.write_text(f'[study]\nunit = "mm"\nperson = "best"\n[[recordings]]\nname = "a"\nkeypoints = "k"\n{recording}'
                    f'[[recordings]]\nname = "b"\nkeypoints = "l"\nperson = "track:1"\n{recording}')
    manifest = StudyManifest.from_toml(path)
    assert [e.person for e in manifest.recordings] == ["best", "track:1"]
    digest = manifest.digest("P1")
    path.write_text(path.read_text().replace('"track:1"', "2"))
    assert StudyManifest.from_toml(path).recordings[1].person == 2
    assert StudyManifest.from_toml(path).digest("P1") != digest  # another choice: the results are stale
    path.write_text(path.read_text().replace("person = 2", 'person = "someone"'))
    with pytest.raises(ValueError, match=r"m\.toml: \[\[recordings\]\] #2 \('b'\)\.person: expected 'auto', 'best', "
                                         r"'track:N' or an index >= 0, got 'someone'"):
        StudyManifest.from_toml(path)


def test_each_participants_tables_are_saved_exactly_and_computed_again_only_when_stale(
        first_run, study_folder, monkeypatch, tmp_path):
    from drakehand.study import participant_tables as pt
    from drakehand.study.report import compute_tables

    out = tmp_path / "results"
    shutil.copytree(first_run[0], out)
    manifest = StudyManifest.from_toml(study_folder)
    for participant in ("P01", "P02"):
        assert first_run[1]["participants"][participant]["tables"]["state"] == "done"
        saved, _ = pt.participant_tables(manifest, out, participant)
        fresh, _ = pt.compute_participant_tables(manifest, out, participant)
        for name in pt.TABLES:  # read back from JSON: the same values, bit for bit, and dtypes
            pd.testing.assert_frame_equal(saved[name], fresh[name], check_exact=True)
    combined = compute_tables(manifest, out)
    calls = []
    real = pt.compute_participant_tables
    monkeypatch.setattr(pt, "compute_participant_tables", lambda *a: calls.append(a[2]) or real(*a))
    cached = compute_tables(manifest, out)
    assert calls == []  # the saved tables are used
    for name in combined:
        pd.testing.assert_frame_equal(cached[name], combined[name], check_exact=True)
    shutil.rmtree(out / "P02" / "two_stage")  # a result changed: that participant's tables are stale
    stale = compute_tables(manifest, out)
    assert calls == ["P02"]
    differences = stale["differences"]
    assert set(differences["participant"]) == {"P01"} and set(combined["differences"]["participant"]) == {"P01", "P02"}
    p02 = stale["convergence"][stale["convergence"]["participant"] == "P02"]
    assert set(p02.loc[p02["method"] == "two_stage", "status"]) == {"failed"}
