"""The arm + hand model as a Drake ``MultibodyPlant``: coordinates, coupling, scaling, markers.

Two views of one model, kept exactly equal (tested):

- the Drake plant, loaded from the generated SDFormat file, with the thorax on an
  ``RpyFloatingJoint``. Scales and marker offsets are Context parameters: every joint's parent frame
  and every marker frame is a ``FixedOffsetFrame`` whose pose is set with ``SetPoseInParentFrame``,
  so any Drake algorithm (``InverseKinematics``, ``CalcPointsPositions``, Meshcat) sees the scaled
  model without a rebuild;
- a batched evaluator of the same kinematic tree (:meth:`ArmHandModel.marker_kinematics`), which
  reads the tree from the plant once and evaluates marker positions and their exact Jacobians with
  respect to coordinates, scales and offsets for many frames in a few vectorised numpy calls. This is
  the hot path of every fit.

Definitions. Coordinates ``q`` (n_coordinates,) map to plant positions ``A @ q + b``. A scale
``s_g`` multiplies the location of every joint whose parent body is in group ``g`` and the position
of every marker on a body of group ``g``. A marker offset ``d_m`` (m, in the marker's body frame) is added after
scaling: ``p_BM = s_g(B) * p0_BM + d_m``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import FixedOffsetFrame, RpyFloatingJoint

from drakehand.base.keypoint_maps import KeypointPlacement
from drakehand.base.options import check_choice
from drakehand.model import _kinematics_kernel
from drakehand.model.coupling import coordinate_limits, own_position, plant_coupling, rpy_angular_basis
from drakehand.model.data_files import ModelVariant
from drakehand.model.data_files import sdf_path as shipped_sdf_path
from drakehand.model.joint_tree import read_joint_tree
from drakehand.model.keypoint_placement import placed_table
from drakehand.model.table import SIDE_SUFFIX, ModelTable
from drakehand.workspace import scratch

MARKER_FRAME_PREFIX = "marker_"


@dataclass(frozen=True)
class MarkerKinematics:
    """Marker positions and their Jacobians for a batch of frames (world frame, metres).

    Attributes:
        marker_names: (M,) labels of the second axis.
        positions: (F, M, 3) p_WM.
        d_coordinates: (F, M, 3, n_coordinates) d p_WM / d q (m/rad, or m/m for translations),
            a tuple of (F, M_g, 3, n_g) with ``jacobian_groups``, or None.
        d_scales: (F, M, 3, n_scale_groups) d p_WM / d s (m per unit scale), or None.
        d_offsets: (F, M, 3, 3) d p_WM / d d_M = R_WB of the marker's body; marker m depends only
            on its own offset, so this block diagonal is the whole Jacobian. None if not computed.
    """

    marker_names: tuple[str, ...]
    positions: np.ndarray
    d_coordinates: np.ndarray | tuple | None = None
    d_scales: np.ndarray | None = None
    d_offsets: np.ndarray | None = None

    def d_offsets_dense(self) -> np.ndarray:
        """(F, M, 3, M*3): the offset Jacobian with the block-diagonal zeros written out."""
        if self.d_offsets is None:
            raise ValueError("d_offsets was not computed (with_jacobians=False)")
        F, M = self.positions.shape[:2]
        dense = np.zeros((F, M, 3, M, 3))
        dense[:, np.arange(M), :, np.arange(M), :] = self.d_offsets.transpose(1, 0, 2, 3)
        return dense.reshape(F, M, 3, M * 3)


class ArmHandModel:
    """The plant, its coordinates, limits, coupling, scale groups and markers.

    Build with :func:`load_model`. Attributes are read-only views of the loaded model. The model
    says what its coordinates are (groups, translations, the floating base, distal joints) and how
    many there are; no other module hard-codes sizes or tests coordinate names.
    """

    def __init__(self, table: ModelTable, sdf_path: str | Path):
        self.table = table
        self.sdf_path = Path(sdf_path)
        plant = MultibodyPlant(time_step=0.0)
        (self.model_instance,) = Parser(plant).AddModels(str(self.sdf_path))
        root = plant.GetBodyByName(table.segments[0].name, self.model_instance)
        # The root segment floats on an RpyFloatingJoint named after it.
        self.floating_joint_name = table.segments[0].name
        thorax_joint = plant.AddJoint(
            RpyFloatingJoint(self.floating_joint_name, plant.world_frame(), root.body_frame())
        )
        coordinate_of = {c.name: c for c in table.coordinates}
        lower = [coordinate_of[n].lower for n in table.floating_base]
        upper = [coordinate_of[n].upper for n in table.floating_base]
        thorax_joint.set_position_limits(
            np.r_[np.radians(lower[:3]), lower[3:]], np.r_[np.radians(upper[:3]), upper[3:]]
        )
        # World-fixed frames whose poses (Context parameters) hold 3D targets of the markers, so
        # Drake costs such as InverseKinematics.AddPositionCost can follow new targets per frame.
        self.target_frames = tuple(
            plant.AddFrame(FixedOffsetFrame(f"target_{m.name}", plant.world_frame(), RigidTransform()))
            for m in table.markers
        )
        plant.Finalize()
        self.plant = plant
        self.coordinate_names: tuple[str, ...] = table.coordinate_names
        self.scale_group_names: tuple[str, ...] = table.scale_groups
        self.marker_names: tuple[str, ...] = table.marker_names
        self.lower_limits, self.upper_limits = coordinate_limits(table)
        self.coupling_matrix, self.coupling_offset = plant_coupling(table, plant, self.model_instance,
                                                               self.floating_joint_name)
        # For each coordinate, the plant position that equals it (its own joint), (n_coordinates,).
        self.coordinate_position_index = np.array(
            [own_position(plant, self.model_instance, table, self.floating_joint_name, n)
             for n in self.coordinate_names])
        self.is_translation = np.array([c.kind == "translation" for c in table.coordinates])
        self.is_translation.setflags(write=False)
        groups: dict[str, list[str]] = {}
        for c in table.coordinates:
            groups.setdefault(c.group, []).append(c.name)
        self.coordinate_groups: dict[str, tuple[str, ...]] = {g: tuple(n) for g, n in groups.items()}
        self.coordinate_group_of: tuple[str, ...] = tuple(c.group for c in table.coordinates)
        self.distal_coordinates: tuple[str, ...] = table.distal_coordinates
        self.digit_groups: tuple[str, ...] = table.digit_groups
        base = self.coordinate_index(list(table.floating_base))
        self.base_rotation_index, self.base_translation_index = base[:3], base[3:]
        self.base_group = table.coordinates[int(base[0])].group
        self.marker_frames = tuple(
            plant.GetFrameByName(MARKER_FRAME_PREFIX + m.name, self.model_instance)
            for m in table.markers
        )
        # Which arm each entry belongs to ("" for the shared thorax) and its one-arm name: the
        # two-arm model says so per entry; in a one-arm model everything off the root is its side.
        root = table.segments[0].name
        one_arm = table.side != "both"
        self.segment_sides: tuple[str, ...] = tuple(
            ("" if s.name == root else table.side) if one_arm else s.side for s in table.segments)
        segment_side = dict(zip((s.name for s in table.segments), self.segment_sides))
        self.sides: tuple[str, ...] = table.sides
        self.coordinate_sides: tuple[str, ...] = tuple(
            "" if c.group == self.base_group else (table.side if one_arm else c.side)
            for c in table.coordinates)
        self.coordinate_base_names: tuple[str, ...] = tuple(c.base or c.name for c in table.coordinates)
        self.marker_sides: tuple[str, ...] = tuple(segment_side[m.body] if one_arm else m.side
                                                   for m in table.markers)
        self.marker_base_names: tuple[str, ...] = tuple(m.base or m.name for m in table.markers)
        self.scale_group_sides: tuple[str, ...] = table.scale_group_sides or tuple(
            "" if all(s.name == root for s in table.segments if s.group == g) else table.side
            for g in table.scale_groups)
        self.scale_group_base_names: tuple[str, ...] = tuple(
            table.scale_group_base(g) for g in table.scale_groups)
        self._compile_tree()

    # ------------------------------------------------------------------------------------------
    @property
    def n_coordinates(self) -> int:
        return len(self.coordinate_names)

    @property
    def n_markers(self) -> int:
        return len(self.marker_names)

    @property
    def n_scale_groups(self) -> int:
        return len(self.scale_group_names)

    def coordinates_in(self, *groups: str) -> np.ndarray:
        """Indices of the coordinates of the named groups (see ``coordinate_groups``), in model
        order."""
        unknown = [g for g in groups if g not in self.coordinate_groups]
        if unknown:
            raise ValueError(f"unknown coordinate group(s) {unknown}; expected some of "
                             f"{list(self.coordinate_groups)}")
        return np.array([i for i, g in enumerate(self.coordinate_group_of) if g in groups], int)

    @property
    def coordinate_units(self) -> tuple[str, ...]:
        """(n_coordinates,) the unit of each coordinate in tables and files: "deg" or "m"."""
        return tuple("m" if t else "deg" for t in self.is_translation)

    def to_display_units(self, q: np.ndarray) -> np.ndarray:
        """(..., n_coordinates) coordinates with rotations in degrees (translations stay in m)."""
        q = np.array(self._check_coordinates(q), float)
        q[..., ~self.is_translation] = np.degrees(q[..., ~self.is_translation])
        return q

    @property
    def side(self) -> str:
        """"right", "left", or "both" (the two-arm model); see :attr:`sides`."""
        return self.table.side

    def marker_name(self, side: str, base: str) -> str:
        """The model's marker that is one-arm marker ``base`` (e.g. "wrist") on ``side``; shared
        thorax markers ("sternum") are found from either side.

        Raises:
            ValueError: if the model has no such marker on that side.
        """
        return self._name_on_side(self.marker_names, self.marker_sides, self.marker_base_names,
                                  side, base, "marker")

    def find_marker(self, side: str, base: str) -> str | None:
        """:meth:`marker_name`, or None where the model has no such marker on that side."""
        try:
            return self.marker_name(side, base)
        except ValueError:
            return None

    def coordinate_name(self, side: str, base: str) -> str:
        """The model's coordinate that is one-arm coordinate ``base`` (e.g. "elbow_flexion") on
        ``side``; thorax coordinates are found from either side."""
        return self._name_on_side(self.coordinate_names, self.coordinate_sides,
                                  self.coordinate_base_names, side, base, "coordinate")

    def segment_name(self, side: str, base: str) -> str:
        """The model's segment (a plant body) that is one-arm segment ``base`` (e.g. "hand") on
        ``side``; the shared thorax from either side."""
        segments = self.table.segments
        return self._name_on_side([s.name for s in segments], self.segment_sides,
                                  [s.base or s.name for s in segments], side, base, "segment")

    def scale_group_name(self, side: str, base: str) -> str:
        """The model's scale group that is one-arm group ``base`` (e.g. "forearm") on ``side``
        (shared groups such as "hand" in the two-arm model from either side)."""
        return self._name_on_side(self.scale_group_names, self.scale_group_sides,
                                  self.scale_group_base_names, side, base, "scale group")

    def side_groups(self, side: str, groups: Sequence[str]) -> tuple[str, ...]:
        """The coordinate groups of ``side`` that are the one-arm groups ``groups`` (e.g. "arm",
        "wrist" -> "arm_r", "wrist_r"); the base group stays itself."""
        out = []
        for base in groups:
            found = {self.coordinate_group_of[i] for i in range(self.n_coordinates)
                     if self.coordinate_sides[i] in (side, "") and _one_arm_group(self.table, i) == base}
            if not found:
                raise ValueError(f"no coordinate group '{base}' on the {side} side; expected some "
                                 f"of {sorted({_one_arm_group(self.table, i) for i in range(self.n_coordinates)})}")
            out += sorted(found)
        return tuple(out)

    @staticmethod
    def _name_on_side(names, sides, bases, side: str, base: str, kind: str) -> str:
        for name, s, b in zip(names, sides, bases):
            if b == base and s in (side, ""):
                return name
        raise ValueError(f"no {kind} '{base}' on the {side} side of the model")

    def coordinate_index(self, names: str | Sequence[str]) -> np.ndarray | int:
        """Index of one coordinate name, or an array of indices for a sequence of names."""
        return _indices(self.coordinate_names, names, "coordinate")

    def marker_index(self, names: str | Sequence[str]) -> np.ndarray | int:
        return _indices(self.marker_names, names, "marker")

    def default_scales(self) -> np.ndarray:
        return np.ones(len(self.scale_group_names))

    def default_offsets(self) -> np.ndarray:
        return np.zeros((self.n_markers, 3))

    def neutral_coordinates(self) -> np.ndarray:
        """(n_coordinates,) all coordinates zero, clipped into their limits (e.g. shoulder_elv >=
        0)."""
        return np.clip(np.zeros(self.n_coordinates), self.lower_limits, self.upper_limits)

    # ------------------------------------------------------------------------------------------
    def plant_positions_from_coordinates(self, q: np.ndarray) -> np.ndarray:
        """(..., n_coordinates) -> (..., n_plant_positions) plant positions ``A @ q + b``."""
        q = self._check_coordinates(q)
        return q @ self.coupling_matrix.T + self.coupling_offset

    def coordinates_from_plant_positions(self, positions: np.ndarray) -> np.ndarray:
        """(..., n_plant_positions) -> (..., n_coordinates): reads each coordinate's own joint.

        Raises:
            ValueError: if the shape is wrong or coupled joints disagree with the coordinates
                by more than 1e-9 (the positions are not of the form ``A @ q + b``).
        """
        positions = np.asarray(positions, float)
        n = self.plant.num_positions()
        if positions.shape[-1:] != (n,):
            raise ValueError(f"positions: expected shape (..., {n}), got {positions.shape}")
        q = positions[..., self.coordinate_position_index] - self.coupling_offset[
            self.coordinate_position_index]
        if np.max(np.abs(self.plant_positions_from_coordinates(q) - positions), initial=0) > 1e-9:
            raise ValueError("positions: coupled joints disagree with A @ q + b")
        return q

    # ------------------------------------------------------------------------------------------
    def set_scales_and_offsets(self, context, scales: np.ndarray, offsets: np.ndarray) -> None:
        """Write scales (n_scale_groups,) and marker offsets (n_markers, 3) m into a plant
        Context's frame parameters."""
        scales, offsets = self._check_parameters(scales, offsets)
        for joint in self._joints:
            frame = joint.frame_on_parent
            if joint.group < 0 or not isinstance(frame, FixedOffsetFrame):
                continue
            frame.SetPoseInParentFrame(
                context, RigidTransform(RotationMatrix(joint.R_PF), scales[joint.group] * joint.p_PF)
            )
        p_BM = scales[self._marker_group][:, None] * self._marker_p0 + offsets
        for frame, R_BM, p in zip(self.marker_frames, self._marker_R0, p_BM):
            frame.SetPoseInParentFrame(context, RigidTransform(RotationMatrix(R_BM), p))

    def set_targets(self, context, targets_W: np.ndarray) -> None:
        """Place the world-fixed target frames at (n_markers, 3) points (m; NaN rows skipped)."""
        targets_W = np.asarray(targets_W, float)
        if targets_W.shape != (self.n_markers, 3):
            raise ValueError(f"targets_W: expected shape ({self.n_markers}, 3), got {targets_W.shape}")
        for frame, p in zip(self.target_frames, targets_W):
            if np.all(np.isfinite(p)):
                frame.SetPoseInParentFrame(context, RigidTransform(p))

    def create_context(self, q=None, scales=None, offsets=None):
        """A plant Context posed at coordinates ``q`` (n_coordinates,) with scales and offsets."""
        context = self.plant.CreateDefaultContext()
        self.set_scales_and_offsets(
            context,
            self.default_scales() if scales is None else scales,
            self.default_offsets() if offsets is None else offsets,
        )
        q = self.neutral_coordinates() if q is None else q
        self.plant.SetPositions(context, self.plant_positions_from_coordinates(q))
        return context

    # ------------------------------------------------------------------------------------------
    def marker_kinematics(
        self,
        q: np.ndarray,
        scales: np.ndarray | None = None,
        offsets: np.ndarray | None = None,
        *,
        markers: Sequence[str] | None = None,
        with_jacobians: bool = True,
        jacobian_groups: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
        parameter_jacobians: bool = True,
        workspace: dict | None = None,
    ) -> MarkerKinematics:
        """Marker positions (and Jacobians) for a batch of frames.

        Args:
            q: (F, n_coordinates) or (n_coordinates,) coordinates (rad, m).
            scales: (n_scale_groups,) scale factors, default ones.
            offsets: (n_markers, 3) marker offsets (m), default zeros; rows follow
                ``self.marker_names`` whatever ``markers`` selects.
            markers: names of the markers to evaluate (default all, in model order).
            with_jacobians: also compute d/dq, d/ds and d/d offsets.
            jacobian_groups: d/dq only of these (rows into the selected markers, sorted coordinate
                columns) pairs, as a tuple of (F, rows, 3, columns) arrays (e.g. each side's
                markers on the coordinates that move them) instead of the dense array.
            parameter_jacobians: with the Jacobians, also d/ds and d/d offsets (else only d/dq).
            workspace: the Jacobians are made in this dict's arrays of an earlier call
                (``drakehand.workspace``): the result's arrays are valid until its next use.

        Returns:
            MarkerKinematics with (F, M, ...) arrays; a 1-D input gives F = 1.
        """
        q = np.atleast_2d(self._check_coordinates(q))
        scales, offsets = self._check_parameters(
            self.default_scales() if scales is None else scales,
            self.default_offsets() if offsets is None else offsets,
        )
        selected = np.arange(self.n_markers) if markers is None else np.atleast_1d(
            self.marker_index(markers))
        qp = self.plant_positions_from_coordinates(q)
        F = q.shape[0]
        R_W, p_W, axes, origins, lever = self._forward(qp, scales)

        bodies = self._marker_body[selected]
        p0 = self._marker_p0[selected]
        p_BM = scales[self._marker_group[selected]][:, None] * p0 + offsets[selected]
        positions = np.empty((F, len(selected), 3))
        _kinematics_kernel.marker_positions(R_W, p_W, bodies, np.ascontiguousarray(p_BM, float), positions)
        names = tuple(self.marker_names[i] for i in selected)
        if not with_jacobians:
            return MarkerKinematics(names, positions)

        M = len(selected)
        # the thorax rotation coordinates turn every marker about the thorax origin, each about its
        # own (frame-varying) axis: three more "joints" after the tree's
        w_thorax = np.stack([basis(qp, R_W) for basis in self._thorax_angular_basis], axis=1)  # (F, 3, 3)
        axes = np.concatenate([axes, w_thorax], axis=1)
        origins = np.concatenate([origins, np.repeat(origins[:, self._thorax.index, None], 3, axis=1)], axis=1)
        if jacobian_groups is None:
            d_q = self._coordinate_jacobian(axes, origins, positions, selected, np.arange(self.n_coordinates),
                                            scratch(workspace, "d_q", (F, M, 3, self.n_coordinates), zero=True))
        else:
            d_q = tuple(self._coordinate_jacobian(axes, origins, positions[:, rows], selected[rows], columns,
                                                  scratch(workspace, ("d_q", g), (F, len(rows), 3, len(columns)),
                                                          zero=True))
                        for g, (rows, columns) in enumerate(jacobian_groups))

        if not parameter_jacobians:
            return MarkerKinematics(names, positions, d_q)
        # d p / d s: each joint location scaled by its parent's group, plus the marker's own term.
        G = len(self.scale_group_names)
        R_m = scratch(workspace, "R_m", (F, M, 3, 3))  # the markers' bodies' R_WB
        for i, body in enumerate(bodies):  # (a copy per marker: faster than a fancy index or a take)
            R_m[:, i] = R_W[body]
        d_s = scratch(workspace, "d_s", (F, M, 3, G), zero=True)
        _kinematics_kernel.add_scale_columns(lever, *self._scaled_ancestors(selected), d_s)
        own = np.einsum("fmij,mj->fmi", R_m, p0)
        d_s[:, np.arange(M), :, self._marker_group[selected]] += own.transpose(1, 0, 2)
        return MarkerKinematics(names, positions, d_q, d_s, R_m)

    def _coordinate_jacobian(self, axes, origins, positions: np.ndarray, markers: np.ndarray,
                             columns: np.ndarray, d_q: np.ndarray) -> np.ndarray:
        """d p / d q (F, len(markers), 3, len(columns)) of the markers (model indices) at
        ``positions`` (F, len(markers), 3) on the coordinates ``columns`` (sorted), made in the
        zeroed array ``d_q`` of that shape; axes and origins (F, J + 3, 3): the joints', then the
        thorax rotation coordinates' axes and the thorax origin."""
        joints, at, weight, translations = self._jacobian_terms(markers, columns)
        _kinematics_kernel.add_joint_columns(axes, origins, np.ascontiguousarray(positions), joints, at, weight, d_q)
        for k, column in translations:
            d_q[:, :, k, column] = 1.0
        return d_q

    def _jacobian_terms(self, markers: np.ndarray, columns: np.ndarray) -> tuple:
        """What :meth:`_coordinate_jacobian` adds for the markers (model indices) on ``columns``:
        (n,) joints (the tree's, then J + k for thorax rotation k), (n,) their local columns, (M, n)
        weights, and the thorax translations' (axis, local column) pairs; cached per selection.

        Revolute coordinates: d p_m / d theta_j = a_j x (p_m - o_j) for markers distal to joint j
        (weight 1); a coupled joint adds coefficient * a_j x (p_m - o_j) to its coordinate's column;
        a thorax rotation w_k x (p_m - o_thorax) for every marker."""
        key = ("jacobian", tuple(int(i) for i in markers), tuple(int(i) for i in columns))
        if key not in self._structure_cache:
            local = np.full(self.n_coordinates, -1)
            local[columns] = np.arange(len(columns))
            direct_columns = np.arange(self.n_coordinates)[self._direct_columns]
            joints = np.flatnonzero(local[direct_columns] >= 0)  # (a group's columns are those that move it)
            thorax, J, M = self._thorax, len(self._joints), len(markers)
            terms = [(self._direct_joint[joints], local[direct_columns[joints]], self._direct_mask[markers][:, joints])]
            terms += [(np.array([j]), np.array([local[column]]), (coefficient * coupled_mask[markers])[:, None])
                      for j, column, coefficient, coupled_mask in self._coupled_terms if local[column] >= 0]
            terms += [(np.array([J + k]), np.array([local[column]]), np.ones((M, 1)))
                      for k, column in enumerate(thorax.rotation_columns) if local[column] >= 0]
            self._structure_cache[key] = (
                np.concatenate([t[0] for t in terms]).astype(np.intp),
                np.concatenate([t[1] for t in terms]).astype(np.intp),
                np.ascontiguousarray(np.concatenate([t[2] for t in terms], axis=1), dtype=float),
                [(k, int(local[column])) for k, column in enumerate(thorax.translation_columns) if local[column] >= 0])
        return self._structure_cache[key]

    def coordinate_support(self, markers: Sequence[str] | None = None) -> np.ndarray:
        """(M, n_coordinates) True where a coordinate can move a marker (its joint, or a joint it
        drives through the coupling, is an ancestor of the marker's body; the floating base moves
        every marker): the sparsity of ``marker_kinematics(...).d_coordinates``."""
        selected = np.arange(self.n_markers) if markers is None else np.atleast_1d(self.marker_index(markers))
        support = np.zeros((len(selected), self.n_coordinates), bool)
        columns = np.arange(self.n_coordinates)[self._direct_columns]
        support[:, columns] = self._direct_mask[selected] > 0
        for _, column, _, coupled_mask in self._coupled_terms:
            support[:, column] |= coupled_mask[selected] > 0
        support[:, self._thorax.rotation_columns + self._thorax.translation_columns] = True
        return support

    def scale_support(self, markers: Sequence[str] | None = None) -> np.ndarray:
        """(M, n_scale_groups) True where a scale group moves a marker: the group of the parent of a
        scaled ancestor joint off its parent's origin, or of the marker's own body when the marker
        is off the body's origin; the sparsity of ``marker_kinematics(...).d_scales``."""
        selected = np.arange(self.n_markers) if markers is None else np.atleast_1d(self.marker_index(markers))
        start, joints, groups = self._scaled_ancestors(selected)
        lever = np.array([np.any(self._joints[j].p_PF != 0.0) for j in joints], bool)
        support = np.zeros((len(selected), self.n_scale_groups), bool)
        marker_of = np.repeat(np.arange(len(selected)), np.diff(start))
        support[marker_of[lever], groups[lever]] = True
        own = np.any(self._marker_p0[selected] != 0.0, axis=1)
        support[np.flatnonzero(own), self._marker_group[selected][own]] = True
        return support

    def body_poses(self, q: np.ndarray, scales: np.ndarray | None = None,
                   bodies: Sequence[str] = ()) -> tuple[np.ndarray, np.ndarray]:
        """World poses of segments (plant bodies) for a batch of frames.

        Args:
            q: (F, n_coordinates) coordinates.   scales: (n_scale_groups,), default ones.
            bodies: segment names (e.g. ``model.segment_name("left", "hand")``).

        Returns:
            R_WB (F, B, 3, 3) and p_WB (F, B, 3) m.
        """
        q = np.atleast_2d(self._check_coordinates(q))
        scales, _ = self._check_parameters(self.default_scales() if scales is None else scales,
                                           self.default_offsets())
        unknown = [b for b in bodies if b not in self._compiled_body]
        if unknown:
            raise ValueError(f"unknown segment(s) {unknown}")
        R_W, p_W, *_ = self._forward(self.plant_positions_from_coordinates(q), scales)
        index = [self._compiled_body[b] for b in bodies]
        F = q.shape[0]
        if not index:
            return np.zeros((F, 0, 3, 3)), np.zeros((F, 0, 3))
        return np.stack([R_W[k] for k in index], axis=1), np.stack([p_W[k] for k in index], axis=1)

    # ------------------------------------------------------------------------------------------
    def _forward(self, qp: np.ndarray, scales: np.ndarray):
        """Batched forward kinematics over the compiled tree (one compiled pass over frames and joints).

        Returns R_W (n_bodies, F, 3, 3) and p_W (n_bodies, F, 3) (indexed by compiled body), and per
        joint (F, J, 3) arrays of world axes, joint origins and unscaled levers R_WP @ p_PF (the
        scale derivatives; zero for world-attached frames, which are never scaled).
        """
        F, J = qp.shape[0], len(self._joints)
        R_W, p_W = np.empty((self._n_bodies, F, 3, 3)), np.empty((self._n_bodies, F, 3))
        axes, origins, lever = np.empty((F, J, 3)), np.empty((F, J, 3)), np.empty((F, J, 3))
        _kinematics_kernel.forward(np.ascontiguousarray(qp, float), np.ascontiguousarray(scales, float),
                                   *self._joint_arrays, R_W, p_W, axes, origins, lever)
        return R_W, p_W, axes, origins, lever

    def _compile_tree(self) -> None:
        plant, table = self.plant, self.table
        group_of_segment = {s.name: table.scale_groups.index(s.group) for s in table.segments}
        records, body_index, revolute_coordinate, coupled_terms = read_joint_tree(
            plant, group_of_segment, self.coordinate_position_index, self.coupling_matrix, self.sdf_path)
        self._joints = records
        as_index = lambda values: np.array(values, np.intp)  # noqa: E731
        self._joint_arrays = (  # the tree as the compiled forward kinematics reads it
            as_index([0 if r.kind == "revolute" else 1 for r in records]), as_index([r.parent for r in records]),
            as_index([r.child for r in records]), as_index([r.group for r in records]),
            np.ascontiguousarray([r.R_PF for r in records], float),
            np.ascontiguousarray([r.p_PF for r in records], float),
            np.ascontiguousarray([r.axis_F for r in records], float), as_index([r.q_start for r in records]))
        self._n_bodies = len(body_index)
        self._compiled_body = {plant.get_body(i).name(): k for i, k in body_index.items()}
        self._revolute_coordinate = np.array(revolute_coordinate)
        self._joint_group = np.array([r.group for r in records])

        # Ancestry: joint j moves marker m if j's child body is m's body or one of its ancestors.
        parent_joint_of_body = {r.child: k for k, r in enumerate(records)}
        marker_body = []
        ancestors = []
        for marker in table.markers:
            body = plant.GetBodyByName(marker.body, self.model_instance)
            b = body_index[body.index()]
            marker_body.append(b)
            chain = []
            while b in parent_joint_of_body:
                k = parent_joint_of_body[b]
                chain.append(k)
                b = records[k].parent
            ancestors.append(chain)
        self._marker_body = np.array(marker_body, np.intp)
        self._marker_ancestor_joints = ancestors
        moves = np.zeros((len(table.markers), len(records)))  # moves[m, j]: joint j moves marker m
        for m, chain in enumerate(ancestors):
            moves[m, chain] = 1.0
        direct = sorted((k for k in range(len(records)) if self._revolute_coordinate[k] >= 0),
                        key=lambda k: self._revolute_coordinate[k])
        self._direct_joint = np.array(direct, int)
        columns = self._revolute_coordinate[direct]
        contiguous = np.array_equal(columns, np.arange(columns[0], columns[0] + len(columns)))
        self._direct_columns = slice(columns[0], columns[-1] + 1) if contiguous else columns
        self._direct_mask = moves[:, direct]
        self._coupled_terms = [(j, i, coef, moves[:, j]) for j, i, coef in coupled_terms]
        self._marker_group = np.array([group_of_segment[m.body] for m in table.markers])
        X_BM = [f.GetFixedPoseInBodyFrame() for f in self.marker_frames]
        self._marker_R0 = [X.rotation().matrix() for X in X_BM]
        self._marker_p0 = np.array([m.placed_position for m in table.markers], float)
        for marker, X in zip(table.markers, X_BM):
            if not np.allclose(X.translation(), marker.position, atol=1e-9):
                raise ValueError(
                    f"{self.sdf_path}: marker '{marker.name}' is at {X.translation()} in the file "
                    f"but {marker.position} in the table (regenerate the model)"
                )
        thorax_k = next(k for k, r in enumerate(records) if r.kind == "rpy_floating")
        if records[thorax_k].parent != 0 or records[thorax_k].has_rotation:
            raise ValueError("model: the thorax joint must connect the world frame to the thorax")
        start = records[thorax_k].q_start
        self._thorax = _ThoraxColumns(
            index=thorax_k,
            rotation_columns=list(self.base_rotation_index),
            translation_columns=list(self.base_translation_index),
        )
        R_F_of_thorax = records[thorax_k].R_PF

        def basis(k):
            def w(qp, R_W):
                return rpy_angular_basis(qp[:, start:start + 3], k) @ R_F_of_thorax.T
            return w

        self._thorax_angular_basis = [basis(k) for k in range(3)]
        self._structure_cache: dict = {}  # per marker (and column) selection: what the Jacobians add

    def _scaled_ancestors(self, selected: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The selected markers' scaled ancestor joints as (M + 1,) starts into (E,) joints and
        their (E,) scale groups (the parent's group; world-attached joints are never scaled)."""
        key = ("scaled", tuple(int(i) for i in selected))
        if key not in self._structure_cache:
            pairs = [[(k, self._joints[k].group) for k in self._marker_ancestor_joints[m] if self._joints[k].group >= 0]
                     for m in selected]
            start = np.r_[0, np.cumsum([len(p) for p in pairs])].astype(np.intp)
            flat = np.array([e for p in pairs for e in p], np.intp).reshape(-1, 2)
            self._structure_cache[key] = (start, np.ascontiguousarray(flat[:, 0]), np.ascontiguousarray(flat[:, 1]))
        return self._structure_cache[key]

    # ------------------------------------------------------------------------------------------
    def _check_coordinates(self, q) -> np.ndarray:
        q = np.asarray(q, float)
        if q.shape[-1:] != (self.n_coordinates,) or q.ndim > 2:
            raise ValueError(
                f"q: expected shape (n_frames, {self.n_coordinates}) or ({self.n_coordinates},), "
                f"got {q.shape}"
            )
        return q

    def _check_parameters(self, scales, offsets) -> tuple[np.ndarray, np.ndarray]:
        scales = np.asarray(scales, float)
        offsets = np.asarray(offsets, float)
        G = len(self.scale_group_names)
        if scales.shape != (G,):
            raise ValueError(f"scales: expected shape ({G},) {self.scale_group_names}, got {scales.shape}")
        if offsets.shape != (self.n_markers, 3):
            raise ValueError(f"offsets: expected shape ({self.n_markers}, 3), got {offsets.shape}")
        return scales, offsets


@dataclass(frozen=True)
class _ThoraxColumns:
    index: int
    rotation_columns: list
    translation_columns: list


def load_model(side: ModelVariant = "right", *, table_path: str | Path | None = None,
               sdf_path: str | Path | None = None,
               shared_scale_groups: Sequence[str] | None = None,
               placement: KeypointPlacement | None = None) -> ArmHandModel:
    """Load the arm + hand model.

    Args:
        side: "right" or "left" (the mirror image, same coordinate names and signs), or "both":
            both arms on one thorax (6 thorax + 2 x 28 coordinates; names ``<one-arm name>_r`` /
            ``_l``, see :meth:`ModelTable.bilateral_table`).
        table_path: a parameter table (default: the shipped ``arm_hand_parameters.toml``).
        sdf_path: the SDFormat file (default: the shipped ``arm_hand_<side>.sdf``).
        shared_scale_groups: "both" only: scale groups with one scale for both sides (default the
            table's ``[bilateral].shared_scale_groups``, hand and fingers); ``()`` for one per side.
        placement: where the keypoints' detector puts its points (a keypoint map's ``placement``,
            :func:`drakehand.model.keypoint_placement.placed_table`); default: on the markers.
    """
    check_choice("side", side, ModelVariant)
    if shared_scale_groups is not None and side != "both":
        raise ValueError("shared_scale_groups: only the two-arm model (side='both') shares scales")
    table = ModelTable.from_toml(table_path)
    if placement is not None:
        table = placed_table(table, placement)
    if side == "both":
        table = table.bilateral_table(shared_scale_groups)
    elif table.side != side:
        table = table.mirrored()
    return ArmHandModel(table, sdf_path or shipped_sdf_path(side))


# -------------------------------------------------------------------------------------------------
def _one_arm_group(table: ModelTable, i: int) -> str:
    """The one-arm name of coordinate i's group ("arm_r" -> "arm")."""
    c = table.coordinates[i]
    return c.group[: -len(SIDE_SUFFIX[c.side])] if c.side else c.group


def _indices(names: Sequence[str], wanted, kind: str):
    lookup = {n: i for i, n in enumerate(names)}

    def one(n):
        if n not in lookup:
            raise ValueError(f"unknown {kind} '{n}'; expected one of {list(names)}")
        return lookup[n]

    if isinstance(wanted, str):
        return one(wanted)
    return np.array([one(n) for n in wanted], int)
