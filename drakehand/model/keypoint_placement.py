"""Where a participant's keypoints sit around the model's markers: the spread of the marker
offsets, per marker, in the marker's body frame (m).

Most keypoints label a joint from the outside (a knuckle, the elbow): where the skin point lies
over the joint centre varies between people by a few millimetres in every direction, ``spread_m``
per component (3 mm by default).

A fingertip keypoint is different. Detectors learn it from labels at the tip of the finger: the
end of the finger's outline along its axis, or a fixed fingertip vertex of a fitted hand mesh.
The fingertip's cross-section is nearly round about the distal phalanx, so that point lies on the
phalanx's axis, extended. What varies between people is how far along the axis (pulp, nail:
``spread_m``), and across the axis only by the pulp's asymmetry, taken as
``tip_across_spread_m`` = 1 mm by default. That is an assumption, not a measurement; the fits and the
synthetic participants read the same value, and both can be given another.

The across-axis spread matters because it is the one the keypoints cannot see: a fingertip offset
across the flexion plane and the angle of the chain's last joint (DIP, thumb IP) are exactly
interchangeable (the distal gauge). The angle's error is then that offset over the distal
phalanx's length, about 3 deg per millimetre.

A detector's points need not sit on the model's markers at all: BlazePose's "shoulder" is near the
humeral head, not over the acromion. A keypoint map's ``[placement]``
(:class:`drakehand.base.keypoint_maps.KeypointPlacement`) says where they sit, as a mean offset and
a spread per axis; :func:`placed_table` moves the markers there and declares the spreads, which
every function below then reads instead of the priors' (the offsets' covariances, their square
roots, and ``prior_weight_roots`` for the objectives' offset priors).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from drakehand.base.keypoint_maps import KeypointPlacement
from drakehand.model.table import ModelTable

_MIRROR = np.diag([1.0, -1.0, 1.0])
# A fingertip point's spread across its finger's axis (m): the assumption the module's docstring
# states, the default of ParticipantPriors.tip_across_sd_m and of a placement's tip_across_spread_m.
TIP_ACROSS_SPREAD_M = 0.001


def chain_end_markers(table: ModelTable) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """The markers away from the joint of a chain's last segment (the fingertips), by marker index:
    (along, across) unit vectors (3,) in the marker's body frame, ``along`` from the segment's last
    joint to the marker, ``across`` the direction the marker moves when that joint turns."""
    distal = set(table.distal_coordinates)
    last_joint = {s.name: s.joints[-1] for s in table.segments if s.joints and s.joints[-1] in distal}
    out = {}
    for i, marker in enumerate(table.markers):
        position = np.asarray(marker.position, float)
        if marker.body not in last_joint or np.linalg.norm(position) < 1e-6:
            continue
        along = position / np.linalg.norm(position)
        across = np.cross(table.joint_axis(last_joint[marker.body]), along)
        out[i] = (along, across / np.linalg.norm(across))
    return out


def tip_axis_blocks(table: ModelTable, value: float, across_value: float) -> np.ndarray:
    """(n_markers, 3, 3) in each marker's body frame: ``value`` times the identity, except for a
    fingertip (``chain_end_markers``), value a a^T + across_value (I - a a^T) with a its axis. The
    blocks square to the blocks of the squared values: with spreads they are the offsets'
    covariances' symmetric square roots, with the square roots of a prior's weights its rows."""
    blocks = np.tile(value * np.eye(3), (len(table.markers), 1, 1))
    for i, (along, _) in chain_end_markers(table).items():
        axial = np.outer(along, along)
        blocks[i] = value * axial + across_value * (np.eye(3) - axial)
    return blocks


def offset_covariances(table: ModelTable, spread_m: float, tip_across_spread_m: float) -> np.ndarray:
    """(n_markers, 3, 3) covariance of each marker's offset in its body frame, m^2: ``spread_m``^2
    times the identity, except across a fingertip's axis (``chain_end_markers``), where the spread is
    ``tip_across_spread_m``; a marker with a declared spread (``MarkerSpec.spread``) has its own."""
    S = offset_square_roots(table, spread_m, tip_across_spread_m)
    return S @ S


def offset_square_roots(table: ModelTable, spread_m: float, tip_across_spread_m: float) -> np.ndarray:
    """(n_markers, 3, 3) symmetric square roots S of ``offset_covariances`` (S S = covariance): an
    offset S z with z standard normal (3,) has that covariance."""
    _check_spreads(spread_m, tip_across_spread_m)
    blocks = tip_axis_blocks(table, spread_m, tip_across_spread_m)
    for i, marker in enumerate(table.markers):
        if marker.spread is not None:
            blocks[i] = marker.spread
    return blocks


def prior_weight_roots(table: ModelTable, spread_m: float, tip_across_spread_m: float) -> np.ndarray:
    """(n_markers, 3, 3) L with L^T L the factor an objective's offset prior, made for the priors'
    spreads (``spread_m``, ``tip_across_spread_m``), takes for each marker's declared one: B S^-1, B
    the priors' blocks and S the declared (``offset_square_roots``); the identity where nothing is
    declared. A spread declared wider than the priors' weakens the pull on that offset."""
    default = tip_axis_blocks(table, spread_m, tip_across_spread_m)
    declared = offset_square_roots(table, spread_m, tip_across_spread_m)
    out = np.tile(np.eye(3), (len(table.markers), 1, 1))
    for i, marker in enumerate(table.markers):
        if marker.spread is not None:
            out[i] = default[i] @ np.linalg.inv(declared[i])
    return out


