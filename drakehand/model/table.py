"""The model's parameter table (``arm_hand_parameters.toml``) and its SDFormat rendering.

The table is the single readable source of the arm + hand model: segments, joint axes and limits,
coupling coefficients, scale groups and marker locations, each limit and coefficient with its source.
:func:`ModelTable.to_sdformat` renders it (optionally scaled and with marker offsets) as an SDFormat
file that Drake's ``Parser`` loads; :meth:`ModelTable.mirrored` gives the left arm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from drakehand.base.strict_toml import TableReader, load_toml
from drakehand.model.data_files import parameter_table_path

# Reflection through the sagittal plane (y -> -y) in every body frame.
_MIRROR = np.diag([1.0, -1.0, 1.0])


@dataclass(frozen=True)
class CoordinateSpec:
    """One independent coordinate. Limits in degrees (rotation) or metres (translation)."""

    name: str
    kind: str  # "rotation" | "translation"
    group: str  # e.g. "thorax", "arm", "wrist", "thumb", "index"
    lower: float
    upper: float
    meaning: str
    limits_source: str
    axis: tuple[float, float, float] | None = None  # in the joint frame; None for the thorax
    side: str = ""  # "right" | "left" in the two-arm model; "" when shared or in a one-arm model
    base: str = ""  # the one-arm model's name of a two-arm model's entry ("" = ``name``)


@dataclass(frozen=True)
class CoupledJointSpec:
    """A plant joint whose angle is ``coefficient * coordinate + offset`` (offset in degrees)."""

    name: str
    axis: tuple[float, float, float]
    coordinate: str
    coefficient: float
    offset: float
    meaning: str
    source: str
    side: str = ""
    base: str = ""


@dataclass(frozen=True)
class SegmentSpec:
    """A body, its proximal joint chain and its visual geometry (lengths in m, angles in deg)."""

    name: str
    parent: str
    group: str
    joints: tuple[str, ...]
    location: tuple[float, float, float]
    orientation: tuple[float, float, float]
    mass: float
    capsules: tuple = ()  # ((from xyz), (to xyz), radius)
    ellipsoids: tuple = ()  # ((center xyz), (radii xyz))
    spheres: tuple = ()  # ((center xyz), radius)
    side: str = ""
    base: str = ""


@dataclass(frozen=True)
class MarkerSpec:
    """A virtual marker at ``position`` (m, unscaled) in the frame of ``body``.

    ``placement_offset`` (m, unscaled, the body's frame) is where a detector's keypoint for this
    marker sits from it, and ``spread`` the (3, 3) symmetric square root of that point's spread
    between people (m; None: the fits' priors), both from a keypoint map's ``[placement]``
    (:func:`drakehand.model.keypoint_placement.placed_table`); the fits use ``placed_position``.
    """

    name: str
    body: str
    position: tuple[float, float, float]
    side: str = ""
    base: str = ""
    placement_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    spread: tuple[tuple[float, float, float], ...] | None = None

    @property
    def placed_position(self) -> tuple[float, float, float]:
        """``position + placement_offset`` (m, unscaled): the point the keypoints label."""
        return tuple(float(p + o) for p, o in zip(self.position, self.placement_offset))


@dataclass(frozen=True)
class BilateralSpec:
    """How the two-arm model is made from a one-arm table (``[bilateral]``).

    Attributes:
        shared_segments: segments both arms hang from (the thorax), kept once.
        lateral_markers: markers on shared segments that each side has (e.g. the hip), kept once
            per side, the other side's at the mirror image.
        dropped_markers: the one-arm model's stand-ins for the other side (e.g. ``shoulder_other``
            on the thorax), left out: the other arm's own markers replace them.
        shared_scale_groups: scale groups with one scale for both sides by default (the hand and
            the fingers of one person are alike); the others get one scale per side.
    """

    shared_segments: tuple[str, ...]
    lateral_markers: tuple[str, ...]
    dropped_markers: tuple[str, ...]
    shared_scale_groups: tuple[str, ...]


SIDE_SUFFIX = {"right": "_r", "left": "_l"}  # the two-arm model's names: one-arm name + suffix


@dataclass(frozen=True)
class ModelTable:
    """The whole parameter table. See ``arm_hand_parameters.toml`` for the conventions."""

    name: str
    side: str  # "right" | "left" | "both"
    scale_groups: tuple[str, ...]
    floating_base: tuple[str, ...]  # the root's RpyFloatingJoint: roll, pitch, yaw, x, y, z
    digit_groups: tuple[str, ...]  # coordinate groups of the digits, thumb first
    coordinates: tuple[CoordinateSpec, ...]
    coupled_joints: tuple[CoupledJointSpec, ...]
    segments: tuple[SegmentSpec, ...]
    markers: tuple[MarkerSpec, ...]
    bilateral: BilateralSpec | None = None  # one-arm tables: how to make the two-arm one
    scale_group_sides: tuple[str, ...] = ()  # two-arm tables: per scale group, its side or ""
    scale_group_bases: tuple[str, ...] = ()  # two-arm tables: per scale group, its one-arm name
    source_path: str = field(default="", compare=False)

    # ----------------------------------------------------------------------------------------
    @classmethod
    def from_toml(cls, path: str | Path | None = None) -> "ModelTable":
        """Read and validate a parameter table (default: the shipped one).

        Raises:
            ValueError: naming the file and field of a missing, unknown or ill-typed entry, or an
                inconsistency (unknown parent, joint without a coordinate, duplicate names).
        """
        path = parameter_table_path() if path is None else Path(path)
        root = TableReader(load_toml(path), str(path))
        model = root.table("model")
        table = cls(
            name=model.str("name"),
            side=model.choice("side", ("right", "left")),
            scale_groups=tuple(model.str_list("scale_groups")),
            floating_base=tuple(model.str_list("floating_base")),
            digit_groups=tuple(model.str_list("digit_groups")),
            coordinates=tuple(_read_coordinate(t) for t in root.table_list("coordinates")),
            coupled_joints=tuple(_read_coupled(t) for t in root.table_list("coupled_joints")),
            segments=tuple(_read_segment(t) for t in root.table_list("segments")),
            markers=tuple(_read_marker(t) for t in root.table_list("markers")),
            bilateral=_read_bilateral(root.table("bilateral")) if "bilateral" in root else None,
            source_path=str(path),
        )
        model.finish()
        root.finish()
        table.validate()
        return table

    def validate(self) -> None:
        """Check cross references; raises ValueError naming the table file and the entry."""
        where = self.source_path or "model table"
        _require_unique(where, "coordinates", [c.name for c in self.coordinates])
        _require_unique(where, "coupled_joints", [c.name for c in self.coupled_joints])
        _require_unique(where, "segments", [s.name for s in self.segments])
        _require_unique(where, "markers", [m.name for m in self.markers])
        coordinate_names = {c.name for c in self.coordinates}
        kinds = {c.name: c.kind for c in self.coordinates}
        base = list(self.floating_base)
        if len(base) != 6 or any(n not in coordinate_names for n in base) or [
                kinds[n] for n in base] != ["rotation"] * 3 + ["translation"] * 3:
            raise ValueError(f"{where}: [model].floating_base: expected 6 coordinates (3 rotations, "
                             f"then 3 translations), got {base}")
        unknown = sorted(set(self.digit_groups) - {c.group for c in self.coordinates})
        if unknown:
            raise ValueError(f"{where}: [model].digit_groups: {unknown} are no coordinate's group")
        for c in self.coordinates:
            if (c.axis is None) != (c.name in base):
                raise ValueError(f"{where}: coordinates '{c.name}': expected an axis exactly when "
                                 "the coordinate is not one of [model].floating_base")
        joint_names = {c.name for c in self.coordinates if c.axis is not None}
        joint_names |= {c.name for c in self.coupled_joints}
        for coupled in self.coupled_joints:
            if coupled.coordinate not in coordinate_names:
                raise ValueError(
                    f"{where}: coupled_joints '{coupled.name}'.coordinate: expected one of the "
                    f"coordinates, got '{coupled.coordinate}'"
                )
        seen = {"world"}
        used_joints: list[str] = []
        for segment in self.segments:
            if segment.parent not in seen:
                raise ValueError(
                    f"{where}: segments '{segment.name}'.parent: expected a segment listed before "
                    f"it (or 'world'), got '{segment.parent}'"
                )
            if segment.group not in self.scale_groups:
                raise ValueError(
                    f"{where}: segments '{segment.name}'.group: expected one of "
                    f"{list(self.scale_groups)}, got '{segment.group}'"
                )
            for joint in segment.joints:
                if joint not in joint_names:
                    raise ValueError(
                        f"{where}: segments '{segment.name}'.joints: '{joint}' is neither a "
                        "coordinate with an axis nor a coupled joint"
                    )
            used_joints += list(segment.joints)
            seen.add(segment.name)
        _require_unique(where, "segments[*].joints", used_joints)
        unused = joint_names - set(used_joints)
        if unused:
            raise ValueError(f"{where}: joints not used by any segment: {sorted(unused)}")
        roots = [s.name for s in self.segments if s.parent == "world"]
        if len(roots) != 1 or self.segments[0].parent != "world":
            raise ValueError(f"{where}: expected exactly one root segment, listed first; got {roots}")
        for marker in self.markers:
            if marker.body not in seen:
                raise ValueError(
                    f"{where}: markers '{marker.name}'.body: expected a segment, got '{marker.body}'"
                )
        if self.bilateral is not None:
            b = self.bilateral
            for key, names, known in (
                    ("shared_segments", b.shared_segments, seen),
                    ("lateral_markers", b.lateral_markers, set(self.marker_names)),
                    ("dropped_markers", b.dropped_markers, set(self.marker_names)),
                    ("shared_scale_groups", b.shared_scale_groups, set(self.scale_groups))):
                unknown = sorted(set(names) - known)
                if unknown:
                    raise ValueError(f"{where}: [bilateral].{key}: {unknown} are not in the model")
            if self.segments[0].name not in b.shared_segments:
                raise ValueError(f"{where}: [bilateral].shared_segments: expected the root segment "
                                 f"'{self.segments[0].name}' among them")
            body_of = {m.name: m.body for m in self.markers}
            off = [m for m in b.lateral_markers + b.dropped_markers if body_of[m] not in b.shared_segments]
            if off:
                raise ValueError(f"{where}: [bilateral]: markers {off} are not on a shared segment")

    # ----------------------------------------------------------------------------------------
    @property
    def coordinate_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.coordinates)

    @property
    def marker_names(self) -> tuple[str, ...]:
        return tuple(m.name for m in self.markers)

    @property
    def distal_coordinates(self) -> tuple[str, ...]:
        """The last coordinate joint of each chain that ends in a leaf segment (DIP, thumb IP):
        a joint whose rotation trades against the offsets of the markers on its segment."""
        parents = {s.parent for s in self.segments}
        own = {c.name for c in self.coordinates if c.axis is not None}
        out = []
        for segment in self.segments:
            if segment.name not in parents and segment.joints and segment.joints[-1] in own:
                out.append(segment.joints[-1])
        return tuple(out)

    @property
    def sides(self) -> tuple[str, ...]:
        """The arms this table models: ("right",), ("left",) or ("right", "left")."""
        return ("right", "left") if self.side == "both" else (self.side,)

    def scale_group_base(self, group: str) -> str:
        """The one-arm name of a scale group (``upper_arm_r`` -> ``upper_arm``; itself in a one-arm
        table)."""
        if not self.scale_group_bases:
            return group
        return self.scale_group_bases[self.scale_groups.index(group)]

    def segment(self, name: str) -> SegmentSpec:
        for segment in self.segments:
            if segment.name == name:
                return segment
        raise KeyError(f"no segment named '{name}' in {self.source_path or 'the model table'}")

    def joint_axis(self, joint: str) -> np.ndarray:
        """Unit axis (3,) of a coordinate or coupled joint, in its joint frame."""
        for c in self.coordinates:
            if c.name == joint and c.axis is not None:
                return _unit(c.axis)
        for c in self.coupled_joints:
            if c.name == joint:
                return _unit(c.axis)
        raise KeyError(f"no joint named '{joint}'")

    def joint_limits_deg(self, joint: str) -> tuple[float, float]:
        """Limits (deg) of a coordinate joint, or those implied for a coupled joint."""
        coordinates = {c.name: c for c in self.coordinates}
        if joint in coordinates:
            return coordinates[joint].lower, coordinates[joint].upper
        for c in self.coupled_joints:
            if c.name == joint:
                source = coordinates[c.coordinate]
                ends = sorted(c.coefficient * v + c.offset for v in (source.lower, source.upper))
                return ends[0], ends[1]
        raise KeyError(f"no joint named '{joint}'")

    # ----------------------------------------------------------------------------------------
    def mirrored(self) -> "ModelTable":
        """The other arm: geometry reflected through the sagittal plane (y -> -y), frames kept
        right-handed, axes reflected as pseudovectors so every sign keeps its anatomical meaning."""

        def point(p):
            return tuple(float(v) for v in _MIRROR @ np.asarray(p, float))

        def axis(a):
            return None if a is None else tuple(float(v) for v in -_MIRROR @ np.asarray(a, float))

        def rpy(o):
            return (-o[0], o[1], -o[2])

        segments = tuple(
            replace(
                s,
                location=point(s.location),
                orientation=rpy(s.orientation),
                capsules=tuple((point(a), point(b), r) for a, b, r in s.capsules),
                ellipsoids=tuple((point(c), tuple(r)) for c, r in s.ellipsoids),
                spheres=tuple((point(c), r) for c, r in s.spheres),
            )
            for s in self.segments
        )
        if self.side == "both":
            raise ValueError("mirrored: the two-arm model is its own mirror image")
        return replace(
            self,
            side="left" if self.side == "right" else "right",
            coordinates=tuple(replace(c, axis=axis(c.axis)) for c in self.coordinates),
            coupled_joints=tuple(replace(c, axis=axis(c.axis)) for c in self.coupled_joints),
            segments=segments,
            markers=tuple(replace(m, position=point(m.position), placement_offset=point(m.placement_offset),
                                  spread=None if m.spread is None else tuple(
                                      tuple(float(v) for v in row) for row in _MIRROR @ np.asarray(m.spread) @ _MIRROR))
                          for m in self.markers),
        )

    def bilateral_table(self, shared_scale_groups: Sequence[str] | None = None) -> "ModelTable":
        """The two-arm model: both arms (this table and its mirror image) on one thorax.

        The shared segments (``[bilateral].shared_segments``: the thorax) and their markers are kept
        once, with the floating base; every other segment, joint, coordinate, coordinate group and
        marker exists once per side, named ``<one-arm name>_r`` / ``_l`` (see :data:`SIDE_SUFFIX`)
        and carrying its ``side`` and one-arm name (``base``). Limits and couplings are the one-arm
        model's, mirrored as in :meth:`mirrored`.

        Args:
            shared_scale_groups: scale groups with one scale for both sides (default
                ``[bilateral].shared_scale_groups``: hand and fingers); ``()`` for one per side.
                Groups of the shared segments are always shared.

        Raises:
            ValueError: if the table has no ``[bilateral]`` section or is already two-armed.
        """
        where = self.source_path or "model table"
        if self.side == "both":
            raise ValueError(f"{where}: the table is already two-armed")
        if self.bilateral is None:
            raise ValueError(f"{where}: [bilateral]: expected the section that says how both arms "
                             "share the thorax (shared_segments, lateral_markers, dropped_markers, "
                             "shared_scale_groups)")
        spec = self.bilateral
        shared_groups = set(spec.shared_scale_groups if shared_scale_groups is None else shared_scale_groups)
        unknown = sorted(shared_groups - set(self.scale_groups))
        if unknown:
            raise ValueError(f"shared_scale_groups: {unknown} are not scale groups of {list(self.scale_groups)}")
        by_side = {"right": self if self.side == "right" else self.mirrored()}
        by_side["left"] = by_side["right"].mirrored()
        shared_segments = set(spec.shared_segments)
        shared_groups |= {s.group for s in self.segments if s.name in shared_segments}
        lateral_groups = {s.group for s in self.segments if s.name not in shared_segments} - shared_groups
        shared_joints = {j for s in self.segments if s.name in shared_segments for j in s.joints}
        shared_coordinates = set(self.floating_base) | shared_joints

        def renamed(name: str, side: str, shared: set) -> str:
            return name if name in shared else name + SIDE_SUFFIX[side]

        def group(name: str, side: str) -> str:
            return name + SIDE_SUFFIX[side] if name in lateral_groups else name

        def take(out: list, item, side: str, shared: bool, **renamed) -> None:
            """A shared entry once (the right side's), any other once per side, renamed."""
            if not shared:
                out.append(replace(item, name=item.name + SIDE_SUFFIX[side], side=side, base=item.name,
                                   **renamed))
            elif side == "right":
                out.append(item)

        scale_groups, group_sides, group_bases = [], [], []
        coordinates, coupled, segments, markers = [], [], [], []
        for side, table in by_side.items():
            for g in table.scale_groups:
                if group(g, side) not in scale_groups:
                    scale_groups.append(group(g, side))
                    group_sides.append(side if g in lateral_groups else "")
                    group_bases.append(g)
            for c in table.coordinates:
                take(coordinates, c, side, c.name in shared_coordinates, group=c.group + SIDE_SUFFIX[side])
            for c in table.coupled_joints:
                take(coupled, c, side, c.name in shared_joints,
                     coordinate=renamed(c.coordinate, side, shared_coordinates))
            for s in table.segments:
                take(segments, s, side, s.name in shared_segments,
                     parent=renamed(s.parent, side, shared_segments | {"world"}), group=group(s.group, side),
                     joints=tuple(renamed(j, side, shared_joints) for j in s.joints))
            for m in table.markers:
                if m.name not in spec.dropped_markers:
                    take(markers, m, side, m.body in shared_segments and m.name not in spec.lateral_markers,
                         body=renamed(m.body, side, shared_segments))
        mirror_of_shared = {s.name: s for s in by_side["left"].segments if s.name in shared_segments}
        for s in segments:
            if s.name in shared_segments and mirror_of_shared[s.name] != s:
                raise ValueError(f"{where}: [bilateral].shared_segments: '{s.name}' is not symmetric "
                                 "about the sagittal plane (its mirror image differs)")
        table = replace(
            self, side="both", scale_groups=tuple(scale_groups),
            digit_groups=tuple(g + SIDE_SUFFIX[side] for side in by_side for g in self.digit_groups),
            coordinates=tuple(coordinates), coupled_joints=tuple(coupled), segments=tuple(segments),
            markers=tuple(markers), bilateral=None, scale_group_sides=tuple(group_sides),
            scale_group_bases=tuple(group_bases))
        table.validate()
        return table

    # ----------------------------------------------------------------------------------------
    def to_sdformat(
        self,
        *,
        scales: Mapping[str, float] | Sequence[float] | None = None,
        marker_offsets: np.ndarray | None = None,
        model_name: str | None = None,
        color: Sequence[float] | None = None,
    ) -> str:
        """Render the model as SDFormat 1.9 text.

        Args:
            scales: isotropic scale per group (mapping or sequence in ``scale_groups`` order);
                default all 1. Scales joint locations, marker positions, geometry; mass by s^3.
            marker_offsets: (n_markers, 3) m, added to the scaled marker positions in their body.
            model_name: the SDF model name (default ``<name>_<side>``).
            color: RGBA for every visual (default: a colour per scale group).
        """
        scale_of = scale_map(self.scale_groups, scales)
        offsets = np.zeros((len(self.markers), 3))
        if marker_offsets is not None:
            offsets = np.asarray(marker_offsets, float)
            if offsets.shape != (len(self.markers), 3):
                raise ValueError(
                    f"marker_offsets: expected shape ({len(self.markers)}, 3), got {offsets.shape}"
                )
        group_of = {s.name: s.group for s in self.segments}
        lines = [
            '<?xml version="1.0"?>',
            "<!-- Generated from arm_hand_parameters.toml by tools/generate_model.py: do not edit. -->",
            '<sdf version="1.9">',
            f'  <model name="{model_name or f"{self.name}_{self.side}"}">',
        ]
        rgba = None if color is None else format_numbers(color)
        for segment in self.segments:
            lines += _segment_sdf(self, segment, scale_of, group_of,
                                  rgba or _COLORS[self.scale_group_base(segment.group)])
        for marker, offset in zip(self.markers, offsets):
            s = scale_of[group_of[marker.body]]
            p = s * np.asarray(marker.placed_position) + offset
            lines.append(
                f'    <frame name="marker_{marker.name}" attached_to="{marker.body}">'
                f'<pose relative_to="{marker.body}">{format_numbers(p)} 0 0 0</pose></frame>'
            )
        lines += ["  </model>", "</sdf>", ""]
        return "\n".join(lines)


# -------------------------------------------------------------------------------------------------
# Reading
# -------------------------------------------------------------------------------------------------
def _read_coordinate(t: TableReader) -> CoordinateSpec:
    spec = CoordinateSpec(
        name=t.str("name"),
        kind=t.choice("kind", ("rotation", "translation")),
        group=t.str("group"),
        lower=t.float("lower"),
        upper=t.float("upper"),
        meaning=t.str("meaning"),
        limits_source=t.str("limits_source"),
        axis=t.vector("axis", 3, required=False),
    )
    t.finish()
    if not spec.lower < spec.upper:
        raise ValueError(f"{t.where}: expected lower < upper, got {spec.lower} >= {spec.upper}")
    return spec


def _read_coupled(t: TableReader) -> CoupledJointSpec:
    spec = CoupledJointSpec(
        name=t.str("name"),
        axis=t.vector("axis", 3),
        coordinate=t.str("coordinate"),
        coefficient=t.float("coefficient"),
        offset=t.float("offset"),
        meaning=t.str("meaning"),
        source=t.str("source"),
    )
    t.finish()
    return spec


def _read_segment(t: TableReader) -> SegmentSpec:
    spec = SegmentSpec(
        name=t.str("name"),
        parent=t.str("parent"),
        group=t.str("group"),
        joints=tuple(t.str_list("joints")),
        location=t.vector("location", 3),
        orientation=t.vector("orientation", 3),
        mass=t.float("mass"),
        capsules=tuple(
            (tuple(map(float, a)), tuple(map(float, b)), float(r))
            for a, b, r in t.raw("capsules", default=[])
        ),
        ellipsoids=tuple(
            (tuple(map(float, c)), tuple(map(float, r))) for c, r in t.raw("ellipsoids", default=[])
        ),
        spheres=tuple((tuple(map(float, c)), float(r)) for c, r in t.raw("spheres", default=[])),
    )
    t.finish()
    return spec


def _read_marker(t: TableReader) -> MarkerSpec:
    spec = MarkerSpec(name=t.str("name"), body=t.str("body"), position=t.vector("position", 3))
    t.finish()
    return spec


def _read_bilateral(t: TableReader) -> BilateralSpec:
    spec = BilateralSpec(
        shared_segments=tuple(t.str_list("shared_segments")),
        lateral_markers=tuple(t.str_list("lateral_markers")),
        dropped_markers=tuple(t.str_list("dropped_markers")),
        shared_scale_groups=tuple(t.str_list("shared_scale_groups")),
    )
    t.finish()
    return spec


def _require_unique(where: str, field_name: str, names: list[str]) -> None:
    seen: set[str] = set()
    for name in names:
        if name in seen:
            raise ValueError(f"{where}: {field_name}: duplicate name '{name}'")
        seen.add(name)


# -------------------------------------------------------------------------------------------------
# Rendering
# -------------------------------------------------------------------------------------------------
_COLORS = {
    "thorax": "0.55 0.6 0.7 1",
    "shoulder_girdle": "0.6 0.65 0.75 1",
    "upper_arm": "0.85 0.62 0.45 1",
    "forearm": "0.9 0.7 0.5 1",
    "hand": "0.95 0.78 0.6 1",
    "fingers": "0.97 0.84 0.68 1",
}


# (mass kg, principal moment kg m^2) of the massless links between a segment's joints
INTERMEDIATE_LINK_INERTIA = (1e-6, 1e-12)


def segment_inertia(segment: SegmentSpec, s: float) -> tuple[float, float]:
    """The mass (kg: the table's, scaled by s^3) and principal moment of inertia (kg m^2) every
    rendering gives a segment at scale ``s``: a small sphere's, a placeholder, not anthropometry."""
    mass = segment.mass * s**3
    return mass, 0.4 * mass * (0.02 * s) ** 2


def scale_map(groups: Sequence[str], scales) -> dict[str, float]:
    """Scale per group name from a mapping (missing groups 1) or a sequence in ``groups`` order."""
    if scales is None:
        return {g: 1.0 for g in groups}
    if isinstance(scales, Mapping):
        unknown = set(scales) - set(groups)
        if unknown:
            raise ValueError(f"scales: unknown groups {sorted(unknown)}; expected {list(groups)}")
        return {g: float(scales.get(g, 1.0)) for g in groups}
    values = np.asarray(scales, float)
    if values.shape != (len(groups),):
        raise ValueError(f"scales: expected shape ({len(groups)},), got {values.shape}")
    return dict(zip(groups, map(float, values)))


def _segment_sdf(table: ModelTable, segment: SegmentSpec, scale_of, group_of, rgba: str) -> list[str]:
    s = scale_of[segment.group]
    parent_scale = scale_of.get(group_of.get(segment.parent, ""), 1.0)
    location = parent_scale * np.asarray(segment.location)
    # Chain: parent -> joint_0 -> link_0 -> ... -> joint_{n-1} -> segment link.
    link_names = [f"{segment.name}__{j}" for j in segment.joints[:-1]] + [segment.name]
    out: list[str] = []
    for k, link in enumerate(link_names):
        is_segment = link == segment.name
        if k == 0:
            relative_to = "__model__" if segment.parent == "world" else segment.parent
            pose = f"{format_numbers(location)} {format_numbers(np.radians(segment.orientation))}"
        else:
            relative_to, pose = link_names[k - 1], "0 0 0 0 0 0"
        out.append(f'    <link name="{link}">')
        out.append(f'      <pose relative_to="{relative_to}">{pose}</pose>')
        mass, inertia = segment_inertia(segment, s) if is_segment else INTERMEDIATE_LINK_INERTIA
        out.append(
            f"      <inertial><mass>{format_numbers([mass])}</mass><inertia><ixx>{format_numbers([inertia])}</ixx>"
            f"<iyy>{format_numbers([inertia])}</iyy><izz>{format_numbers([inertia])}</izz>"
            "<ixy>0</ixy><ixz>0</ixz><iyz>0</iyz></inertia></inertial>"
        )
        if is_segment:
            out += _visuals_sdf(segment, s, rgba)
        out.append("    </link>")
    for k, joint in enumerate(segment.joints):
        parent = segment.parent if k == 0 else link_names[k - 1]
        lower, upper = np.radians(table.joint_limits_deg(joint))
        out.append(f'    <joint name="{joint}" type="revolute">')
        out.append(f"      <parent>{parent}</parent><child>{link_names[k]}</child>")
        out.append(
            f"      <axis><xyz>{format_numbers(table.joint_axis(joint))}</xyz>"
            f"<limit><lower>{format_numbers([lower])}</lower><upper>{format_numbers([upper])}</upper></limit></axis>"
        )
        out.append("    </joint>")
    return out


def _visuals_sdf(segment: SegmentSpec, s: float, color: str) -> list[str]:
    out: list[str] = []
    material = f"<material><diffuse>{color}</diffuse></material>"
    for i, (a, b, r) in enumerate(segment.capsules):
        a, b = s * np.asarray(a), s * np.asarray(b)
        center, rpy, length = _capsule_pose(a, b)
        out.append(
            f'      <visual name="capsule_{i}"><pose>{format_numbers(center)} {format_numbers(rpy)}</pose><geometry>'
            f"<capsule><radius>{format_numbers([s * r])}</radius><length>{format_numbers([length])}</length></capsule>"
            f"</geometry>{material}</visual>"
        )
    for i, (c, radii) in enumerate(segment.ellipsoids):
        out.append(
            f'      <visual name="ellipsoid_{i}"><pose>{format_numbers(s * np.asarray(c))} 0 0 0</pose>'
            f"<geometry><ellipsoid><radii>{format_numbers(s * np.asarray(radii))}</radii></ellipsoid>"
            f"</geometry>{material}</visual>"
        )
    for i, (c, r) in enumerate(segment.spheres):
        out.append(
            f'      <visual name="sphere_{i}"><pose>{format_numbers(s * np.asarray(c))} 0 0 0</pose>'
            f"<geometry><sphere><radius>{format_numbers([s * r])}</radius></sphere></geometry>"
            f"{material}</visual>"
        )
    return out


def _capsule_pose(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Centre, roll-pitch-yaw (rad) and cylinder length of a capsule whose axis runs a -> b."""
    d = b - a
    length = float(np.linalg.norm(d))
    z = d / length
    # Rotation taking +z onto z: R = Rz(yaw) Ry(pitch), so R @ ez = (cos y sin p, sin y sin p, cos p).
    pitch = math.acos(max(-1.0, min(1.0, z[2])))
    yaw = math.atan2(z[1], z[0]) if abs(math.sin(pitch)) > 1e-12 else 0.0
    return 0.5 * (a + b), np.array([0.0, pitch, yaw]), length


def _unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def format_numbers(values, significant: int = 9) -> str:
    """Deterministic number formatting for the generated files: ``significant`` digits (so the
    last bits of a computed value, which differ from machine to machine, do not show), no '-0'."""
    out = []
    for v in np.asarray(values, float).ravel():
        text = f"{v:.{significant}g}"
        out.append("0" if text in ("-0", "0", "-0.0") else text)
    return " ".join(out)
