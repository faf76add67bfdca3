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
    assert "P01_grasp_ball_1" in text and "34 coordinates" in text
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
