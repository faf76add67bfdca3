"""Ctrl-C at any point of a command: no traceback, exit 130 (128 + SIGINT, as a shell reports a
process that SIGINT ended), nothing half-written."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

import drakehand
from drakehand import synthetic as syn

PACKAGE_ROOT = str(os.path.dirname(os.path.dirname(drakehand.__file__)))  # this checkout or installation


@pytest.fixture(scope="module")
def study(right_model, tmp_path_factory):
    folder = tmp_path_factory.mktemp("interrupt")
    record = syn.make_study(right_model, n_participants=1, tasks=("asl_b",), duration=4.0, seed=3)
    syn.write_synthetic_study(record, folder)
    return folder


def interrupted(arguments, delay, cwd):
    paths = [PACKAGE_ROOT, os.environ.get("PYTHONPATH")]
    environment = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, paths))}
    process = subprocess.Popen([sys.executable, "-m", "drakehand", *arguments], cwd=cwd, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, env=environment)
    time.sleep(delay)
    process.send_signal(signal.SIGINT)
    out, err = process.communicate(timeout=120)
    return process.returncode, err


@pytest.mark.parametrize("delay", [0.15, 0.4, 0.8, 1.5, 3.0, 6.0])
def test_ctrl_c_at_any_point_of_a_fit_is_clean(study, tmp_path, delay):
    """From the imports (the first second) through reading, the start and the fit."""
    out = tmp_path / "out"
    code, err = interrupted(["fit", "--calibration", str(study / "calibration.toml"), "--unit", "mm",
                             "--keypoints", str(study / "keypoints" / "P01_asl_b_1"), "--fps", "30",
                             "--out", str(out)], delay, tmp_path)
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    if code in (0, 3):  # finished before the signal came: whole outputs
        json.loads((out / "end_to_end" / "reconstruction.json").read_text())
    else:  # 130: said so; -2: ended by the signal before Python took it over (the shell shows 130)
        assert code in (130, -signal.SIGINT), (code, err)
        assert code == -signal.SIGINT or err.strip().splitlines()[-1].endswith("interrupted"), err
    assert not [p for p in tmp_path.rglob("*") if p.name.endswith(".tmp")]  # nothing half-written
    result = out / "end_to_end" / "reconstruction.json"
    assert not result.exists() or json.loads(result.read_text())["schema"]


@pytest.mark.parametrize("delay", [0.3, 2.0, 8.0])
def test_ctrl_c_during_a_study_is_clean_and_releases_the_folder(study, tmp_path, delay):
    out = tmp_path / "results"
    code, err = interrupted(["study", "run", str(study / "manifest.toml"), "--out", str(out), "--no-progress"],
                            delay, tmp_path)
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert code in (0, 3, 130, -signal.SIGINT), (code, err)
    assert not (out / ".drakehand.lock").exists()  # the next run is not refused
    assert not [p for p in tmp_path.rglob("*") if p.name.endswith(".tmp")]


def test_ctrl_c_inside_a_compiled_modules_initialisation_is_an_interruption(monkeypatch, capsys):
    """pybind11 turns a KeyboardInterrupt during a module's initialisation into "ImportError:
    initialization failed" caused by it (seen importing pydrake): still exit 130, no traceback."""
    from drakehand import cli

    def importing(*args, **kwargs):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as error:
            raise ImportError("initialization failed") from error

    monkeypatch.setattr(cli, "build_parser", importing)
    assert cli.main(["fit", "--help"]) == 130
    assert capsys.readouterr().err.strip().splitlines() == ["drakehand: interrupted"]
    monkeypatch.undo()

    def a_real_import_error(*args, **kwargs):
        raise ImportError("no module named 'nowhere'")

    monkeypatch.setattr(cli, "build_parser", a_real_import_error)
    with pytest.raises(ImportError, match="nowhere"):  # not every ImportError is Ctrl-C
        cli.main(["fit", "--help"])
