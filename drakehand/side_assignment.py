"""Left-right label swaps of a two-arm recording: found per camera and frame, and undone.

Detectors confuse the sides: a hand detector labels the right hand as the left one and the left as
the right (the whole hand, in one camera and frame), and a body detector swaps every label of one
side with the other's. Both methods undo that before they fit, with a prediction of where each
marker is (a triangulation, or a fit's model markers):

1. for each camera and frame, the median reprojection error of a group's keypoints against the
   prediction, as labelled (``kept``) and with the two sides' labels exchanged (``swapped``);
2. the labels are exchanged where ``swapped < SWAP_RATIO * kept`` and ``kept`` exceeds
   ``min_error_px`` (hands far apart make the choice clear; hands together leave it to the robust
   losses, as the two assignments then reproject alike).

Groups: the arm (every lateral keypoint, decided on those off the hand) first, then the hand (the
21 keypoints of a hand detector). A one-arm model has no swaps to undo.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from drakehand.camera import CameraRig
from drakehand.io.keypoint_maps import load_keypoint_map
from drakehand.keypoints import Keypoints2D
from drakehand.model import ArmHandModel
from drakehand.nan_median import nanmedian

SWAP_RATIO = 0.5
MIN_PAIRS = 3  # keypoints a camera must see on both sides to decide


@dataclass(frozen=True)
class SwapGroup:
    """Keypoints whose labels a detector swaps together.

    Attributes:
        name: "arm" or "hand".
        right, left: (n,) indices into the keypoints of each side's twin keypoints, in one order.
        decide: (n,) True for the pairs the choice is made on (the arm's: off the hand).
    """

    name: str
    right: np.ndarray
    left: np.ndarray
    decide: np.ndarray


@dataclass(frozen=True)
class SideAssignment:
    """Keypoints with swapped sides undone, and where they were.

    Attributes:
        keypoints: the relabelled keypoints.
        swapped: group name -> (C, F) True where that group's sides were exchanged.
    """

    keypoints: Keypoints2D
    swapped: dict[str, np.ndarray]

    @property
    def swaps_per_frame(self) -> np.ndarray:
        """(F,) label exchanges undone in each frame, over cameras and groups."""
        return sum((s.sum(axis=0) for s in self.swapped.values()),
                   np.zeros(self.keypoints.n_frames)).astype(float)


def hand_keypoints() -> tuple[str, ...]:
    """The one-arm names of the 21 keypoints a hand detector returns (the hand21 convention)."""
    return tuple(load_keypoint_map("hand21").right)


def twin_indices(model: ArmHandModel, names: Sequence[str], bases: Sequence[str] | None = None
                 ) -> list[np.ndarray]:
    """Per side of ``model``, the indices into ``names`` (model markers) of the lateral markers with
    one-arm names ``bases`` (default: every lateral one) that every side has, in one order: twin
    markers of the two arms line up."""
    names = list(names)
    lateral = [model.marker_base_names[model.marker_index(n)] for n in names
               if model.marker_sides[model.marker_index(n)]]
    wanted = lateral if bases is None else [b for b in bases if b in lateral]
    common = [b for b in dict.fromkeys(wanted)
              if all(model.find_marker(s, b) in names for s in model.sides)]
    return [np.array([names.index(model.find_marker(s, b)) for b in common], int) for s in model.sides]


def swap_groups(model: ArmHandModel, keypoint_names: Sequence[str]) -> tuple[SwapGroup, ...]:
    """The arm and hand groups among ``keypoint_names`` (model markers); () for one arm."""
    if len(model.sides) != 2:
        return ()
    right, left = twin_indices(model, keypoint_names)
    on_hand = np.isin([model.marker_base_names[model.marker_index(keypoint_names[i])] for i in right],
                      hand_keypoints())
    groups = [SwapGroup("arm", right, left, ~on_hand)]
    if on_hand.any():
        groups.append(SwapGroup("hand", right[on_hand], left[on_hand], np.ones(on_hand.sum(), bool)))
    return tuple(g for g in groups if g.decide.sum() >= MIN_PAIRS)


def assign_sides(model: ArmHandModel, rig: CameraRig, keypoints: Keypoints2D, predicted_W: np.ndarray,
                 *, min_error_px: float = 20.0) -> SideAssignment:
    """Undo left-right swaps of ``keypoints`` (named after model markers) per camera and frame.

    Args:
        predicted_W: (F, K, 3) where each keypoint's marker is (m; NaN where unknown).
        min_error_px: a labelling whose median error is below this is kept.
    """
    groups = swap_groups(model, keypoints.keypoint_names)
    data = keypoints.data.copy()
    swapped = {}
    predicted = rig.project(np.asarray(predicted_W, float))  # (C, F, K, 2)
    for group in groups:
        a, b = group.right[group.decide], group.left[group.decide]
        uv, conf = data[..., :2], data[..., 2]
        seen = (conf[..., a] > 0) & (conf[..., b] > 0)
        seen &= np.isfinite(predicted[..., a, 0]) & np.isfinite(predicted[..., b, 0])
        kept = _median_error(uv[..., a, :], uv[..., b, :], predicted[..., a, :], predicted[..., b, :], seen)
        exchanged = _median_error(uv[..., b, :], uv[..., a, :], predicted[..., a, :], predicted[..., b, :], seen)
        enough = seen.sum(axis=-1) >= MIN_PAIRS
        with np.errstate(invalid="ignore"):
            swap = enough & (kept > min_error_px) & (exchanged < SWAP_RATIO * kept)
        c, f = np.nonzero(swap)
        right, left = group.right, group.left
        data[c[:, None], f[:, None], right], data[c[:, None], f[:, None], left] = (
            data[c[:, None], f[:, None], left].copy(), data[c[:, None], f[:, None], right].copy())
        swapped[group.name] = swap
    return SideAssignment(Keypoints2D(data, keypoints.camera_names, keypoints.keypoint_names, keypoints.fps),
                          swapped)


def _median_error(uv_a, uv_b, predicted_a, predicted_b, seen) -> np.ndarray:
    """(C, F) median pixel distance of both sides' keypoints to their predictions, over the pairs
    seen (NaN where none)."""
    errors = np.concatenate([np.linalg.norm(uv_a - predicted_a, axis=-1),
                             np.linalg.norm(uv_b - predicted_b, axis=-1)], axis=-1)
    mask = np.concatenate([seen, seen], axis=-1)
    return nanmedian(np.where(mask, errors, np.nan), axis=-1)
