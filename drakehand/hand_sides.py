"""Which side each detected hand is on: two-hand detector outputs re-sided by the hands' 3D tracks.

A hand detector (MediaPipe Hands with two hands, a whole-body detector's two hand sets) labels each
hand of an image right or left, and gets it wrong: a whole hand called the other side in one camera,
both hands called one side, labels that flip as the hands cross. Here each camera-frame's two hand
slots are instances of one kind (the 21 hand keypoints), associated across the calibrated views and
in time (:func:`drakehand.association.track_choices`): the 3D tracks of the hands in view. Each
track gets a side:

1. its chirality (:func:`drakehand.model.chirality.hand_chirality`: the fingers flex to the palm's
   side, which differs between a right and a left hand), where that tells (10+ frames, one side
   dominant);
2. else the majority of the detector's labels over the track's instances.

Two tracks seen in the same frames are on opposite sides: where both come out on one side, the one
with the weaker evidence (labels before chirality, then the smaller majority) takes the other.
Every instance of a track goes to its track's side; an instance in no track keeps its label.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np

from drakehand.association import AssociationConfig, track_choices
from drakehand.camera import CameraRig
from drakehand.instances import ABSENT, Instances2D
from drakehand.keypoints import Keypoints2D
from drakehand.model.arm_hand import ArmHandModel
from drakehand.model.chirality import hand_chirality

SIDES = ("right", "left")
_OVERLAP = 0.2  # tracks sharing this share of the shorter one's frames are seen together


@dataclass(frozen=True)
class HandTrack:
    """One hand followed in time: its side, why ("chirality" or "labels"), the detector's labels
    that agree with it (share of its instances), its frames."""

    side: Literal["right", "left"]
    by: Literal["chirality", "labels"]
    labels_agree: float
    first: int
    last: int


@dataclass(frozen=True)
class HandSides:
    """Attributes:
        moved: (C, F) True where a hand went to the other side than its label.
        tracks: the hands followed.
    """

    moved: np.ndarray
    tracks: tuple[HandTrack, ...]

    def summary(self) -> str:
        n = int(self.moved.sum())
        return (f"{n} detected hand{'s' if n != 1 else ''} moved to the other side than the detector's label "
                f"({len(self.tracks)} hand tracks: " + ", ".join(f"{t.side} by {t.by}" for t in self.tracks) + ")")


def reside_hands(model: ArmHandModel, rig: CameraRig, keypoints: Keypoints2D, right: Sequence[int],
                 left: Sequence[int], bases: Sequence[str], config: AssociationConfig = AssociationConfig()
                 ) -> tuple[Keypoints2D, HandSides]:
    """``keypoints`` (in the rig's camera order) with each detected hand on the side its track
    supports (module docstring).

    Args:
        right, left: (21,) indices of the right- and left-labelled hands' keypoints, in one order.
        bases: (21,) the one-arm model marker names of those keypoints (``wrist``, ``index_mcp``, ...).
    """
    right, left = np.asarray(right, int), np.asarray(left, int)
    C, F = keypoints.n_cameras, keypoints.n_frames
    slots = np.stack([keypoints.data[:, :, right], keypoints.data[:, :, left]], axis=2)  # (C, F, 2, 21, 3)
    hands = Instances2D(slots, keypoints.camera_names, tuple(bases), keypoints.fps)
    if len(rig) < 2 or not hands.present.any():
        return keypoints, HandSides(np.zeros((C, F), bool), ())
    summaries, choices = track_choices(hands, rig, config)
    reference = model.sides[0]
    names = [model.marker_name(reference, b) for b in bases]
    evidence = []  # (strength, side index, by, labels agreeing)
    for t in range(len(summaries)):
        choice = choices[t]
        held = choice >= 0
        c, f = np.nonzero(held)
        uv = np.full((C, F, len(bases), 2), np.nan)
        weights = np.zeros((C, F, len(bases)))
        uv[c, f] = slots[c, f, choice[c, f], :, :2]
        weights[c, f] = slots[c, f, choice[c, f], :, 2]
        shown = hand_chirality(model, rig.triangulate_dlt(uv, weights), names, side=reference).side
        right_votes = float((choice[held] == 0).mean()) if held.any() else 0.5
        if shown is not None:
            side, strength, by = SIDES.index(shown), 2.0 + abs(right_votes - 0.5), "chirality"
        else:
            side, strength, by = (0 if right_votes >= 0.5 else 1), abs(right_votes - 0.5), "labels"
        evidence.append([strength, side, by, right_votes])
    frames = [np.flatnonzero((choices[t] >= 0).any(axis=0)) for t in range(len(summaries))]
    taken: list[list[int]] = [[], []]  # tracks on each side, strongest first
    for t in sorted(range(len(summaries)), key=lambda t: -evidence[t][0]):
        side = evidence[t][1]
        if any(_together(frames[t], frames[u]) for u in taken[side]):
            if not any(_together(frames[t], frames[u]) for u in taken[1 - side]):
                side = 1 - side
        evidence[t][1] = side
        taken[side].append(t)
    data = np.array(keypoints.data)
    sided = np.full((C, F, 2), ABSENT)  # the slot each side takes its hand from
    order = sorted(range(len(summaries)), key=lambda t: -evidence[t][0])
    tracked = np.zeros((C, F, 2), bool)
    for t in order:  # strongest first; an instance a stronger track placed (its single views too) stays
        choice, side = choices[t], evidence[t][1]
        c, f = np.nonzero((choice >= 0) & (sided[:, :, side] == ABSENT))
        free = ~tracked[c, f, choice[c, f]]
        c, f = c[free], f[free]
        sided[c, f, side] = choice[c, f]
        tracked[c, f, choice[c, f]] = True
    present = hands.present
    for label in (0, 1):  # an instance in no track keeps its label, where its side is free
        keep = present[:, :, label] & ~tracked[:, :, label] & (sided[:, :, label] == ABSENT)
        sided[keep, label] = label
    for side, columns in ((0, right), (1, left)):
        source = sided[:, :, side]
        c, f = np.nonzero(source >= 0)
        block = np.full((C, F, len(columns), 3), np.nan)
        block[..., 2] = 0.0
        block[c, f] = slots[c, f, source[c, f]]
        data[:, :, columns] = block
    moved = ((sided[:, :, 0] == 1) | (sided[:, :, 1] == 0))
    tracks = tuple(HandTrack(SIDES[evidence[t][1]], evidence[t][2],
                             evidence[t][3] if evidence[t][1] == 0 else 1.0 - evidence[t][3],
                             int(summaries[t].first), int(summaries[t].last)) for t in order)
    return Keypoints2D(data, keypoints.camera_names, keypoints.keypoint_names, keypoints.fps), HandSides(moved, tracks)


def _together(a: np.ndarray, b: np.ndarray) -> bool:
    """Two tracks' frames overlap on ``_OVERLAP`` of the shorter one's."""
    if not len(a) or not len(b):
        return False
    return len(np.intersect1d(a, b, assume_unique=True)) >= _OVERLAP * min(len(a), len(b))
