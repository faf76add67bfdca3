"""Results you can trust: absurd detections change nothing, a wrong unit or misaligned cameras are
caught, exit statuses mean what they say, caches are checked, names stay inside the output."""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import tomli_w
import tomllib

from drakehand import synthetic as syn
from drakehand.cli import main
from drakehand.end_to_end import fit_end_to_end
from drakehand.io.calibration import read_calibration, write_calibration
from drakehand.io.keypoint_files import read_keypoints
from drakehand.keypoints import Keypoints2D
from drakehand.study import engines, runner
from drakehand.study.manifest import StudyManifest
from drakehand.two_stage import fit_two_stage

CAMERA, FRAME, KEYPOINT = 2, 40, 8  # the one observation made absurd


@pytest.fixture(scope="module")
def recording(right_model):
    rig = syn.make_rig(seed=0)
    participant = syn.make_participant(right_model, "P01", seed=1)
    rec = syn.simulate_recording(right_model, rig, participant, "asl_b", duration=4.0, repetitions=1, seed=2)
    return rig, rec


def fit_both(model, rig, keypoints):
    two_stage = fit_two_stage(model, rig, {"r": keypoints})
    return two_stage, fit_end_to_end(model, rig, {"r": keypoints}, initial=two_stage)


@pytest.fixture(scope="module")
def references(right_model, recording):
    rig, rec = recording
    data = rec.keypoints.data.copy()
    assert data[CAMERA, FRAME, KEYPOINT, 2] > 0.25  # a real observation
    data[CAMERA, FRAME, KEYPOINT] = [np.nan, np.nan, 0.0]
    without = Keypoints2D(data, rec.keypoints.camera_names, rec.keypoints.keypoint_names, rec.keypoints.fps)
    return fit_both(right_model, rig, rec.keypoints), fit_both(right_model, rig, without)


@pytest.mark.parametrize("pixels", [1e30, 1e6, 1e4])
def test_one_absurd_keypoint_counts_as_missing(right_model, recording, references, pixels):
    rig, rec = recording
    clean, without = references
    data = rec.keypoints.data.copy()
    data[CAMERA, FRAME, KEYPOINT, :2] = pixels
    absurd = Keypoints2D(data, rec.keypoints.camera_names, rec.keypoints.keypoint_names, rec.keypoints.fps)
    results = fit_both(right_model, rig, absurd)
    for method, result, reference, clean_result in zip(("two_stage", "end_to_end"), results, without, clean):
        fit = result.recordings[0]
        assert fit.status == reference.recordings[0].status and fit.severity != "failure", (method, fit.message)
        assert fit.diagnostics["n_rejected_outside_image"].sum() == 1
        assert fit.diagnostics["n_rejected_outside_image"][FRAME] == 1
        # exactly the fit in which that detection is absent
        np.testing.assert_allclose(fit.coordinates, reference.recordings[0].coordinates, atol=1e-9, equal_nan=True)
        difference = np.degrees(np.abs(fit.coordinates - clean_result.recordings[0].coordinates))
        if method == "end_to_end":  # measured 0.13 deg (its two-stage start moved a little)
            assert np.nanmax(difference) < 0.2
        else:  # one detection fewer moves the two-stage's adaptive thresholds and scales a little: its
            # weak joints follow (measured: median 0.004 deg, max 1.1 deg)
            assert np.nanmedian(difference) < 0.01 and np.nanmax(difference) < 1.5


