"""Ceres is an optional extra: both methods fit without pyceres, only its lowering imports it, and
asking for solver "ceres" without it says how to install it (the CLI: one line, exit status 2)."""

import subprocess
import sys
import textwrap

import pytest

from drakehand.cli import EXIT_BAD_INPUT, main
from drakehand.end_to_end import EndToEndConfig, fit_end_to_end

LOWERING = "drakehand.end_to_end.ceres_lowering"
MESSAGE = "solver 'ceres': the pyceres package is not installed (pip install 'drakehand[ceres]')"


@pytest.fixture
def without_pyceres(monkeypatch):
    """As if pyceres were not installed: importing it raises ModuleNotFoundError."""
    monkeypatch.setitem(sys.modules, "pyceres", None)
    monkeypatch.delitem(sys.modules, LOWERING, raising=False)  # imported afresh, and restored after
    monkeypatch.delattr("drakehand.end_to_end.ceres_lowering", raising=False)


def test_cli_fit_with_solver_ceres_without_pyceres_says_how_to_install(without_pyceres, tmp_path, capsys):
    # (the inputs need not exist: the solver is checked before any input is read)
    code = main(["fit", "--solver", "ceres", "--calibration", str(tmp_path / "no.toml"), "--unit", "m",
                 "--keypoints", str(tmp_path / "no.npz"), "--out", str(tmp_path / "out")])
    captured = capsys.readouterr()
    assert code == EXIT_BAD_INPUT == 2
    assert captured.err == f"drakehand fit: error: {MESSAGE}\n"
    assert captured.out == ""


def test_fit_with_solver_ceres_without_pyceres_raises_before_any_fit(without_pyceres):
    with pytest.raises(ValueError, match=r"^solver 'ceres': the pyceres package is not installed "
                                         r"\(pip install 'drakehand\[ceres\]'\)$"):
        fit_end_to_end(None, None, {}, EndToEndConfig(solver="ceres"))  # nothing read before the check


def test_a_missing_dependency_of_pyceres_is_not_reported_as_pyceres_missing(monkeypatch):
    class Broken:  # pyceres there, but a module it needs is not
        def find_spec(self, name, path=None, target=None):
            if name == "pyceres":
                raise ModuleNotFoundError("No module named 'libceres'", name="libceres")
            return None

    monkeypatch.delitem(sys.modules, "pyceres", raising=False)
    monkeypatch.delitem(sys.modules, LOWERING, raising=False)
    monkeypatch.delattr("drakehand.end_to_end.ceres_lowering", raising=False)
    monkeypatch.setattr(sys, "meta_path", [Broken()] + sys.meta_path)
    with pytest.raises(ModuleNotFoundError, match="libceres"):
        import drakehand.end_to_end.ceres_lowering  # noqa: F401


def test_both_methods_fit_without_importing_pyceres():
    code = textwrap.dedent("""
        import sys

        import numpy as np

        import drakehand
        import drakehand.end_to_end.fit
        from drakehand import synthetic as syn
        from drakehand.end_to_end import fit_end_to_end
        from drakehand.model import load_model
        from drakehand.two_stage import fit_two_stage

        assert "pyceres" not in sys.modules, "importing the package imports pyceres"
        model = load_model("right")
        rig = syn.make_rig(seed=0)
        participant = syn.make_participant(model, "P01", seed=4)
        rec = syn.simulate_recording(model, rig, participant, "asl_b", duration=0.5, seed=5)
        two_stage = fit_two_stage(model, rig, {"r": rec.keypoints}, participant="P01")
        end_to_end = fit_end_to_end(model, rig, {"r": rec.keypoints}, participant="P01", initial=two_stage)
        assert end_to_end.report.solver == "lm" and end_to_end.report.converged, end_to_end.report
        for result in (two_stage, end_to_end):
            assert np.isfinite(result.recording("r").coordinates).all(), result.method
        print(sorted(m for m in sys.modules if m == "pyceres" or m.endswith("ceres_lowering")))
        """)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.strip() == "[]"  # neither pyceres nor its lowering was imported
