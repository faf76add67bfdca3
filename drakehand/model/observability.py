"""Which coordinates the observed markers determine, and which must be held.

A coordinate is undetermined when the observed markers' positions do not depend on it (no observed
marker is distal to its joint: the fingers when only body keypoints are given), when it trades
exactly against others (the thorax's rotation against the shoulder's when the only thorax keypoint
is the shoulder; the thorax and arm against the wrist when only the hand is seen), or when noise of
a few millimetres on the markers leaves it uncertain by more than 10 degrees (forearm rotation
seen only through the wrist centre). The first two show as the null space of the observed markers'
Jacobian with respect to the coordinates, the last in its inverse.

:func:`held_coordinates` holds, greedily and in an order of preference (:func:`hold_order`: the
floating base's rotation first, as the reference study locked the thorax, then its translation, then
proximal to distal; for a hand seen alone the arm and wrist first), one coordinate of each null
direction until the rest are determined.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from drakehand.keypoints import Keypoints2D
from drakehand.model.arm_hand import ArmHandModel

# A coordinate that moves all observed markers together by less than this many metres per radian
# (per metre for translations) is not measurable from keypoints: 1 cm per radian is 0.17 mm per
# degree, far below a pixel's worth (1-3 mm at 1-3 m) of detection noise; e.g. forearm rotation when
# the only marker beyond the elbow is the wrist centre, close to its axis.
_ZERO_COLUMN = 1e-2
# A direction is in the null space below this fraction of the largest singular value.
_NULL_FRACTION = 1e-6
# Determinable in practice: with this noise on the observed markers (m) a coordinate's standard
# deviation stays below _MAX_SD_RAD (rad; translations: x 0.3 m), else it is held. Body keypoints
# (joint centres through skin and clothing) scatter by several millimetres - 10-15 px at 3 m in the
# Pose2Sim demo - hand keypoints by one or two. Forearm rotation seen only through the wrist centre,
# 1.6 cm off its axis, is then uncertain by 18 deg; a fingertip, 2 cm beyond the DIP, fixes it to 4 deg.
_BODY_NOISE_M = 0.005
_HAND_NOISE_M = 0.0015
_HAND_GROUPS = ("hand", "fingers")
_MAX_SD_RAD = np.radians(10.0)
_TRANSLATION_PER_RAD = 0.3


def hold_order(model: ArmHandModel, markers: Sequence[str] = ()) -> np.ndarray:
    """Coordinates in the order they are held when undetermined: the floating base's rotation,
    its translation, then the others in model order (proximal to distal). When every observed
    marker is on the hand (a hand seen alone) the coordinates between the thorax and the hand come
    first instead: the floating base then carries the hand, which it can place anywhere, while a
    held thorax would leave the hand only the poses the arm's joint limits reach."""
    base = list(model.base_rotation_index) + list(model.base_translation_index)
    group_of = {s.name: model.table.scale_group_base(s.group) for s in model.table.segments}
    body_of = {m.name: m.body for m in model.table.markers}
    hand_only = len(markers) > 0 and all(group_of[body_of[m]] in _HAND_GROUPS for m in markers)
    if hand_only:
        digits = set(model.coordinates_in(*model.digit_groups).tolist())
        between = [i for i in range(model.n_coordinates) if i not in base and i not in digits]
        return np.array(between + base + sorted(digits), int)
    return np.array(base + [i for i in range(model.n_coordinates) if i not in base], int)


def generic_pose(model: ArmHandModel) -> np.ndarray:
    """(n_coordinates,) a pose away from every singularity: each joint between its limits' middle
    and its upper limit (a fixed draw), the floating base at the origin, slightly rotated."""
    rng = np.random.default_rng(12345)
    low, high = model.lower_limits, model.upper_limits
    q = low + (high - low) * rng.uniform(0.35, 0.65, model.n_coordinates)
    q[model.base_translation_index] = 0.0
    q[model.base_rotation_index] = [0.1, -0.2, 0.3]
    return q


