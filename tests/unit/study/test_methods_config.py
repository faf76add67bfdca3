"""Method configuration files: strict loading into the option dataclasses, one name per option
(old names refused with their new one), string options checked against their Literal, the
participant priors shared by both methods, and the defaults unchanged."""

import inspect
import re
from typing import get_args, get_type_hints

import pytest

from drakehand.end_to_end import SOLVERS, EndToEndConfig
from drakehand.model.priors import PARTICIPANT_PRIORS, ParticipantPriors
from drakehand.study.methods_config import RENAMED, MethodsConfig, load_methods_config
from drakehand.two_stage import TwoStageConfig
from drakehand.two_stage.inverse_kinematics import IKConfig
from drakehand.two_stage.scaling import fit_scales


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


@pytest.mark.parametrize(("section", "old"), sorted(RENAMED))
def test_an_old_name_is_refused_with_its_new_one(tmp_path, section, old):
    path = tmp_path / "m.toml"
    path.write_text(f"[{section}]\n{old} = 1.0\n")
    new = re.escape(RENAMED[section, old])
    with pytest.raises(ValueError, match=rf"/m\.toml: \[{re.escape(section)}\] {old} was renamed {new}$"):
        load_methods_config(path)


def test_the_renamed_weights_and_the_moved_priors_are_read_under_their_new_names(tmp_path):
    path = tmp_path / "m.toml"
    path.write_text("[end_to_end]\noffset_prior_weight = 30.0\n")
    with pytest.raises(ValueError, match=r"/m\.toml: \[end_to_end\] offset_prior_weight was renamed "
                                         r"offset_prior_weight_px2_per_m2$"):
        load_methods_config(path)
    path.write_text("[end_to_end]\noffset_prior_weight_px2_per_m2 = 30.0\nscale_prior_weight_px2 = 2.0\n"
                    "[end_to_end.priors]\noffset_sd_m = 0.004\nratio_sd = { \"fingers/hand\" = 0.1 }\n"
                    "[two_stage.scaling]\noffset_prior_weight_m2_per_m2 = 0.5\n"
                    "tip_across_prior_weight_m2_per_m2 = 4.5\nscale_prior_weight_m2 = 2e-4\n"
                    "[two_stage.priors]\ntip_across_sd_m = 0.002\n")
    config = load_methods_config(path)
    e, s = config.end_to_end, config.two_stage.scaling
    assert (e.offset_prior_weight_px2_per_m2, e.scale_prior_weight_px2) == (30.0, 2.0)
    assert e.priors == ParticipantPriors(offset_sd_m=0.004, ratio_sd={"fingers/hand": 0.1})
    assert (s.offset_prior_weight_m2_per_m2, s.tip_across_prior_weight_m2_per_m2, s.scale_prior_weight_m2) == (
        0.5, 4.5, 2e-4)
    assert config.two_stage.priors == ParticipantPriors(tip_across_sd_m=0.002)
    with pytest.raises(TypeError):  # (no aliases in Python either)
        EndToEndConfig(offset_prior_weight=30.0)
    with pytest.raises(TypeError):
        TwoStageConfig(marker_spread_m=0.003)


@pytest.mark.parametrize(("text", "message"), [
    ('[end_to_end]\ntrajectory = "spline"\n',
     r"m\.toml: \[end_to_end\]: trajectory: expected one of \['per_frame', 'bspline'\], got 'spline'"),
    ('[end_to_end]\ninitialization = "random"\n',
     r"m\.toml: \[end_to_end\]: initialization: expected one of \['two_stage', 'given'\], got 'random'"),
    ('[end_to_end.loss]\nkind = "tukey"\n',
     r"m\.toml: \[end_to_end\.loss\]: robust loss kind: expected one of \['huber', 'cauchy', 'none'\], "
     r"got 'tukey'"),
    ('[two_stage.ik]\nsolver = "gurobi"\n',
     r"m\.toml: \[two_stage\.ik\]: solver: expected one of \['least_squares', 'snopt', 'ipopt', 'opensim'\], "
     r"got 'gurobi'"),
])
def test_a_string_option_outside_its_literal_is_one_line_naming_the_field(tmp_path, text, message):
    path = tmp_path / "m.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=f"/{message}$") as error:
        load_methods_config(path)
    assert "\n" not in str(error.value)


