"""The parameter table rendered as an OpenSim 4 model (``.osim``): the same model as the SDFormat file.

What the table says, in OpenSim's terms (all in SI units: m, rad, kg):

- one ``Body`` per segment (mass of the table, scaled by s^3; the inertia the SDFormat file has);
- one ``CustomJoint`` per segment: its parent frame at the segment's ``location`` (scaled by the
  parent's scale group) with the segment's orientation as OpenSim's frame-fixed x-y-z angles; its
  joints, proximal first, as ``rotation1``..``rotation3`` of the ``SpatialTransform`` (each a
  ``LinearFunction`` of one coordinate of the same name, about the table's axis; OpenSim applies
  them in order about the axes of the moving frame, as the plant's chain of revolute joints does);
  unused rotations and translations are constant 0, about axes that complete a basis. OpenSim
  needs independent axes in one joint: where a segment's axes repeat (the shoulder's elevation
  plane and axial rotation, both about the humerus' long axis), the joint is split there, through a
  massless body ``<segment>__<joint>``, as OpenSim's MOBL-ARMS model does with its phantom bodies;
- the root segment (thorax): rotations about z, y, x (the floating base's yaw, pitch, roll:
  Drake's ``RpyFloatingJoint`` R = Rz Ry Rx) and translations along the ground's x, y, z;
- coordinates: the table's names, ranges and ``clamped`` (OpenSim IK keeps them in range);
- each coupled joint: a coordinate of its own, tied to its source coordinate by a
  ``CoordinateCouplerConstraint`` with ``LinearFunction(coefficient, offset)``;
- markers: ``Marker`` on their body at the scaled position plus the fitted offset;
- visual geometry: ellipsoids, spheres, and capsules as a cylinder with two spheres.

The world is the model's: z up, gravity along -z (OpenSim's own models put y up).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from typing import Mapping, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from drakehand.model.table import (
    INTERMEDIATE_LINK_INERTIA,
    ModelTable,
    SegmentSpec,
    format_numbers,
    scale_map,
    segment_inertia,
)

OPENSIM_DOCUMENT_VERSION = "40600"  # the file format of OpenSim 4.6
_GRAVITY = (0.0, 0.0, -9.80665)
_BASIS = np.eye(3)


def to_osim(table: ModelTable, *, scales: Mapping[str, float] | Sequence[float] | None = None,
            marker_offsets: np.ndarray | None = None, model_name: str | None = None,
            default_values: Mapping[str, float] | None = None, locked: Sequence[str] = ()) -> str:
    """Render the model as an OpenSim 4 ``.osim`` document.

    Args:
        scales: isotropic scale per group (mapping, or a sequence in ``table.scale_groups`` order);
            default all 1, as :meth:`ModelTable.to_sdformat`.
        marker_offsets: (n_markers, 3) m, added to the scaled marker positions in their body.
        model_name: default ``<name>_<side>``.
        default_values: coordinate name -> default value (rad, or m for translations; 0 otherwise);
            coupled coordinates follow their source.
        locked: coordinates locked at their default value (e.g. coordinates an IK holds).
    """
    scale_of = scale_map(table.scale_groups, scales)
    offsets = np.zeros((len(table.markers), 3))
    if marker_offsets is not None:
        offsets = np.asarray(marker_offsets, float)
        if offsets.shape != (len(table.markers), 3):
            raise ValueError(f"marker_offsets: expected shape ({len(table.markers)}, 3), got {offsets.shape}")
    defaults = dict(default_values or {})
    known = set(table.coordinate_names)
    for name in list(defaults) + list(locked):
        if name not in known:
            raise ValueError(f"'{name}': not a coordinate of the model (expected one of {sorted(known)})")
    for c in table.coupled_joints:
        defaults[c.name] = c.coefficient * defaults.get(c.coordinate, 0.0) + np.radians(c.offset)

    group_of = {s.name: s.group for s in table.segments}
    document = ET.Element("OpenSimDocument", Version=OPENSIM_DOCUMENT_VERSION)
    model = ET.SubElement(document, "Model", name=model_name or f"{table.name}_{table.side}")
    ET.SubElement(model, "Ground", name="ground")
    _text(model, "gravity", _GRAVITY)
    _text(model, "credits", "drakehand: generated from arm_hand_parameters.toml")
    _text(model, "length_units", "meters")
    _text(model, "force_units", "N")
    bodies = _set(model, "BodySet", "bodyset")
    joints = _set(model, "JointSet", "jointset")
    for segment in table.segments:
        parent_scale = scale_of.get(group_of.get(segment.parent, ""), 1.0)
        runs = _independent_runs(table, segment)
        parent = segment.parent
        for k, run in enumerate(runs):  # collinear axes: a chain through massless bodies
            child = segment.name if k == len(runs) - 1 else f"{segment.name}__{run[-1]}"
            if child == segment.name:
                bodies.append(_body(segment, scale_of[segment.group]))
            else:
                bodies.append(_massless_body(child))
            location, orientation = ((parent_scale * np.asarray(segment.location), segment.orientation) if k == 0
                                     else (np.zeros(3), (0.0, 0.0, 0.0)))
            joints.append(_joint(table, child, parent, run, location, orientation, defaults, set(locked)))
            parent = child
    constraints = _set(model, "ConstraintSet", "constraintset")
    for c in table.coupled_joints:
        coupler = ET.SubElement(constraints, "CoordinateCouplerConstraint", name=f"{c.name}_coupling")
        _text(coupler, "isEnforced", "true")
        function = ET.SubElement(ET.SubElement(coupler, "coupled_coordinates_function"), "LinearFunction",
                                 name="function")
        _text(function, "coefficients", (c.coefficient, np.radians(c.offset)))
        _text(coupler, "independent_coordinate_names", c.coordinate)
        _text(coupler, "dependent_coordinate_name", c.name)
        _text(coupler, "scale_factor", 1.0)
    markers = _set(model, "MarkerSet", "markerset")
    for marker, offset in zip(table.markers, offsets):
        element = ET.SubElement(markers, "Marker", name=marker.name)
        _text(element, "socket_parent_frame", f"/bodyset/{marker.body}")
        _text(element, "location", scale_of[group_of[marker.body]] * np.asarray(marker.placed_position) + offset)
        _text(element, "fixed", "false")
    ET.indent(document, space="\t")
    return '<?xml version="1.0" encoding="UTF-8" ?>\n' + ET.tostring(document, encoding="unicode") + "\n"


def frame_fixed_xyz(rpy_deg: Sequence[float]) -> np.ndarray:
    """OpenSim's frame-fixed x-y-z angles (rad) of the rotation the table's roll-pitch-yaw (deg,
    SDFormat: R = Rz(yaw) Ry(pitch) Rx(roll)) describes."""
    R = Rotation.from_euler("xyz", np.radians(rpy_deg))  # lower case: axes fixed in space, x first
    return R.as_euler("XYZ")  # upper case: axes of the moving frame, x first


# -------------------------------------------------------------------------------------------------
def _body(segment: SegmentSpec, s: float) -> ET.Element:
    body = ET.Element("Body", name=segment.name)
    components = ET.SubElement(body, "components")
    for k, (a, b, r) in enumerate(segment.capsules):
        a, b = s * np.asarray(a, float), s * np.asarray(b, float)
        axis = b - a
        length = float(np.linalg.norm(axis))
        # OpenSim's cylinder runs along its frame's y axis: rotate y onto the capsule's axis.
        rotation, _ = Rotation.align_vectors([axis / length], [[0.0, 1.0, 0.0]])
        _geometry(components, f"capsule_{k}", 0.5 * (a + b), rotation.as_euler("XYZ"), "Cylinder",
                  radius=s * r, half_height=0.5 * length)
        for end, point in (("a", a), ("b", b)):
            _geometry(components, f"capsule_{k}_{end}", point, np.zeros(3), "Sphere", radius=s * r)
    for k, (center, radii) in enumerate(segment.ellipsoids):
        _geometry(components, f"ellipsoid_{k}", s * np.asarray(center), np.zeros(3), "Ellipsoid",
                  radii=s * np.asarray(radii))
    for k, (center, radius) in enumerate(segment.spheres):
        _geometry(components, f"sphere_{k}", s * np.asarray(center), np.zeros(3), "Sphere", radius=s * radius)
    mass, inertia = segment_inertia(segment, s)  # as in the SDFormat file
    _text(body, "mass", mass)
    _text(body, "mass_center", (0.0, 0.0, 0.0))
    _text(body, "inertia", (inertia, inertia, inertia, 0.0, 0.0, 0.0))
    return body


def _geometry(components: ET.Element, name: str, translation, orientation, kind: str, **sizes) -> None:
    frame = ET.SubElement(components, "PhysicalOffsetFrame", name=f"{name}_frame")
    shape = ET.SubElement(ET.SubElement(frame, "attached_geometry"), kind, name=name)
    _text(shape, "socket_frame", "..")
    for key, value in sizes.items():
        _text(shape, key, value)
    appearance = ET.SubElement(shape, "Appearance")
    _text(appearance, "color", (0.9, 0.75, 0.6))
    _text(frame, "socket_parent", "..")
    _text(frame, "translation", translation)
    _text(frame, "orientation", orientation)


def _independent_runs(table: ModelTable, segment: SegmentSpec) -> list[tuple[str, ...]]:
    """The segment's joints in consecutive runs whose axes are independent (one CustomJoint each);
    the root's run is empty (its joint is the floating base)."""
    if segment.parent == "world":
        return [()]
    runs: list[list[str]] = [[]]
    for name in segment.joints:
        axes = [table.joint_axis(j) for j in runs[-1] + [name]]
        if len(axes) > 3 or np.linalg.matrix_rank(np.array(axes), tol=1e-6) < len(axes):
            runs.append([])
        runs[-1].append(name)
    return [tuple(run) for run in runs]


