"""Method configuration files: strict loading into the option dataclasses."""

import pytest

from drakehand.study.methods_config import load_methods_config


def test_defaults_and_overrides(tmp_path):
    path = tmp_path / "methods.toml"
    path.write_text("""
[two_stage.triangulation]
reprojection_threshold_px = 12.0
[two_stage.ik]
solver = "snopt"
lock_thorax_after_frames = 10
marker_weights = { index_tip = 2.0 }
[end_to_end]
smoothness_weight = 50.0
[end_to_end.loss]
kind = "cauchy"
scale_px = 8.0
""")
    config = load_methods_config(path)
    assert config.two_stage.triangulation.reprojection_threshold_px == 12.0
    assert config.two_stage.triangulation.min_confidence == 0.25  # default kept
    assert config.two_stage.ik.solver == "snopt" and config.two_stage.ik.lock_thorax_after_frames == 10
    assert config.two_stage.ik.marker_weights == {"index_tip": 2.0}
    assert config.end_to_end.smoothness_weight == 50.0
    assert config.end_to_end.loss.kind == "cauchy" and config.end_to_end.loss.scale_px == 8.0
    assert load_methods_config(None).end_to_end.solver == "lm"


def test_unknown_keys_and_bad_values_name_file_and_field(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[end_to_end]\nsmoothnes_weight = 1.0\n")
    with pytest.raises(ValueError, match=r"bad\.toml: \[end_to_end\]: unknown field\(s\) \['smoothnes_weight'\]"):
        load_methods_config(path)
    path.write_text("[two_stage.ik]\nsolver = \"gurobi\"\n")
    with pytest.raises(ValueError, match=r"bad\.toml: \[two_stage\.ik\]: solver: expected one of"):
        load_methods_config(path)
    path.write_text("[two_stage.filter]\nmedian_window = \"five\"\n")
    with pytest.raises(ValueError, match=r"\.median_window: expected an integer, got 'five'"):
        load_methods_config(path)
