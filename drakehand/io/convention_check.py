"""Keypoints read with the wrong one of two shipped conventions that differ only in order.

OpenPose's BODY_25 and BODY_25B (and their 67-point versions with hands) both have 25 body points,
in different orders: files of one read as the other put the eyes, ears or the other arm where the
shoulder, elbow and wrist should be. Triangulation cannot tell (every keypoint is still one
physical point seen by all cameras), but the model's bones can: read in the right order, the
triangulated markers' bone lengths (``drakehand.model.bones``) keep the model's proportions, up to
the participant's size; read in the wrong order they do not.

The measure of a reading, its *bone misfit*: over the bones with an end the two orders put
differently, the mean of ``|log(observed / model length) - c| + spread``, where the observed
length is the median over frames, ``c`` the median log ratio of those bones (the participant's
size, which is not a misfit) and ``spread`` the median absolute deviation over frames of the log
length (a bone that is not rigid). 0.1 is 10 % off the model's proportions. The mean, not the
median: a wrong order puts a few bones far off (a hip to a wrist), not every bone; on the real
pose2sim recordings read right it is 0.12-0.14 (the detector's hips and shoulders are not the
model's, ``tools/bench_convention_check.py``), read as the neighbour 0.36-0.64.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drakehand.base.keypoint_maps import KeypointMap
from drakehand.camera import CameraRig
from drakehand.io.keypoint_maps import available_keypoint_maps, load_keypoint_map
from drakehand.keypoints import Keypoints2D
from drakehand.model import ArmHandModel
from drakehand.model.bones import bone_lengths, rigid_bones

MAX_MISFIT = 0.25  # a reading this far off the model's proportions (or further) is suspect
FAR_BETTER = 0.5  # another reading whose misfit is at most this share of the given one's fits far better
MIN_CONFIDENCE = 0.3  # keypoints triangulated for the check
MIN_BONES = 3
MIN_FRAMES = 10  # a bone's length needs this many frames
SAMPLE_FRAMES = 400  # at most this many frames, evenly spread, are triangulated


@dataclass(frozen=True)
class ConventionFit:
    """How well one reading of the keypoints fits the model's bones.

    Attributes:
        convention: the keypoint map's name.
        misfit: the bone misfit (module docstring; NaN with fewer than ``MIN_BONES`` bones).
        bones: the bones measured.
        worst: the bone furthest off, and its observed / model length ratio after the size.
    """

    convention: str
    misfit: float
    bones: int
    worst: tuple[str, float] = ("", float("nan"))


def neighbouring_conventions(keypoint_map: KeypointMap) -> tuple[KeypointMap, ...]:
    """The other shipped conventions with as many keypoints (files of one read as the other)."""
    out = []
    for name in available_keypoint_maps():
        other = load_keypoint_map(name)
        if other.keypoints != keypoint_map.keypoints and len(other.keypoints) == len(keypoint_map.keypoints):
            out.append(other)
    return tuple(out)


def convention_fit(model: ArmHandModel, rig: CameraRig, keypoints: Keypoints2D, keypoint_map: KeypointMap,
                   columns: np.ndarray | None = None) -> ConventionFit:
    """The bone misfit of ``keypoints`` (as read: (C, F, K) in the rig's camera order, K the
    convention's count) when their k-th column is ``keypoint_map``'s k-th keypoint.

    Args:
        columns: (K,) bool, the columns whose reading is in question; bones with an end from one of
            them are measured (default all).
    """
    mapping = keypoint_map.for_model(model)
    column_of = {n: k for k, n in enumerate(keypoint_map.keypoints)}
    markers = [m for m in model.marker_names if mapping.get(m) in column_of]
    in_question = np.ones(len(keypoint_map.keypoints), bool) if columns is None else np.asarray(columns, bool)
    bones = [b for b in rigid_bones(model, markers)
             if in_question[column_of[mapping[b.proximal]]] or in_question[column_of[mapping[b.distal]]]]
    if len(bones) < MIN_BONES:
        return ConventionFit(keypoint_map.name, float("nan"), len(bones))
    frames = np.unique(np.linspace(0, keypoints.n_frames - 1, min(SAMPLE_FRAMES, keypoints.n_frames)).astype(int))
    sample = keypoints.select(frames=frames)
    observed = Keypoints2D(sample.data, sample.camera_names, keypoint_map.keypoints, sample.fps).to_markers(
        model, keypoint_map)
    data = observed.data[:, :, model.marker_index(markers)]
    weights = np.where(data[..., 2] >= MIN_CONFIDENCE, data[..., 2], 0.0)
    points = rig.triangulate_dlt(data[..., :2], weights)  # (F, M, 3)
    lengths = bone_lengths(points, markers, bones)  # (F, B)
    logs, spreads, kept = [], [], []
    for k, bone in enumerate(bones):
        values = lengths[:, k][np.isfinite(lengths[:, k]) & (lengths[:, k] > 0)]
        if values.size >= MIN_FRAMES:
            log = np.log(values / bone.length_m)
            logs.append(np.median(log))
            spreads.append(np.median(np.abs(log - np.median(log))))
            kept.append(bone.name)
    if len(kept) < MIN_BONES:
        return ConventionFit(keypoint_map.name, float("nan"), len(kept))
    off = np.abs(np.asarray(logs) - np.median(logs)) + np.asarray(spreads)
    worst = int(np.argmax(off))
    return ConventionFit(keypoint_map.name, float(np.mean(off)), len(kept),
                         (kept[worst], float(np.exp(logs[worst] - np.median(logs)))))


def check_convention(model: ArmHandModel, rig: CameraRig, keypoints: Keypoints2D, keypoint_map: KeypointMap,
                     source: str) -> None:
    """Refuse keypoints that fit the model's bones far better in a neighbouring shipped order.

    Args:
        keypoints: as read with ``keypoint_map`` (its names), cameras in the rig's order.
        source: the file or folder, for the message.

    Raises:
        ValueError: one line naming ``source``, both readings' misfits and the likely convention,
            when the given reading's misfit is at least ``MAX_MISFIT`` and another's at most
            ``FAR_BETTER`` of it.
    """
    if tuple(keypoints.keypoint_names) != tuple(keypoint_map.keypoints):
        return
    for other in neighbouring_conventions(keypoint_map):
        columns = np.array([a != b for a, b in zip(keypoint_map.keypoints, other.keypoints)])
        given = convention_fit(model, rig, keypoints, keypoint_map, columns)
        if not given.misfit >= MAX_MISFIT:
            return
        better = convention_fit(model, rig, keypoints, other, columns)
        if better.misfit <= FAR_BETTER * given.misfit:
            bone, ratio = given.worst
            raise ValueError(
                f"{source}: read as {keypoint_map.name}, the triangulated bones are a mean "
                f"{100 * given.misfit:.0f}% off the model's proportions ({bone} {ratio:.2f}x its "
                f"length against the others); read as {other.name}, {100 * better.misfit:.0f}%: are "
                f"these {other.name} keypoints? (--keypoint-map / keypoint_map {other.name})")