def test_a_string_option_is_checked_in_python_too():
    with pytest.raises(ValueError, match=r"^solver: expected one of \['lm', 'ceres', 'snopt', 'ipopt', 'al'\], "
                                         r"got 'newton'$"):
        EndToEndConfig(solver="newton")
    with pytest.raises(ValueError, match=r"^solver: expected one of \['least_squares', 'snopt', 'ipopt', "
                                         r"'opensim'\], got 'SNOPT'$"):
        IKConfig(solver="SNOPT")
    assert get_args(get_type_hints(EndToEndConfig)["solver"]) == SOLVERS


def test_both_methods_hold_the_same_participant_priors_by_default(tmp_path):
    defaults = MethodsConfig()
    assert defaults.two_stage.priors is defaults.end_to_end.priors is PARTICIPANT_PRIORS
    assert TwoStageConfig().priors is EndToEndConfig().priors
    assert inspect.signature(fit_scales).parameters["priors"].default is PARTICIPANT_PRIORS
    path = tmp_path / "m.toml"
    path.write_text("[end_to_end]\nsmoothness_weight = 50.0\n[two_stage.ik]\nsolver = \"snopt\"\n")
    read = load_methods_config(path)
    assert read.two_stage.priors == read.end_to_end.priors == PARTICIPANT_PRIORS


def test_the_defaults_are_the_numbers_written_here(tmp_path):
    """Renaming an option keeps its number: the same values reach the same code."""
    path = tmp_path / "empty.toml"
    path.write_text("")
    for config in (load_methods_config(None), load_methods_config(path)):
        e, two = config.end_to_end, config.two_stage
        assert e.offset_prior_weight_px2_per_m2 == 100.0
        assert e.scale_prior_weight_px2 == 1.0
        assert e.ratio_prior_weight == 1e-2
        assert e.smoothness_weight == 100.0
        assert (e.loss.kind, e.loss.scale_px) == ("huber", 10.0)
        assert (e.solver, e.trajectory, e.initialization) == ("lm", "per_frame", "two_stage")
        assert two.scaling.offset_prior_weight_m2_per_m2 == 0.25
        assert two.scaling.tip_across_prior_weight_m2_per_m2 == 2.25
        assert two.scaling.scale_prior_weight_m2 == 1e-4
        assert two.scaling.marker_noise_m == 0.005
        assert two.ik.solver == "least_squares"
        for priors in (e.priors, two.priors):
            assert priors.offset_sd_m == 0.003
            assert priors.tip_across_sd_m == 0.001
            assert priors.scale_sd == 0.08
            assert dict(priors.ratio_sd) == {"fingers/hand": 0.05, "forearm/upper_arm": 0.05}


def test_the_documented_example_loads_with_the_camera_options(tmp_path):
    import drakehand.study.methods_config as module

    example = module.__doc__.split("::\n\n")[1].split("\n\n\n")[0].split("\nA weight")[0]
    path = tmp_path / "example.toml"
    path.write_text("\n".join(line[4:] for line in example.splitlines()))
    config = load_methods_config(path)
    assert config.end_to_end.refine_cameras and config.end_to_end.sync == "auto"
    assert config.end_to_end.camera_priors.rotation_sd_deg == 1.0
    path.write_text('[end_to_end]\nsync = "always"\n')
    with pytest.raises(ValueError, match=r"sync: expected one of \['none', 'auto'\], got 'always'$"):
        load_methods_config(path)
    path.write_text('[end_to_end.camera_priors]\nrotation_sd_deg = 0.0\n')
    with pytest.raises(ValueError, match=r"camera_priors\.rotation_sd_deg: expected > 0, got 0\.0"):
        load_methods_config(path)
