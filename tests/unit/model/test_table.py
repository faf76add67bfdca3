"""The parameter table and the committed SDFormat files agree; the table is read strictly."""

import subprocess
import sys
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from drakehand.model.data_files import osim_path, parameter_table_path, sdf_path
from drakehand.model.table import ModelTable
from tests.conftest import PROJECT_ROOT


@pytest.fixture(scope="module")
def table():
    return ModelTable.from_toml(parameter_table_path())


def test_committed_sdf_and_osim_files_are_the_rendered_table(table):
    from drakehand.model.opensim_model import to_osim

    for variant, rendered in (("right", table), ("left", table.mirrored()), ("both", table.bilateral_table())):
        assert sdf_path(variant).read_text() == rendered.to_sdformat()
        assert osim_path(variant).read_text() == to_osim(rendered)


def test_the_two_arm_table_is_both_one_arm_tables_on_one_thorax(table):
    both = table.bilateral_table()
    assert both.side == "both" and both.sides == ("right", "left")
    for side, one in (("right", table), ("left", table.mirrored())):
        suffix = {"right": "_r", "left": "_l"}[side]
        for spec in one.segments[1:]:  # every segment but the thorax, renamed, same geometry
            twin = both.segment(spec.name + suffix)
            assert (twin.location, twin.orientation, twin.capsules, twin.side, twin.base) == (
                spec.location, spec.orientation, spec.capsules, side, spec.name)
        coupled = {c.name: c for c in both.coupled_joints}
        for c in one.coupled_joints:
            assert (coupled[c.name + suffix].coordinate, coupled[c.name + suffix].axis) == (
                c.coordinate + suffix, c.axis)
        limits = {c.name: (c.lower, c.upper, c.axis) for c in both.coordinates}
        for c in one.coordinates[6:]:
            assert limits[c.name + suffix] == (c.lower, c.upper, c.axis)
    assert both.segments[0] == table.segments[0]
    markers = {m.name: m for m in both.markers}
    assert "shoulder_other" not in markers and "hip_other_l" not in markers
    assert markers["hip_l"].position == table.mirrored().markers[table.marker_names.index("hip")].position
    assert markers["hip_l"].body == "thorax" and markers["neck"].side == ""
    with pytest.raises(ValueError, match="already two-armed"):
        both.bilateral_table()
    with pytest.raises(ValueError, match="shared_scale_groups: \\['toes'\\] are not scale groups"):
        table.bilateral_table(["toes"])


def test_generator_check_mode_reports_up_to_date():
    result = subprocess.run(
        [sys.executable, "tools/generate_model.py", "--check"],
        cwd=PROJECT_ROOT, capture_output=True, text=True,
    )
    assert result.returncode == 0, result.stderr


def test_table_has_the_design_coordinates_and_markers(table):
    names = table.coordinate_names
    assert len(names) == 34
    assert names[:6] == ("thorax_tx", "thorax_ty", "thorax_tz", "thorax_rx", "thorax_ry", "thorax_rz")
    assert names[6:13] == ("elv_angle", "shoulder_elv", "shoulder_rot", "elbow_flexion", "pro_sup",
                           "deviation", "flexion")
    hand = [n for n in names[13:]]
    assert len(hand) == 21
    for n in (2, 3, 4, 5):
        assert {f"mcp{n}_flex", f"mcp{n}_abd", f"pip{n}_flex", f"dip{n}_flex"} <= set(hand)
    assert {"cmc1_flex", "cmc1_abd", "mcp1_flex", "mcp1_abd", "ip1_flex"} <= set(hand)
    paper_markers = ["wrist", "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip"] + [
        f"{f}_{j}" for f in ("index", "middle", "ring", "little") for j in ("mcp", "pip", "dip", "tip")
    ] + ["sternum", "clavicle", "shoulder", "elbow_lateral", "elbow_medial", "wrist_radial",
         "wrist_ulnar"]
    assert list(table.marker_names[:28]) == paper_markers
    assert table.scale_groups == ("thorax", "shoulder_girdle", "upper_arm", "forearm", "hand", "fingers")
    for c in table.coordinates:
        assert c.limits_source.strip(), c.name
    for c in table.coupled_joints:
        assert c.source.strip(), c.name


def test_table_says_what_its_coordinates_are(table):
    groups = {c.name: c.group for c in table.coordinates}
    assert {n for n, g in groups.items() if g == "thorax"} == set(table.floating_base)
    assert [groups[n] for n in ("elv_angle", "pro_sup", "flexion", "ip1_flex", "dip5_flex")] == [
        "arm", "arm", "wrist", "thumb", "little"]
    assert table.digit_groups == ("thumb", "index", "middle", "ring", "little")
    # Distal joints are derived from the tree (the joints of leaf segments), not from names.
    assert set(table.distal_coordinates) == {"ip1_flex", "dip2_flex", "dip3_flex", "dip4_flex", "dip5_flex"}
    assert table.mirrored().distal_coordinates == table.distal_coordinates


