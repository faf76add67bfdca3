"""Bones: pairs of markers whose distance the model keeps fixed, and what their lengths say.

A pair of markers is a bone of scale group g when their distance does not change with the pose (by
less than 1 % over random poses: both on one rigid body, or joint centres one joint apart: MCP ->
PIP is the proximal phalanx, elbow -> wrist centre the forearm) and only group g's scale changes it.
Observed lengths of bones give the segment scales before any pose is fitted (the median over frames
is robust to wrong detections), and fitted models' lengths can be checked against adult
anthropometry.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from drakehand.model.arm_hand import ArmHandModel

_RIGID_TOLERANCE = 0.01  # a pair whose distance varies by more (a fraction) over random poses is not rigid
_MIN_LENGTH_M = 0.01
_GROUP_SHARE = 0.95  # a bone measures one group when that group changes >= this share of its length
_N_POSES = 24


@dataclass(frozen=True)
class Bone:
    """Two markers at a fixed distance ``length_m`` (m; default scales and offsets, mean over
    poses) set by ``group``'s scale."""

    proximal: str
    distal: str
    group: str
    length_m: float

    @property
    def name(self) -> str:
        return f"{self.proximal}-{self.distal}"


def rigid_bones(model: ArmHandModel, markers: Sequence[str] | None = None) -> tuple[Bone, ...]:
    """The bones among ``markers`` (default: all the model's), in marker order."""
    names = list(model.marker_names if markers is None else markers)
    rng = np.random.default_rng(0)
    low, high = model.lower_limits, model.upper_limits
    q = low + (high - low) * rng.uniform(0.1, 0.9, (_N_POSES, model.n_coordinates))
    scales, offsets = model.default_scales(), model.default_offsets()
    kin = model.marker_kinematics(q, scales, offsets, markers=names)
    positions, d_scales = kin.positions, kin.d_scales  # (P, M, 3), (P, M, 3, G)
    i, j = np.triu_indices(len(names), 1)
    delta = positions[:, j] - positions[:, i]  # (P, pairs, 3)
    length = np.linalg.norm(delta, axis=-1)
    rigid = (np.ptp(length, axis=0) < _RIGID_TOLERANCE * length.mean(axis=0)) & (length[0] > _MIN_LENGTH_M)
    bones = []
    for pair in np.flatnonzero(rigid):
        direction = delta[0, pair] / length[0, pair]
        # d length / d s_g * s_g: the part of the length each group's scale makes
        share = direction @ (d_scales[0, j[pair]] - d_scales[0, i[pair]]) * scales
        total = share.sum()
        g = int(np.argmax(np.abs(share)))
        if total > 0 and share[g] >= _GROUP_SHARE * total:
            bones.append(Bone(names[i[pair]], names[j[pair]], model.scale_group_names[g],
                              float(length[:, pair].mean())))
    return tuple(bones)


def bone_lengths(points: np.ndarray, marker_names: Sequence[str], bones: Sequence[Bone]) -> np.ndarray:
    """(F, M, 3) marker positions (m, NaN = missing) -> (F, n_bones) lengths (m, NaN where either
    end is missing)."""
    index = {n: k for k, n in enumerate(marker_names)}
    a = points[:, [index[b.proximal] for b in bones]]
    b = points[:, [index[b.distal] for b in bones]]
    return np.linalg.norm(b - a, axis=-1)


def scales_from_bone_lengths(model: ArmHandModel, points_per_recording: Sequence[np.ndarray],
                             marker_names: Sequence[str], *, min_samples: int = 10
                             ) -> tuple[np.ndarray, np.ndarray]:
    """Segment scales from observed bone lengths, before any pose is fitted.

    Each group's scale is the median, over its bones and all frames of all recordings, of
    observed / model length: robust to wrong detections in up to half the frames.

    Returns:
        scales: (n_scale_groups,) the estimates; 1 where a group has fewer than ``min_samples``.
        samples: (n_scale_groups,) how many bone lengths each rests on.
    """
    bones = rigid_bones(model, marker_names)
    scales = model.default_scales().copy()
    samples = np.zeros(model.n_scale_groups, int)
    if not bones:
        return scales, samples
    ratios = np.concatenate([bone_lengths(p, marker_names, bones) / [b.length_m for b in bones]
                             for p in points_per_recording])
    for g, group in enumerate(model.scale_group_names):
        columns = [k for k, b in enumerate(bones) if b.group == group]
        values = ratios[:, columns].ravel()
        values = values[np.isfinite(values)]
        samples[g] = values.size
        if values.size >= min_samples:
            scales[g] = float(np.median(values))
    return scales, samples
