"""The model's coordinates on the Drake plant: plant positions = A q + b (coupled joints follow a
coordinate with a coefficient and an offset), the coordinates' limits, and the thorax's rpy rates.

Used by :class:`drakehand.model.arm_hand.ArmHandModel` when it reads the plant.
"""

from __future__ import annotations

import numpy as np
from pydrake.multibody.plant import MultibodyPlant

from drakehand.model.table import ModelTable


def coordinate_limits(table: ModelTable) -> tuple[np.ndarray, np.ndarray]:
    """The coordinates' lower and upper limits (n_coordinates,) each: rad for rotations (the table's
    degrees converted), m for translations."""
    lower, upper = [], []
    for c in table.coordinates:
        k = np.pi / 180 if c.kind == "rotation" else 1.0
        lower.append(c.lower * k)
        upper.append(c.upper * k)
    return np.array(lower), np.array(upper)


def plant_coupling(table: ModelTable, plant: MultibodyPlant, instance, floating_joint: str
              ) -> tuple[np.ndarray, np.ndarray]:
    """A (n_plant_positions, n_coordinates) and b (n_plant_positions,): positions = A q + b."""
    n = plant.num_positions()
    names = table.coordinate_names
    A = np.zeros((n, len(names)))
    b = np.zeros(n)
    thorax = plant.GetJointByName(floating_joint)
    for k, name in enumerate(table.floating_base):
        A[thorax.position_start() + k, names.index(name)] = 1.0
    for c in table.coordinates:
        if c.axis is not None:
            A[plant.GetJointByName(c.name, instance).position_start(), names.index(c.name)] = 1.0
    for c in table.coupled_joints:
        row = plant.GetJointByName(c.name, instance).position_start()
        A[row, names.index(c.coordinate)] = c.coefficient
        b[row] = np.radians(c.offset)
    if np.any(np.all(A == 0, axis=1)):
        raise ValueError("model: a plant position is driven by no coordinate")
    return A, b


def own_position(plant: MultibodyPlant, instance, table: ModelTable, floating_joint: str,
                  coordinate: str) -> int:
    """The plant position a coordinate drives directly (its own joint's, or the floating joint's)."""
    if coordinate in table.floating_base:
        return (plant.GetJointByName(floating_joint).position_start()
                + table.floating_base.index(coordinate))
    return plant.GetJointByName(coordinate, instance).position_start()


def rpy_angular_basis(rpy: np.ndarray, k: int) -> np.ndarray:
    """(F, 3): angular velocity (in the joint's parent frame F) per unit rate of angle k.

    With R = Rz(y) Ry(p) Rx(r): w = rdot Rz Ry ex + pdot Rz ey + ydot ez.
    """
    F = rpy.shape[0]
    cp, sp = np.cos(rpy[:, 1]), np.sin(rpy[:, 1])
    cy, sy = np.cos(rpy[:, 2]), np.sin(rpy[:, 2])
    if k == 0:
        return np.stack([cy * cp, sy * cp, -sp], axis=1)
    if k == 1:
        return np.stack([-sy, cy, np.zeros(F)], axis=1)
    return np.tile([0.0, 0.0, 1.0], (F, 1))