def test_scores_above_one_count_as_one_and_absurd_scores_are_refused(right_model, recording):
    rig, rec = recording
    data = rec.keypoints.data.copy()
    data[0, :10, :, 2] = np.where(data[0, :10, :, 2] > 0, 1.3, 0.0)  # RTMPose-like scores
    kp = Keypoints2D(data, rec.keypoints.camera_names, rec.keypoints.keypoint_names, rec.keypoints.fps)
    screened, counts = kp.screened(rig)
    assert screened.confidence.max() == 1.0
    assert counts["n_confidence_clipped"][:10].sum() == (data[0, :10, :, 2] > 1).sum() > 0
    data[1, 5, 3, 2] = 50.0
    with pytest.raises(ValueError, match=r"confidence: expected scores in \[0, 10\], got 50\.0 \(camera 'cam_2', "
                                         r"frame 5, keypoint 'thumb_ip'; 1 such values\)"):
        Keypoints2D(data, rec.keypoints.camera_names, rec.keypoints.keypoint_names, rec.keypoints.fps)


def test_a_calibration_in_metres_declared_as_mm(right_model, tmp_path, recording):
    rig, rec = recording
    path = tmp_path / "calibration.toml"
    write_calibration(rig, path, unit="m")
    with pytest.raises(ValueError, match=r"is the unit 'm'\? \(force_unit / --force-unit accepts it\)"):
        read_calibration(path, unit="mm")
    with pytest.warns(UserWarning, match="implausible"):
        shrunk = read_calibration(path, unit="mm", force_unit=True)
    two_stage, end_to_end = fit_both(right_model, shrunk, rec.keypoints)
    for result in (two_stage, end_to_end):
        fit = result.recordings[0]
        assert fit.severity == "failure" and not result.converged, fit.status
    assert "reprojection_too_large" in end_to_end.recordings[0].message


def test_a_hand_seen_by_one_camera_is_flagged(right_model, recording):
    rig, rec = recording
    data = rec.keypoints.data.copy()
    hand = [i for i, n in enumerate(rec.keypoints.keypoint_names) if n == "wrist" or "_" in n and n.split("_")[0]
            in ("thumb", "index", "middle", "ring", "little")]
    data[1:, 30:90][:, :, hand] = np.nan  # frames 30-89: the hand in camera 1 only
    kp = Keypoints2D(data, rec.keypoints.camera_names, rec.keypoints.keypoint_names, rec.keypoints.fps)
    _, result = fit_both(right_model, rig, kp)
    fit = result.recordings[0]
    assert result.report.converged  # the solver met its tolerance ...
    assert fit.status == "too_many_frames_flagged"  # ... but 60 of 120 frames rest on single views
    assert not fit.frame_ok[30:90].any() and fit.frame_ok[:25].all()
    assert "60 seen by fewer than two cameras" in fit.message and "frames 30-89" in fit.message


def test_one_frame_recordings_fit(right_model, recording):
    """Frame 20 alone, against its truth: measured mean errors two-stage / end-to-end 6.6 / 6.5 deg
    over the arm and hand (the neutral pose is 15.6 deg off), 4.2 / 3.5 deg over the arm, model
    markers 6.5 / 4.4 mm from the true ones (one frame pins the scales and offsets only loosely)."""
    rig, rec = recording
    participant = syn.make_participant(right_model, "P01", seed=1)  # the recording's participant
    truth = rec.coordinates[20]
    true_markers = right_model.marker_kinematics(truth, participant.scales, participant.offsets,
                                                 with_jacobians=False).positions[0]
    two_stage, end_to_end = fit_both(right_model, rig, rec.keypoints.select(frames=[20]))
    arm = right_model.coordinates_in("arm")
    marker_error_mm = []
    for result in (two_stage, end_to_end):
        q = result.recordings[0].coordinates
        assert q.shape == (1, right_model.n_coordinates)
        assert np.isfinite(q).all() and result.report.converged
        error = np.degrees(np.abs(q[0] - truth))
        assert error[6:].mean() < 9.0 and error[arm].mean() < 6.0, (result.method, error[6:].mean())
        markers = right_model.marker_kinematics(q[0], result.scales, result.offsets,
                                                with_jacobians=False).positions[0]
        marker_error_mm.append(1e3 * np.linalg.norm(markers - true_markers, axis=1).mean())
    assert marker_error_mm[0] < 9.0
    assert marker_error_mm[1] < 0.85 * marker_error_mm[0]  # the end-to-end fit moved toward the truth