def held_coordinates(model: ArmHandModel, scales: np.ndarray, offsets: np.ndarray, markers: Sequence[str],
                     q: np.ndarray | None = None, *, at_neutral: bool = False):
    """(n_coordinates,) True for the coordinates to hold when only ``markers`` are observed.

    Args:
        scales, offsets: the model's scales (n_scale_groups,) and marker offsets (n_markers, 3) m.
        markers: the observed markers.
        q: (n_coordinates,) the pose at which the Jacobian is taken; default :func:`generic_pose`
            (the rank at a generic pose is the structural one; a recording's own pose may happen to be
            singular, e.g. an extended elbow).
        at_neutral: also return which held coordinates belong at their neutral value: those no
            observed marker depends on, or that noise leaves uncertain. The others were held for
            trading against free ones (the thorax against the shoulder): they belong at the
            recording's estimate.

    Returns:
        the held mask, or (held, at_neutral) masks.
    """
    held = np.zeros(model.n_coordinates, bool)
    neutral = np.zeros(model.n_coordinates, bool)
    if not len(markers):
        return (~held, ~neutral) if at_neutral else ~held
    q = generic_pose(model) if q is None else np.asarray(q, float)
    kinematics = model.marker_kinematics(q, scales, offsets, markers=list(markers))
    J = kinematics.d_coordinates.reshape(-1, model.n_coordinates)  # (M * 3, n)
    group_of = {s.name: model.table.scale_group_base(s.group) for s in model.table.segments}
    body_of = {m.name: m.body for m in model.table.markers}
    noise = np.repeat([_HAND_NOISE_M if group_of[body_of[name]] in _HAND_GROUPS else _BODY_NOISE_M
                       for name in markers], 3)
    norms = np.linalg.norm(J, axis=0)
    held |= norms < _ZERO_COLUMN
    neutral |= held
    unit = J / np.where(norms > 0, norms, 1.0)
    order = hold_order(model, markers)
    while True:
        free = np.flatnonzero(~held)
        if not len(free):
            break
        _, s, Vt = np.linalg.svd(unit[:, free], full_matrices=True)  # Vt: (n_free, n_free)
        small = np.r_[s < _NULL_FRACTION * s[0], np.ones(len(free) - len(s), bool)]
        null = Vt[small]
        if not len(null):  # determined: now hold what noise leaves undetermined, the worst first
            Jw = J[:, free] / noise[:, None]
            covariance = np.linalg.inv(Jw.T @ Jw)
            sd = np.sqrt(np.diag(covariance)) / np.where(model.is_translation[free], _TRANSLATION_PER_RAD, 1.0)
            if sd.max() <= _MAX_SD_RAD:
                break
            held[free[int(np.argmax(sd))]] = neutral[free[int(np.argmax(sd))]] = True
            continue
        participation = np.linalg.norm(null, axis=0)  # (n_free,)
        position = {int(c): k for k, c in enumerate(free)}
        for coordinate in order:
            k = position.get(int(coordinate))
            if k is not None and participation[k] > 0.1:
                held[coordinate] = True
                break
        else:  # numerically no coordinate stands out: hold the most involved one
            held[free[int(np.argmax(participation))]] = True
    return (held, neutral) if at_neutral else held


def held_scales(model: ArmHandModel, scales: np.ndarray, offsets: np.ndarray, markers: Sequence[str],
                held: np.ndarray | None = None) -> np.ndarray:
    """(n_scale_groups,) True for the scale groups the observed ``markers`` cannot measure.

    The test: three generic poses share the scales, each has its own free coordinates (those not
    ``held``); a scale group that moves no observed marker, or lies in the null space of the stacked
    Jacobian (a segment length that the free coordinates absorb: the upper arm's when only the hand
    is seen and the thorax is held), is held, the thorax's group first, then proximal to distal.
    """
    G = model.n_scale_groups
    if not len(markers):
        return np.ones(G, bool)
    held = np.zeros(model.n_coordinates, bool) if held is None else np.asarray(held, bool)
    free = np.flatnonzero(~held)
    base = generic_pose(model)
    poses = [np.clip(base + offset, model.lower_limits, model.upper_limits)
             for offset in (0.0, 0.25, -0.2)]
    blocks, scale_rows = [], []
    for q in poses:
        kinematics = model.marker_kinematics(q, scales, offsets, markers=list(markers))
        blocks.append(kinematics.d_coordinates.reshape(-1, model.n_coordinates)[:, free])
        scale_rows.append(kinematics.d_scales.reshape(-1, G))
    rows = sum(b.shape[0] for b in blocks)
    A = np.zeros((rows, len(free) * len(poses) + G))
    r = 0
    for k, (block, scale) in enumerate(zip(blocks, scale_rows)):
        A[r:r + block.shape[0], k * len(free):(k + 1) * len(free)] = block
        A[r:r + block.shape[0], -G:] = scale
        r += block.shape[0]
    norms = np.linalg.norm(A, axis=0)
    out = norms[-G:] < _ZERO_COLUMN
    A = A / np.where(norms > 0, norms, 1.0)
    while True:
        keep = np.r_[np.ones(A.shape[1] - G, bool), ~out]
        if not keep[-G:].any():
            return out
        _, s, Vt = np.linalg.svd(A[:, keep], full_matrices=True)
        small = np.r_[s < _NULL_FRACTION * s[0], np.ones(keep.sum() - len(s), bool)]
        participation = np.linalg.norm(Vt[small][:, -int((~out).sum()):], axis=0) if small.any() else []
        candidates = [g for k, g in enumerate(np.flatnonzero(~out)) if len(participation) and participation[k] > 0.1]
        if not candidates:
            return out
        out[candidates[0]] = True


def observed_markers(keypoints: Keypoints2D, *, min_confidence: float = 0.25, min_views: int = 2,
                     min_fraction: float = 0.1) -> tuple[str, ...]:
    """The keypoints (named after markers) seen by at least ``min_views`` cameras with confidence
    >= ``min_confidence`` in at least ``min_fraction`` of the recording's frames: what can fix a
    coordinate."""
    views = keypoints.observed(min_confidence).sum(axis=0)  # (F, K)
    seen = (views >= min_views).mean(axis=0) >= min_fraction
    return tuple(name for name, s in zip(keypoints.keypoint_names, seen) if s)


def required_markers(n_observed: int, configured: int) -> int:
    """Fewest markers a frame needs: the configured number, or 80 % of the markers a recording
    observes at all when that is fewer (body keypoints alone are 7), and never fewer than 3."""
    return int(min(configured, max(3, np.ceil(0.8 * n_observed))))