def test_floating_base_and_digit_groups_are_checked(tmp_path):
    text = parameter_table_path().read_text()
    path = tmp_path / "bad.toml"
    path.write_text(text.replace('floating_base = ["thorax_rx", "thorax_ry", "thorax_rz",',
                                 'floating_base = ["thorax_tx", "thorax_ry", "thorax_rz",', 1))
    with pytest.raises(ValueError, match=r"bad\.toml: \[model\]\.floating_base: expected 6 coordinates "
                                         r"\(3 rotations, then 3 translations\)"):
        ModelTable.from_toml(path)
    path.write_text(text.replace('digit_groups = ["thumb",', 'digit_groups = ["toe",', 1))
    with pytest.raises(ValueError, match=r"\[model\]\.digit_groups: \['toe'\] are no coordinate's group"):
        ModelTable.from_toml(path)
    path.write_text(text.replace('name = "pro_sup"\nkind = "rotation"\ngroup = "arm"\n',
                                 'name = "pro_sup"\nkind = "rotation"\n', 1))
    with pytest.raises(ValueError, match=r"\('pro_sup'\)\.group: missing field"):
        ModelTable.from_toml(path)


@pytest.mark.parametrize("side", ["right", "left", "both"])
def test_sdf_values_match_the_table(table, side):
    """Read the .sdf as XML, independently of the renderer, and compare every joint and marker."""
    t = {"right": table, "left": table.mirrored(), "both": table.bilateral_table()}[side]
    root = ET.parse(sdf_path(side)).getroot()
    joints = {j.get("name"): j for j in root.iter("joint")}
    expected_joints = [c.name for c in t.coordinates if c.axis is not None] + [
        c.name for c in t.coupled_joints]
    assert sorted(joints) == sorted(expected_joints)
    for name in expected_joints:
        j = joints[name]
        axis = np.array(j.find("axis/xyz").text.split(), float)
        np.testing.assert_allclose(axis, t.joint_axis(name), atol=1e-8)
        lower = float(j.find("axis/limit/lower").text)
        upper = float(j.find("axis/limit/upper").text)
        np.testing.assert_allclose(np.degrees([lower, upper]), t.joint_limits_deg(name), atol=1e-6)
    frames = {f.get("name"): f for f in root.iter("frame")}
    for marker in t.markers:
        f = frames[f"marker_{marker.name}"]
        assert f.get("attached_to") == marker.body
        np.testing.assert_allclose(np.array(f.find("pose").text.split(), float)[:3], marker.position,
                                   atol=1e-9)
    # Each segment's proximal joint sits at the table location in its parent.
    links = {link.get("name"): link for link in root.iter("link")}
    for segment in t.segments:
        first = f"{segment.name}__{segment.joints[0]}" if len(segment.joints) > 1 else segment.name
        pose = np.array(links[first].find("pose").text.split(), float)
        np.testing.assert_allclose(pose[:3], segment.location, atol=1e-9)
        np.testing.assert_allclose(pose[3:], np.radians(segment.orientation), atol=1e-9)


def test_coupled_limits_follow_their_coordinate(table):
    lower, upper = table.joint_limits_deg("sc_elevation")
    assert (lower, upper) == pytest.approx((0.0, 0.25 * 120.0))
    lower, upper = table.joint_limits_deg("cmc5_flex")
    assert (lower, upper) == pytest.approx((0.22 * -45.0, 0.22 * 90.0))


def test_scaled_rendering_scales_locations_and_adds_offsets(table):
    offsets = np.zeros((len(table.markers), 3))
    offsets[table.marker_names.index("index_tip")] = [0.001, 0.002, 0.003]
    root = ET.fromstring(table.to_sdformat(scales={"fingers": 1.1}, marker_offsets=offsets))
    links = {link.get("name"): link for link in root.iter("link")}
    pose = np.array(links["index_middle"].find("pose").text.split(), float)
    np.testing.assert_allclose(pose[:3], [0.0, 0.0, -0.040 * 1.1], atol=1e-12)
    # The index proximal phalanx hangs from the hand (hand group): unscaled by "fingers".
    first = links["index_proximal__mcp2_abd"]
    np.testing.assert_allclose(np.array(first.find("pose").text.split(), float)[:3],
                               [0.030, 0.004, -0.094], atol=1e-12)
    frames = {f.get("name"): f for f in root.iter("frame")}
    tip = np.array(frames["marker_index_tip"].find("pose").text.split(), float)[:3]
    np.testing.assert_allclose(tip, [0.001, 0.002, -0.020 * 1.1 + 0.003], atol=1e-12)


def test_unknown_field_is_an_error_naming_file_and_entry(tmp_path):
    text = parameter_table_path().read_text().replace(
        'name = "elbow_flexion"\n', 'name = "elbow_flexion"\ncolour = "red"\n', 1)
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=r"bad\.toml: \[\[coordinates\]\] #10 \('elbow_flexion'\): "
                                         r"unknown field\(s\) \['colour'\]"):
        ModelTable.from_toml(path)


def test_wrong_type_and_bad_reference_are_errors(tmp_path):
    text = parameter_table_path().read_text()
    path = tmp_path / "bad.toml"
    path.write_text(text.replace("lower = 0.0\nupper = 150.0", 'lower = "zero"\nupper = 150.0', 1))
    with pytest.raises(ValueError, match=r"\('elbow_flexion'\)\.lower: expected a number, got 'zero'"):
        ModelTable.from_toml(path)
    path.write_text(text.replace('parent = "humerus"', 'parent = "femur"', 1))
    with pytest.raises(ValueError, match=r"segments 'ulna'\.parent: expected a segment listed before"):
        ModelTable.from_toml(path)