def placed_table(table: ModelTable, placement: KeypointPlacement) -> ModelTable:
    """A one-arm ``table`` whose markers sit where ``placement``'s detector puts its points: each
    entry's ``offset_m`` in ``MarkerSpec.placement_offset`` and its spread (its own ``spread_m``, else
    the placement's ``spread_m`` for a marker it observes, a fingertip's across-axis spread
    ``tip_across_spread_m``, 1 mm by default) in ``MarkerSpec.spread``; a left table takes the mirror
    image of the right-arm numbers. Apply it before :meth:`ModelTable.bilateral_table`."""
    if table.side not in ("right", "left"):
        raise ValueError(f"placed_table: expected a one-arm table, got side '{table.side}'")
    if placement.is_empty:
        return table
    mirror = _MIRROR if table.side == "left" else np.eye(3)
    known = set(table.marker_names)
    unknown = sorted(set(placement.markers) - known)
    if unknown:
        raise ValueError(f"keypoint placement: markers {unknown} are not the model's {sorted(known)}")
    tips = chain_end_markers(table)
    tip_across = placement.tip_across_spread_m or TIP_ACROSS_SPREAD_M
    markers = []
    for i, marker in enumerate(table.markers):
        entry = placement.markers.get(marker.name)
        spread = None
        if entry is not None and entry.spread_m is not None:
            spread = mirror @ np.diag(entry.spread_m) @ mirror
        elif placement.spread_m is not None and marker.name in placement.observed:
            spread = placement.spread_m * np.eye(3)
            if i in tips:
                axial = np.outer(tips[i][0], tips[i][0])
                spread = placement.spread_m * axial + tip_across * (np.eye(3) - axial)
        offset = np.zeros(3) if entry is None else mirror @ np.asarray(entry.offset_m)
        markers.append(replace(marker, placement_offset=tuple(float(v) for v in offset),
                               spread=None if spread is None else tuple(tuple(float(v) for v in row)
                                                                        for row in spread)))
    return replace(table, markers=tuple(markers))


def _check_spreads(spread_m: float, tip_across_spread_m: float) -> None:
    if not (spread_m >= 0 and tip_across_spread_m >= 0):
        raise ValueError(f"spread_m, tip_across_spread_m: expected >= 0, got {spread_m}, {tip_across_spread_m}")
