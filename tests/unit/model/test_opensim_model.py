"""The model as OpenSim: the ``.osim`` rendering loads in OpenSim 4.6 and is the same model as the
Drake plant (marker positions on random poses, scaled, with offsets, for one arm and both),
with the same coordinates, ranges and couplings."""

import xml.etree.ElementTree as ET

import numpy as np
import pytest

from drakehand.model.opensim_model import frame_fixed_xyz, to_osim


def random_pose(model, rng):
    q = rng.uniform(model.lower_limits, model.upper_limits)
    q[model.base_translation_index] = rng.normal(0.0, 0.5, 3)  # the workspace bounds are +-20 m
    return q


def opensim_markers(opensim, osim_model, state, model, q):
    """(n_markers, 3) m in ground: OpenSim's marker positions at coordinates q, the coupled
    coordinates set by OpenSim's own CoordinateCouplerConstraints (assembly)."""
    coordinates = osim_model.getCoordinateSet()
    for name, value in zip(model.coordinate_names, q):
        coordinates.get(name).setValue(state, float(value), False)
    osim_model.assemble(state)
    osim_model.realizePosition(state)
    markers = osim_model.getMarkerSet()
    return np.array([[markers.get(m).getLocationInGround(state).get(k) for k in range(3)]
                     for m in model.marker_names])


@pytest.mark.parametrize("side", ["right", "left", "both"])
def test_opensim_and_drake_put_every_marker_at_the_same_place(opensim, side, tmp_path, request):
    model = request.getfixturevalue(f"{side}_model")
    rng = np.random.default_rng(7)
    scales = rng.uniform(0.85, 1.15, len(model.table.scale_groups))
    offsets = rng.normal(0.0, 0.005, (model.n_markers, 3))
    path = tmp_path / f"{side}.osim"
    path.write_text(to_osim(model.table, scales=scales, marker_offsets=offsets))
    osim_model = opensim.Model(str(path))
    state = osim_model.initSystem()
    worst = 0.0
    for _ in range(20):
        q = random_pose(model, rng)
        drake = model.marker_kinematics(q, scales, offsets, with_jacobians=False).positions[0]
        worst = max(worst, float(np.abs(opensim_markers(opensim, osim_model, state, model, q) - drake).max()))
    assert worst < 1e-6, worst


def test_coordinates_ranges_and_couplings_are_the_models(opensim, right_model, tmp_path):
    model = right_model
    path = tmp_path / "right.osim"
    path.write_text(to_osim(model.table))
    osim_model = opensim.Model(str(path))
    state = osim_model.initSystem()
    coordinates = osim_model.getCoordinateSet()
    coupled = {c.name: c for c in model.table.coupled_joints}
    names = {coordinates.get(i).getName() for i in range(coordinates.getSize())}
    assert names == set(model.coordinate_names) | set(coupled)
    for i, name in enumerate(model.coordinate_names):
        c = coordinates.get(name)
        assert (c.getRangeMin(), c.getRangeMax()) == pytest.approx(  # (the file's 12 significant digits)
            (model.lower_limits[i], model.upper_limits[i]), rel=1e-11, abs=1e-12)
        assert c.getClamped(state) and not c.getLocked(state)
    for name, spec in coupled.items():  # set the source, OpenSim's constraint moves the dependent one
        source = coordinates.get(spec.coordinate)
        source.setValue(state, 0.6, True)
        assert coordinates.get(name).getValue(state) == pytest.approx(spec.coefficient * 0.6 + np.radians(spec.offset),
                                                                      abs=1e-6)


def test_defaults_and_locks_are_written_for_the_coordinates_named(right_model):
    text = to_osim(right_model.table, default_values={"elbow_flexion": 1.2}, locked=["thorax_tx"])
    root = ET.fromstring(text)
    by_name = {c.get("name"): c for c in root.iter("Coordinate")}
    assert float(by_name["elbow_flexion"].findtext("default_value")) == 1.2
    assert by_name["thorax_tx"].findtext("locked") == "true"
    assert by_name["elbow_flexion"].findtext("locked") == "false"
    shoulder = next(c for c in right_model.table.coupled_joints if c.coordinate == "shoulder_elv")
    assert float(by_name[shoulder.name].findtext("default_value")) == 0.0
    with pytest.raises(ValueError, match="'elbow': not a coordinate of the model"):
        to_osim(right_model.table, default_values={"elbow": 1.0})
    with pytest.raises(ValueError, match=r"marker_offsets: expected shape \("):
        to_osim(right_model.table, marker_offsets=np.zeros((2, 3)))


def test_frame_fixed_angles_give_the_tables_rotation():
    """OpenSim's frame-fixed x-y-z angles against the SDFormat roll-pitch-yaw, by hand."""
    def rx(a):
        return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])

    def ry(a):
        return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])

    def rz(a):
        return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])

    roll, pitch, yaw = np.radians([-4.0, -35.0, 45.0])  # the thumb metacarpal's joint frame
    a, b, c = frame_fixed_xyz((-4.0, -35.0, 45.0))
    np.testing.assert_allclose(rx(a) @ ry(b) @ rz(c), rz(yaw) @ ry(pitch) @ rx(roll), atol=1e-12)
