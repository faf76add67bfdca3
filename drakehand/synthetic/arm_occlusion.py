"""Occlusion of one arm's markers by the other arm: the model's own visual geometry (capsules,
ellipsoids, spheres of the forearm, hand and finger segments, scaled with the participant) posed
in every frame, and the segment from each camera to each marker cast against it."""

from __future__ import annotations

import numpy as np

from drakehand.camera import CameraRig
from drakehand.model import ArmHandModel
from drakehand.synthetic.shapes import Capsule, Ellipsoid, Sphere, segment_entry_world

# The one-arm scale groups whose segments hide the other hand (the upper arm stays at the side).
OCCLUDING_GROUPS = ("forearm", "hand", "fingers")


def arm_occlusion_mask(model: ArmHandModel, rig: CameraRig, q: np.ndarray, scales: np.ndarray,
                       markers_W: np.ndarray, marker_names: list[str], clearance: float = 0.003
                       ) -> np.ndarray:
    """(C, F, M) True where the other arm's forearm, hand or fingers lie on the segment from a
    camera to a marker of one side, more than ``clearance`` (m) before the marker.

    Args:
        q: (F, n_coordinates) true coordinates; scales: (n_scale_groups,) true scales.
        markers_W: (F, M, 3) the markers ``marker_names`` in the world frame (m).

    A one-arm model has no other arm: all False.
    """
    C, (F, M) = len(rig), markers_W.shape[:2]
    hidden = np.zeros((C, F, M), bool)
    if len(model.sides) < 2:
        return hidden
    centers = rig.centers_W[:, None, None, :]  # (C, 1, 1, 3)
    length = np.linalg.norm(markers_W[None] - centers, axis=-1)  # (C, F, M)
    side_of = [model.marker_sides[model.marker_index(n)] for n in marker_names]
    for side in model.sides:
        own = np.array([s == side for s in side_of])
        if not own.any():
            continue
        b = markers_W[None, :, own]  # (1, F, m, 3)
        first = np.full((C, F, int(own.sum())), np.inf)
        for segment, shape, R_BS, p_BS in _occluders(model, scales, other=side):
            R_WB, p_WB = model.body_poses(q, scales, [segment])
            R_WS = R_WB[:, 0] @ R_BS  # (F, 3, 3)
            p_WS = p_WB[:, 0] + R_WB[:, 0] @ p_BS
            t = segment_entry_world(shape, R_WS[None, :, None], p_WS[None, :, None], centers, b)
            first = np.minimum(first, t)
        hidden[:, :, own] = first * length[:, :, own] < length[:, :, own] - clearance
    return hidden


def _occluders(model: ArmHandModel, scales: np.ndarray, other: str):
    """(segment, shape, R_BS (3, 3), p_BS (3,)): every visual, scaled, of the forearm, hand and
    finger segments of the arm that is not ``other`` (the arm that can hide ``other``'s markers)."""
    group_scale = dict(zip(model.scale_group_names, scales))
    for spec in model.table.segments:
        side = spec.side
        if not side or side == other or model.table.scale_group_base(spec.group) not in OCCLUDING_GROUPS:
            continue
        s = group_scale[spec.group]
        for a, b, r in spec.capsules:
            a, b = s * np.asarray(a), s * np.asarray(b)
            d = b - a
            length = float(np.linalg.norm(d))
            yield spec.name, Capsule(s * r, length), _frame_along(d / length), 0.5 * (a + b)
        for c, radii in spec.ellipsoids:
            yield spec.name, Ellipsoid(tuple(s * np.asarray(radii))), np.eye(3), s * np.asarray(c)
        for c, r in spec.spheres:
            yield spec.name, Sphere(s * r), np.eye(3), s * np.asarray(c)


def _frame_along(z: np.ndarray) -> np.ndarray:
    """A rotation whose third column is the unit vector z."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)
