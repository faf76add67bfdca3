"""The study runner through files: both methods, outputs, report, resume, failures."""

import json
import shutil
import subprocess
import sys

import pandas as pd
import pytest

from drakehand import synthetic as syn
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
