"""The command line: demo end to end, help, and one-line errors."""

import json
import subprocess
import sys

import numpy as np

from drakehand import synthetic as syn
from drakehand.cli import main
from drakehand.io.calibration import read_calibration
from drakehand.io.keypoint_files import read_mmpose


def test_demo_writes_a_study_and_its_report(tmp_path, capsys):
    out = tmp_path / "demo"
    status = main(["demo", "--out", str(out), "--participants", "2", "--tasks", "asl_b",
                   "grasp_ball", "--duration", "5"])
    text = capsys.readouterr().out
    severity = json.loads((out / "results" / "status.json").read_text())["severity"]
    assert status == {"ok": 0, "warning": 3}[severity]  # the exit status is the study's severity
    assert ("plausibility warnings" in text) == ("implausible" in text)
    assert "P02_grasp_ball_1" in text and "34 coordinates" in text and "end-to-end" in text
    assert f"report: {out / 'results' / 'report.html'}" in text
    line = next(t for t in text.splitlines() if t.startswith("95 % intervals of the joint angles"))
    shares = [float(line.split(f"{label} ")[1].split(" %")[0]) for label in ("two-stage", "end-to-end")]
    assert all(50 <= v <= 100 for v in shares), line  # both methods' intervals hold the truth most of the time
    rig = read_calibration(out / "study" / "calibration.toml", unit="mm")
    kp = read_mmpose({c: out / "study" / "keypoints" / "P01_asl_b_1" / f"{c}.json"
                                  for c in rig.names}, fps=30)
    assert kp.camera_names == rig.names and kp.data.shape == (8, 150, 28, 3)
    assert np.isfinite(kp.uv[kp.observed()]).all()


def test_errors_are_one_line_with_exit_status_2(capsys, tmp_path):
    assert main(["demo", "--participants", "0", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("drakehand demo: error:") and "\n" not in err


def test_help_runs_as_a_command():
    result = subprocess.run([sys.executable, "-m", "drakehand.cli", "demo", "--help"],
                            capture_output=True, text=True)
    assert result.returncode == 0 and "--participants" in result.stdout


def test_two_stage_and_fit_commands_read_files_and_write_outputs(tmp_path, capsys):
    from drakehand.io.results_files import read_reconstruction_json
    from drakehand.model import load_model
    from drakehand.synthetic.files import write_synthetic_study

    model = load_model()
    demo = tmp_path / "study"
    write_synthetic_study(syn.make_study(model, n_participants=1, tasks=("asl_b",), duration=5.0), demo)
    common = ["--calibration", str(demo / "calibration.toml"), "--unit", "mm", "--keypoints",
              str(demo / "keypoints" / "P01_asl_b_1"), "--fps", "30", "--participant", "P01"]
    out = tmp_path / "results"
    status = main(["two-stage", *common, "--out", str(out)])
    two_stage = read_reconstruction_json(out / "two_stage" / "reconstruction.json")
    assert status == {"ok": 0, "warning": 3}[two_stage.severity]
    assert main(["fit", *common, "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "end_to_end (lm): CONVERGENCE; converged" in text and "P01_asl_b_1" in text
    result = read_reconstruction_json(out / "end_to_end" / "reconstruction.json")
    assert result.method == "end_to_end" and result.recordings[0].coordinates.shape == (150, 34)
    assert main(["compare", str(out / "end_to_end" / "reconstruction.json"),
                 str(out / "two_stage" / "reconstruction.json"), "--csv", str(tmp_path / "d.csv")]) == 0
    assert "end_to_end vs two_stage, 1 recordings" in capsys.readouterr().out
    header = "recording,participant,joint,group,side,unit,held,abs_diff,abs_diff_sd,n\n"
    assert (tmp_path / "d.csv").read_text().startswith(header)
    mot = (out / "end_to_end" / "P01_asl_b_1.mot").read_text().splitlines()
    assert mot[4] == "inDegrees=yes" and mot[6].split("\t")[:3] == ["time", "thorax_tx", "thorax_ty"]
    assert (out / "two_stage" / "P01_asl_b_1_markers.trc").read_text().startswith("PathFileType\t4")
    angles = (out / "two_stage" / "P01_asl_b_1_angles.csv").read_text().splitlines()
    assert angles[0].startswith("time,thorax_tx") and len(angles) == 151


def test_input_errors_are_one_line(tmp_path, capsys):
    missing = tmp_path / "none.toml"
    assert main(["fit", "--calibration", str(missing), "--unit", "m", "--keypoints", "x.npz"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"drakehand fit: error: {missing}: file not found"


def test_fit_refines_the_cameras_and_writes_the_refined_calibration(tmp_path, capsys):
    from drakehand.io.calibration import read_time_offsets, write_calibration
    from drakehand.model import load_model
    from drakehand.synthetic.files import write_synthetic_study

    model = load_model()
    demo = tmp_path / "study"
    study = syn.make_study(model, n_participants=1, tasks=("grasp_ball",), duration=5.0)
    write_synthetic_study(study, demo)
    truth = read_calibration(demo / "calibration.toml", unit="mm")
    cams = list(truth.cameras)
    c = cams[2]
    cams[2] = type(c)(c.name, c.K, c.distortion, c.R_CW, c.p_CW + c.R_CW @ np.array([0.0, 0.03, 0.0]), c.image_size)
    write_calibration(type(truth)(tuple(cams)), demo / "moved.toml", unit="mm")  # cam_3 moved 30 mm
    status = main(["fit", "--calibration", str(demo / "moved.toml"), "--unit", "mm", "--keypoints",
                   str(demo / "keypoints" / "P01_grasp_ball_1"), "--fps", "30", "--refine-cameras", "--sync", "auto",
                   "--out", str(tmp_path / "out")])
    text = capsys.readouterr().out
    assert status == 3 and "camera_disagrees: camera 'cam_3'" in text  # moved beyond its prior: named
    line = next(t for t in text.splitlines() if t.startswith("cam_3 "))
    assert float(line.split()[2]) > 20 and line.endswith("moved beyond its prior")  # mm
    refined = read_calibration(tmp_path / "out" / "end_to_end" / "refined_calibration.toml", unit="m")
    assert np.linalg.norm(refined["cam_3"].center_W - truth["cam_3"].center_W) < 0.012
    assert set(read_time_offsets(tmp_path / "out" / "end_to_end" / "refined_calibration.toml").values()) == {0.0}