# -------------------------------------------------------------------------------------------------
# Files: synchronisation of cameras
# -------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def files(right_model, tmp_path_factory):
    """A synthetic study on disk (1 participant, 2 recordings of 4 s)."""
    folder = tmp_path_factory.mktemp("files")
    study = syn.make_study(right_model, n_participants=1, tasks=("asl_b", "grasp_ball"), duration=4.0, seed=3)
    return syn.write_synthetic_study(study, folder / "study"), study


def edit_mmpose(path, change):
    document = json.loads(path.read_text())
    change(document["instance_info"])
    path.write_text(json.dumps(document))


def test_cameras_whose_frames_do_not_line_up_are_refused(files, tmp_path):
    manifest, study = files
    folder = tmp_path / "kp"
    shutil.copytree(manifest.parent / "keypoints" / study.recordings[0].name, folder)
    edit_mmpose(folder / "cam_3.json", lambda frames: [f.update(frame_id=f["frame_id"] + 1000) for f in frames])
    with pytest.raises(ValueError, match=r"the cameras' frame numbers do not line up \(.*'cam_3' 1000-1119.*\); "
                                         r"if every camera's first frame is the same instant, use align='first_frame'"):
        read_keypoints(folder, fps=30)
    shifted = read_keypoints(folder, fps=30, align="first_frame")
    original = read_keypoints(manifest.parent / "keypoints" / study.recordings[0].name, fps=30)
    np.testing.assert_array_equal(shifted.data, original.data)


def test_duplicated_short_and_empty_camera_files_are_refused(files, tmp_path):
    manifest, study = files
    source = manifest.parent / "keypoints" / study.recordings[0].name
    for label, change, message in (
            ("duplicate", lambda frames: frames[5].update(frame_id=4),
             r"cam_3\.json: \[5\]\.frame_id: frame 4 appears twice"),
            ("short", lambda frames: frames.__delitem__(slice(10, None)),
             r"cam_3\.json: camera 'cam_3' has 10 frames where the recording spans 120 .*a truncated file\?"),
            ("empty", lambda frames: frames.clear(), r"cam_3\.json: no frames")):
        folder = tmp_path / label
        shutil.copytree(source, folder)
        edit_mmpose(folder / "cam_3.json", change)
        with pytest.raises(ValueError, match=message):
            read_keypoints(folder, fps=30)


# -------------------------------------------------------------------------------------------------
# The command line: exit statuses, outputs, pipes
# -------------------------------------------------------------------------------------------------
def cli_inputs(manifest, study, unit="mm"):
    return ["--calibration", str(manifest.parent / "calibration.toml"), "--unit", unit, "--keypoints",
            str(manifest.parent / "keypoints" / study.recordings[0].name), "--fps", "30"]


