"""The command line: demo end to end, help, and one-line errors."""

import subprocess
import sys

import numpy as np

from drakehand.calibration_io import read_calibration
from drakehand.cli import main
from drakehand.keypoints import Keypoints2D


def test_demo_writes_calibration_and_keypoints(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--participants", "1", "--tasks", "asl_b",
                 "grasp_ball", "--duration", "3"]) == 0
    text = capsys.readouterr().out
    assert "P01_grasp_ball_1" in text and "34 coordinates" in text and "end-to-end" in text
    rig = read_calibration(out / "calibration.toml", unit="m")
    kp = Keypoints2D.from_npz(out / "keypoints" / "P01_asl_b_1.npz")
    assert kp.camera_names == rig.names and kp.data.shape == (8, 90, 28, 3)
    assert np.isfinite(kp.uv[kp.observed()]).all()


def test_errors_are_one_line_with_exit_status_2(capsys):
    assert main(["demo", "--participants", "0", "--out", "/tmp/drakehand-none"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("drakehand demo: error:") and "\n" not in err


def test_help_runs_as_a_command():
    result = subprocess.run([sys.executable, "-m", "drakehand.cli", "demo", "--help"],
                            capture_output=True, text=True)
    assert result.returncode == 0 and "--participants" in result.stdout


def test_two_stage_and_fit_commands_read_files_and_write_outputs(tmp_path, capsys):
    from drakehand.results_io import read_reconstruction_json

    demo = tmp_path / "demo"
    assert main(["demo", "--out", str(demo), "--participants", "1", "--tasks", "asl_b",
                 "--duration", "2"]) == 0
    capsys.readouterr()
    common = ["--calibration", str(demo / "calibration.toml"), "--unit", "m", "--keypoints",
              str(demo / "keypoints" / "P01_asl_b_1.npz"), "--participant", "P01"]
    out = tmp_path / "results"
    assert main(["two-stage", *common, "--out", str(out)]) == 0
    assert main(["fit", *common, "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "end_to_end (lm): CONVERGENCE" in text
    result = read_reconstruction_json(out / "end_to_end" / "reconstruction.json")
    assert result.method == "end_to_end" and result.recordings[0].coordinates.shape == (60, 34)
    mot = (out / "end_to_end" / "P01_asl_b_1.mot").read_text().splitlines()
    assert mot[4] == "inDegrees=yes" and mot[6].split("\t")[:3] == ["time", "thorax_tx", "thorax_ty"]
    assert (out / "two_stage" / "P01_asl_b_1_markers.trc").read_text().startswith("PathFileType\t4")
    angles = (out / "two_stage" / "P01_asl_b_1_angles.csv").read_text().splitlines()
    assert angles[0].startswith("time,thorax_tx") and len(angles) == 61


def test_input_errors_are_one_line(tmp_path, capsys):
    missing = tmp_path / "none.toml"
    assert main(["fit", "--calibration", str(missing), "--unit", "m", "--keypoints", "x.npz"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"drakehand fit: error: {missing}: file not found"
