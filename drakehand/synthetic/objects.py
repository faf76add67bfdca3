"""The manipulated objects of the object tasks: shape, pose in every frame (carried by the hand
between grasp and release), and the occlusion of markers they cause (ray casting)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from drakehand.camera import CameraRig
from drakehand.model import ArmHandModel
from drakehand.synthetic.shapes import Box, Cylinder, Sphere, segment_entry_world


@dataclass(frozen=True)
class SyntheticObject:
    """The manipulated object: its shape and its pose in every frame."""

    kind: str  # "ball", "bottle", "disk", "deadbolt", "cup", "padlock"
    shape: Sphere | Cylinder | Box
    R_WO: np.ndarray  # (F, 3, 3)
    p_WO: np.ndarray  # (F, 3) m
    held: np.ndarray  # (F,) True while it moves with the hand


_OBJECTS = {
    "grasp_ball": ("ball", Sphere(0.033), True),
    "grasp_bottle": ("bottle", Cylinder(0.035, 0.20), True),
    "grasp_disk": ("disk", Cylinder(0.045, 0.015), True),
    "key_pinch": ("deadbolt", Cylinder(0.028, 0.05), False),
    "drinking": ("cup", Cylinder(0.040, 0.10), True),
    "bottle_cap": ("bottle", Cylinder(0.035, 0.20), True),
    "ball_pass": ("ball", Sphere(0.033), True),
    "lock_and_key": ("padlock", Box((0.025, 0.012, 0.032)), True),
}


def object_track(model: ArmHandModel, task: str, q: np.ndarray, scales: np.ndarray,
                 offsets: np.ndarray, grasps: list, times: np.ndarray, side: str | None = None
                 ) -> SyntheticObject:
    """The object of ``task`` along the true motion q (F, n_coordinates) of a participant with
    these scales and offsets; ``grasps`` are (grasp, release) times (s) of the hand of ``side``
    (default the model's first), or (grasp, release, side) of either hand: a grasp while the other
    hand still holds the object takes it over (a hand-over) where it is."""
    kind, shape, carried = _OBJECTS[task]
    default_side = side or model.sides[0]
    plant = model.plant
    context = model.create_context(q[0], scales, offsets)

    def hand_pose(f, side):
        plant.SetPositions(context, model.plant_positions_from_coordinates(q[f]))
        return plant.GetBodyByName(model.segment_name(side, "hand"), model.model_instance).EvalPoseInWorld(context)

    tips = {s: model.marker_kinematics(q, scales, offsets,
                                       markers=[model.marker_name(s, n) for n in
                                                ("thumb_tip", "index_tip", "middle_tip", "ring_tip")],
                                       with_jacobians=False).positions for s in model.sides}
    F = len(times)
    R = np.tile(np.eye(3), (F, 1, 1))
    p = np.zeros((F, 3))
    held = np.zeros(F, bool)
    current = None  # (R, p) where the object rests
    held_until = -1  # last frame a hand holds the object

    def carry(side, f_grasp, f_release, X_HO) -> int:
        """The object moves with the hand from the grasp to the release, then stays there."""
        for f in range(f_grasp, F):
            X = hand_pose(f, side).multiply(X_HO) if f <= f_release else RigidTransform(
                RotationMatrix(R[f_release]), p[f_release])
            R[f], p[f] = X.rotation().matrix(), X.translation()
        held[f_grasp:f_release + 1] = True
        return f_release

    for grasp in grasps:
        t_grasp, t_release = grasp[:2]
        side = grasp[2] if len(grasp) > 2 else default_side
        markers = tips[side]
        f_grasp = int(np.clip(np.searchsorted(times, t_grasp), 0, F - 1))
        f_release = int(np.clip(np.searchsorted(times, t_release), 0, F - 1))
        X_WH = hand_pose(f_grasp, side)
        if f_grasp <= held_until:  # a hand-over: the second hand takes the object where it is
            X_HO = X_WH.inverse().multiply(RigidTransform(RotationMatrix(R[f_grasp]), p[f_grasp]))
            held_until = carry(side, f_grasp, f_release, X_HO)
            continue
        R_WH = X_WH.rotation().matrix()
        # Held objects touch the palm: centre one radius (+ soft tissue) in front of the palm
        # centre, along the palm normal (+y of the hand frame).
        palm = X_WH.multiply(np.array([0.0, 0.015, -0.06]) * scales[model.scale_group_names.index(
            model.scale_group_name(side, "hand"))])
        radius = shape.radius if hasattr(shape, "radius") else 0.03
        grip = palm + (radius + 0.01) * R_WH[:, 1]
        if kind == "deadbolt":  # fixed lock just beyond the pinched key, axis along the hand
            grip = 0.5 * (markers[f_grasp, 0] + markers[f_grasp, 1])  # between thumb and index tips
            distal = -R_WH[:, 2]
            z = distal / np.linalg.norm(distal)
            x = np.cross(z, [0.0, 0.0, 1.0])
            x /= np.linalg.norm(x)
            R_WO = np.stack([x, np.cross(z, x), z], axis=1)
            rest = (R_WO, grip + 0.045 * z)
        else:
            rest = (np.eye(3), grip)
        if current is None:
            R[:], p[:] = rest
            current = rest
        X_HO = X_WH.inverse().multiply(RigidTransform(RotationMatrix(rest[0]), rest[1]))
        if carried:
            held_until = carry(side, f_grasp, f_release, X_HO)
        else:
            R[f_grasp:], p[f_grasp:] = rest
    return SyntheticObject(kind, shape, R, p, held)


def occlusion_mask(rig: CameraRig, obj: SyntheticObject, markers_W: np.ndarray,
                   clearance: float = 0.003) -> np.ndarray:
    """(C, F, M) True where the object lies on the segment from a camera to a marker, more than
    ``clearance`` (m) before the marker (markers on the object's visible surface stay visible)."""
    centers = rig.centers_W[:, None, None, :]  # (C, 1, 1, 3)
    b = markers_W[None]  # (1, F, M, 3)
    t = segment_entry_world(obj.shape, obj.R_WO[None, :, None], obj.p_WO[None, :, None],
                            centers, b)
    length = np.linalg.norm(b - centers, axis=-1)
    return t < 1.0 - clearance / length