def _massless_body(name: str) -> ET.Element:
    body = ET.Element("Body", name=name)
    mass, inertia = INTERMEDIATE_LINK_INERTIA  # as the SDFormat file's intermediate links
    _text(body, "mass", mass)
    _text(body, "mass_center", (0.0, 0.0, 0.0))
    _text(body, "inertia", (inertia, inertia, inertia, 0.0, 0.0, 0.0))
    return body


def _joint(table: ModelTable, child: str, parent: str, run: tuple[str, ...], location, orientation,
           defaults: Mapping[str, float], locked: set[str]) -> ET.Element:
    root = parent == "world"
    joint = ET.Element("CustomJoint", name=f"{child}_joint")
    _text(joint, "socket_parent_frame", f"{child}_joint_in_parent")
    _text(joint, "socket_child_frame", f"{child}_joint_in_child")
    if root:  # the floating base: yaw, pitch, roll about the moving frame's z, y, x; then x, y, z
        rx, ry, rz, tx, ty, tz = table.floating_base
        rotations = [(rz, _BASIS[2]), (ry, _BASIS[1]), (rx, _BASIS[0])]
        translations = [(tx, _BASIS[0]), (ty, _BASIS[1]), (tz, _BASIS[2])]
    else:
        rotations = [(name, table.joint_axis(name)) for name in run]
        translations = [(None, axis) for axis in _BASIS]
    coordinates = ET.SubElement(joint, "coordinates")
    for name, _ in rotations + translations:
        if name is not None:
            coordinates.append(_coordinate(table, name, defaults.get(name, 0.0), name in locked))
    frames = ET.SubElement(joint, "frames")
    for name, frame_parent, translation, angles in (
            (f"{child}_joint_in_parent", "/ground" if root else f"/bodyset/{parent}", location,
             frame_fixed_xyz(orientation)),
            (f"{child}_joint_in_child", f"/bodyset/{child}", np.zeros(3), np.zeros(3))):
        frame = ET.SubElement(frames, "PhysicalOffsetFrame", name=name)
        _text(frame, "socket_parent", frame_parent)
        _text(frame, "translation", translation)
        _text(frame, "orientation", angles)
    transform = ET.SubElement(joint, "SpatialTransform")
    axes = _completed_basis([axis for _, axis in rotations])
    for k, (name, axis) in enumerate(zip([n for n, _ in rotations] + [None] * 3, axes)):
        _transform_axis(transform, f"rotation{k + 1}", name, axis)
    for k, (name, axis) in enumerate(translations):
        _transform_axis(transform, f"translation{k + 1}", name, axis)
    return joint