def test_exit_status_says_converged_warning_failure_or_bad_input(files, tmp_path, capsys):
    manifest, study = files
    assert main(["fit", *cli_inputs(manifest, study), "--out", str(tmp_path / "a")]) == 0
    plateau = tmp_path / "plateau.toml"  # an iteration limit long after the cost stopped moving
    plateau.write_text("[end_to_end]\nmax_iterations = 15\nfunction_tolerance = 0.0\n")
    assert main(["fit", *cli_inputs(manifest, study), "--config", str(plateau), "--out", str(tmp_path / "b")]) == 3
    assert "iteration_limit_small_change" in capsys.readouterr().out
    assert main(["fit", *cli_inputs(manifest, study, unit="m"), "--force-unit", "--out", str(tmp_path / "c")]) == 1
    assert "reprojection_too_large" in capsys.readouterr().out
    assert main(["fit", *cli_inputs(manifest, study, unit="m"), "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("drakehand fit: error: ") and "is the unit 'mm'?" in err and "\n" not in err
    assert not (tmp_path / "d" / "end_to_end").exists()


def test_an_unwritable_output_is_refused_before_any_fit(files, tmp_path, capsys):
    manifest, study = files
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(["fit", *cli_inputs(manifest, study), "--out", str(blocker / "out")]) == 2
    assert "output folder is not writable" in capsys.readouterr().err
    status = subprocess.run([sys.executable, "-m", "drakehand", "study", "run", str(manifest), "--out",
                             str(blocker / "results")], capture_output=True, text=True)
    assert status.returncode == 2 and "output folder is not writable" in status.stderr
    assert "Traceback" not in status.stderr


def test_output_piped_into_a_closed_pipe_is_no_traceback(files):
    manifest, study = files
    process = subprocess.Popen([sys.executable, "-m", "drakehand", "--help"], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE)
    process.stdout.close()  # like `| head -0`
    _, err = process.communicate(timeout=120)
    assert b"Traceback" not in err and b"BrokenPipe" not in err


def test_files_follow_the_umask(tmp_path):
    from drakehand.base.atomic_files import atomic_write_text

    previous = os.umask(0o027)
    try:
        path = atomic_write_text(tmp_path / "x" / "a.txt", "hello")
    finally:
        os.umask(previous)
    assert path.read_text() == "hello" and (path.stat().st_mode & 0o777) == 0o640
    assert not list(path.parent.glob(".*.tmp"))


# -------------------------------------------------------------------------------------------------
# Studies: no ground truth, failures, caches, names
# -------------------------------------------------------------------------------------------------
def without_truth(manifest, folder):
    shutil.copytree(manifest.parent, folder)
    document = tomllib.loads((folder / "manifest.toml").read_text())
    document.pop("participants")
    for entry in document["recordings"]:
        entry.pop("truth")
    (folder / "manifest.toml").write_text(tomli_w.dumps(document))
    return folder / "manifest.toml"


def test_a_study_without_ground_truth_finishes(files, tmp_path, capsys):
    manifest, _ = files
    plain = without_truth(manifest, tmp_path / "inputs")
    exit_status = main(["study", "run", str(plain), "--out", str(tmp_path / "out"), "--no-progress"])
    severity = json.loads((tmp_path / "out" / "status.json").read_text())["severity"]
    assert exit_status == {"ok": 0, "warning": 3}[severity]  # finished: no failure
    text = capsys.readouterr().out
    assert "per recording: status, PCK @ 10 px, median reprojection error (px)\n" in text
    assert "MAE" not in text and "report:" in text
    page = (tmp_path / "out" / "report.html").read_text()
    assert "end-to-end: 2 of 2 recordings converged" in page


def test_the_report_renders_what_finished_and_names_what_did_not(files, tmp_path, capsys):
    manifest, study = files
    plain = without_truth(manifest, tmp_path / "inputs")
    (plain.parent / "keypoints" / study.recordings[1].name / "cam_2.json").write_text("{ broken")
    assert main(["study", "run", str(plain), "--out", str(tmp_path / "out"), "--no-progress"]) == 1
    text = capsys.readouterr().out
    assert f"P01 {study.recordings[1].name}: not read:" in text
    page = (tmp_path / "out" / "report.html").read_text()
    assert "Not converged or not finished" in page and "cam_2.json: not valid JSON" in page
    assert "end-to-end: 1 of 2 recordings converged" in page


def test_caches_are_checked_and_failures_never_reused(files, tmp_path, monkeypatch):
    manifest, study = files
    inputs = tmp_path / "inputs"
    plain = without_truth(manifest, inputs)
    out = tmp_path / "out"
    runner.run_study(plain, out, progress=False, report=False)
    calls = []
    real = engines.run_method

    def counted(manifest_path, participant, method, *rest):
        if method == "two_stage":  # a participant's first task
            calls.append(participant)
        return real(manifest_path, participant, method, *rest)

    monkeypatch.setattr(engines, "run_method", counted)

    def run():
        calls.clear()
        return runner.run_study(plain, out, progress=False, report=False)

    keypoints = inputs / "keypoints" / study.recordings[0].name / "cam_1.json"
    os.utime(keypoints, (1, 1))  # a new time, the same content: reused
    run()
    assert calls == []
    name = study.recordings[0].name
    for method, derived in (("two_stage", f"{name}_angles.csv"), ("end_to_end", f"{name}.mot"),
                            ("end_to_end", f"{name}_markers.trc"), ("two_stage", "scaled_model.osim")):
        path = out / "P01" / method / derived
        written = path.read_text()
        path.write_text(written[: len(written) // 2])  # a derived file truncated: run again, rewritten
        run()
        assert calls == ["P01"] and path.read_text().count("\n") == written.count("\n"), derived
    (out / "P01" / "end_to_end" / f"{name}.mot").unlink()  # or deleted
    run()
    assert calls == ["P01"] and (out / "P01" / "end_to_end" / f"{name}.mot").is_file()
    run()
    assert calls == []  # and reused once whole again
    saved = out / "P01" / "end_to_end" / "reconstruction.json"
    saved.write_text(saved.read_text()[:1000])  # truncated: run again
    status = run()
    assert calls == ["P01"] and status["participants"]["P01"]["end_to_end"]["state"] == "done"
    document = json.loads(saved.read_text())
    document["schema"] = "drakehand.reconstruction/1"  # another version's file: run again
    saved.write_text(json.dumps(document))
    run()
    assert calls == ["P01"]
    good = keypoints.read_text()
    keypoints.write_text("{ broken")  # a failure ...
    status = run()
    assert status["participants"]["P01"]["failures"] and status["severity"] == "failure"
    run()
    assert calls == ["P01"]  # ... is not reused: it runs again
    keypoints.write_text(good)  # fixed: runs again and succeeds
    status = run()
    assert calls == ["P01"] and not status["participants"]["P01"]["failures"]
    assert status["severity"] in ("ok", "warning")  # no failure left (warnings: plausibility checks)


@pytest.mark.parametrize("name", ["../outside", "/tmp/abs", "a/b", "..", ".hidden", "C:x", "a\\b", " pad"])
def test_names_that_are_paths_are_refused_before_any_work(files, tmp_path, name):
    manifest, _ = files
    document = tomllib.loads(manifest.read_text())
    document["recordings"][0]["participant"] = name
    path = manifest.parent / "bad_names.toml"
    path.write_text(tomli_w.dumps(document))
    with pytest.raises(ValueError, match=r"bad_names\.toml: \[\[recordings\]\] #1 \('P01_asl_b_1'\)\.participant: "
                                         r"expected a name usable as a file name|expected a non-empty name"):
        StudyManifest.from_toml(path)
    assert main(["study", "run", str(path), "--out", str(tmp_path / "out")]) == 2
    assert not (tmp_path / "out").exists()


def test_an_unreadable_calibration_fails_its_participant_not_the_study(files, tmp_path, capsys):
    manifest, _ = files
    plain = without_truth(manifest, tmp_path / "inputs")
    (plain.parent / "folder.toml").mkdir()
    toml_document = tomllib.loads(plain.read_text())
    for entry in toml_document["recordings"]:
        entry["calibration"] = "folder.toml"
    plain.write_text(tomli_w.dumps(toml_document))
    assert main(["study", "run", str(plain), "--out", str(tmp_path / "out"), "--no-progress"]) == 1
    text = capsys.readouterr().out
    assert "P01 two_stage: FAILED: " in text and "folder.toml: is a folder, expected a TOML file" in text
    status = json.loads((tmp_path / "out" / "status.json").read_text())
    assert status["severity"] == "failure" and status["participants"]["P01"]["end_to_end"]["state"] == "failed"
    assert "is a folder" in (tmp_path / "out" / "report.html").read_text()
