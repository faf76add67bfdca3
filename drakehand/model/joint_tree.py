"""The Drake plant's joint tree, read once for the batched kinematics of
:class:`drakehand.model.arm_hand.ArmHandModel`: its joints in breadth-first order from the world,
each with what the compiled forward kinematics needs, and the checks the generated model passes
(joint frames on the child body, parent frames attached to the parent body, revolute or rpy
floating joints only)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import FixedOffsetFrame

IDENTITY_TOLERANCE = 1e-9


@dataclass(frozen=True)
class JointRecord:
    """One joint of the compiled tree (everything needed for batched evaluation)."""

    name: str
    kind: str  # "revolute" | "rpy_floating"
    parent: int  # compiled body index (0 = world)
    child: int
    group: int  # scale group of the parent body, -1 for world
    R_PF: np.ndarray  # (3, 3) parent-frame orientation in the parent body
    p_PF: np.ndarray  # (3,) unscaled parent-frame location in the parent body
    has_rotation: bool
    axis_F: np.ndarray  # (3,) revolute axis in F (unused for floating)
    q_start: int  # first plant position index
    frame_on_parent: object  # the Drake frame (for setting Context parameters)


def read_joint_tree(plant: MultibodyPlant, group_of_segment: dict, coordinate_position_index,
                    coupling_matrix: np.ndarray, sdf_path: str | Path) -> tuple:
    """The plant's joints from the world outwards.

    Args:
        group_of_segment: segment name -> scale group index.
        coordinate_position_index: (n_coordinates,) the plant position each coordinate drives directly.
        coupling_matrix: (n_plant_positions, n_coordinates) A of positions = A q + b.
        sdf_path: the model file (for the messages).

    Returns:
        (records [JointRecord], body index {plant body index: compiled body index (0 = world)},
        revolute_coordinate (one per record: the coordinate a revolute joint's position is, -1 for a
        coupled or floating joint), coupled terms [[record, coordinate, coefficient]]).

    Raises:
        ValueError: the model is not one tree rooted at the world, or breaks one of the checks.
    """
    def group_of_body(body) -> int:
        if body.index() == plant.world_body().index():
            return -1
        return group_of_segment[body.name().split("__")[0]]

    joints = [plant.get_joint(i) for i in plant.GetJointIndices()]
    order: list = []
    body_index = {plant.world_body().index(): 0}
    frontier = [plant.world_body().index()]
    while frontier:
        parent = frontier.pop(0)
        for j in joints:
            if j.parent_body().index() == parent:
                body_index[j.child_body().index()] = len(body_index)
                order.append(j)
                frontier.append(j.child_body().index())
    if len(body_index) != plant.num_bodies():
        raise ValueError(f"{sdf_path}: the model is not one tree rooted at the world")
    default_context = plant.CreateDefaultContext()
    records = []
    revolute_coordinate = []
    coordinate_of_position = {int(p): i for i, p in enumerate(coordinate_position_index)}
    coupled_terms = []
    for j in order:
        X_PF = j.frame_on_parent().GetFixedPoseInBodyFrame()
        X_CM = j.frame_on_child().GetFixedPoseInBodyFrame()
        if not np.allclose(X_CM.GetAsMatrix4(), np.eye(4), atol=IDENTITY_TOLERANCE):
            raise ValueError(
                f"{sdf_path}: joint '{j.name()}': the joint frame must coincide with the "
                "child body frame (generate the model with tools/generate_model.py)"
            )
        frame = j.frame_on_parent()
        if isinstance(frame, FixedOffsetFrame):
            in_parent = frame.GetPoseInParentFrame(default_context).GetAsMatrix4()
            if not np.allclose(in_parent, X_PF.GetAsMatrix4(), atol=1e-12):
                raise ValueError(
                    f"{sdf_path}: joint '{j.name()}': its parent frame must be attached "
                    "directly to the parent body"
                )
        kind = j.type_name()
        if kind not in ("revolute", "rpy_floating"):
            raise ValueError(f"{sdf_path}: joint '{j.name()}': unsupported type {kind}")
        axis = np.asarray(j.revolute_axis(), float) if kind == "revolute" else np.zeros(3)
        R_PF = X_PF.rotation().matrix()
        records.append(JointRecord(
            name=j.name(), kind=kind, parent=body_index[j.parent_body().index()],
            child=body_index[j.child_body().index()], group=group_of_body(j.parent_body()),
            R_PF=R_PF, p_PF=np.asarray(X_PF.translation(), float),
            has_rotation=not np.allclose(R_PF, np.eye(3), atol=1e-15),
            axis_F=axis, q_start=j.position_start(), frame_on_parent=frame,
        ))
        if kind == "revolute":
            local = len(records) - 1
            direct = coordinate_of_position.get(j.position_start(), -1)
            revolute_coordinate.append(direct)
            if direct < 0:  # coupled joint: contributes coefficient * column of its coordinate
                for i in np.nonzero(coupling_matrix[j.position_start()])[0]:
                    coupled_terms.append(
                        [local, int(i), float(coupling_matrix[j.position_start(), i])])
        else:
            revolute_coordinate.append(-1)
    return records, body_index, revolute_coordinate, coupled_terms