def _coordinate(table: ModelTable, name: str, default: float, locked: bool) -> ET.Element:
    coupled = {c.name for c in table.coupled_joints}
    spec = next((c for c in table.coordinates if c.name == name), None)
    if spec is not None and spec.kind == "translation":
        lower, upper = spec.lower, spec.upper
    else:
        lower, upper = np.radians(table.joint_limits_deg(name))
    element = ET.Element("Coordinate", name=name)
    _text(element, "default_value", default)
    _text(element, "range", (lower, upper))
    # a coupled coordinate follows its source through the constraint: clamping it would fight it
    _text(element, "clamped", "false" if name in coupled else "true")
    _text(element, "locked", "true" if locked else "false")
    return element


def _transform_axis(transform: ET.Element, label: str, coordinate: str | None, axis) -> None:
    element = ET.SubElement(transform, "TransformAxis", name=label)
    _text(element, "coordinates", coordinate or "")
    _text(element, "axis", axis)
    if coordinate is not None:
        _text(ET.SubElement(element, "LinearFunction", name="function"), "coefficients", (1.0, 0.0))
    else:
        _text(ET.SubElement(element, "Constant", name="function"), "value", 0.0)


def _completed_basis(axes: Sequence[np.ndarray]) -> list[np.ndarray]:
    """The given (independent) unit axes, then unit axes that make three independent ones."""
    out = [np.asarray(a, float) / np.linalg.norm(a) for a in axes]
    for candidate in _BASIS:
        if len(out) == 3:
            break
        trial = np.array(out + [candidate])
        if np.linalg.matrix_rank(trial, tol=1e-6) == len(trial):
            out.append(candidate)
    return out


def _set(model: ET.Element, kind: str, name: str) -> ET.Element:
    container = ET.SubElement(model, kind, name=name)
    objects = ET.SubElement(container, "objects")
    ET.SubElement(container, "groups")
    return objects


def _text(parent: ET.Element, tag: str, value) -> ET.Element:
    element = ET.SubElement(parent, tag)
    if isinstance(value, str):
        element.text = value
    else:
        element.text = format_numbers(value, significant=12)
    return element
