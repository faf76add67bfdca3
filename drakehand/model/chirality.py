"""Which hand 3D keypoints show: a right hand and a left hand are mirror images.

The palm plane through the wrist, the index MCP and the little-finger MCP (or, for keypoint sets
without them, another triangle of palm points: a glove's wrist, thumb-base and middle-knuckle
markers; the triangle seen in the most frames) has a palmar and a dorsal side, and which is which
flips between a right and a left hand. Fingers flex to the palmar side (MCP, PIP and DIP flexion
reach 90-100 degrees, hyperextension 0-45), so over a recording the phalanges lie on the palmar
side far more often than on the dorsal one. Measured on the model at a flexed pose, that side is
known for the model's hand; a recording whose fingers keep to the other side shows the other hand
(e.g. a left hand fitted with the right model, or a detector's left/right labels swapped). A flat
hand throughout leaves the question open.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from drakehand.model.arm_hand import ArmHandModel
from drakehand.nan_median import nanmedian

PALMS = (("wrist", "index_mcp", "little_mcp"), ("wrist", "index_mcp", "ring_mcp"),
         ("wrist", "middle_mcp", "little_mcp"), ("wrist", "thumb_cmc", "middle_mcp"),
         ("wrist", "thumb_cmc", "little_mcp"))  # palm triangles: the one seen in the most frames is read
FINGER_POINTS = tuple(f"{finger}_{joint}" for finger in ("index", "middle", "ring", "little")
                      for joint in ("pip", "dip", "tip"))
_MIN_DEPTH_M = 0.005  # a frame counts for a side when its fingers are this far off the palm plane
_MIN_FRAMES = 10
_DOMINANCE = 3.0  # one side wins when it has this many times the other's frames ...
_MIN_SHARE = 0.3  # ... and at least this share of the frames evaluated


@dataclass(frozen=True)
class Chirality:
    """Attributes:
        side: "right", "left", or None when the recording does not tell (flat hand, too few frames).
        palmar_share, dorsal_share: of the frames evaluated, those whose fingers lie on the palmar /
            dorsal side of the model's hand (> 5 mm off the palm plane).
        frames: frames evaluated (palm and at least four finger points seen).
        expected: the model's hand these keypoints are labelled as ("right" or "left").
    """

    side: str | None
    palmar_share: float
    dorsal_share: float
    frames: int
    expected: str = "right"


def chirality_markers(model: ArmHandModel, side: str) -> tuple[str, ...]:
    """The names of the markers :func:`hand_chirality` reads for the hand on ``side``."""
    palm = tuple(dict.fromkeys(n for triangle in PALMS for n in triangle))
    return tuple(m for m in (model.find_marker(side, n) for n in palm + FINGER_POINTS) if m is not None)


def hand_chirality(model: ArmHandModel, points: np.ndarray, marker_names: Sequence[str],
                   side: str | None = None) -> Chirality:
    """The hand (F, M, 3) marker positions (m, NaN = missing) of the model's ``side`` show (default:
    a one-arm model's own side; the two-arm model needs one)."""
    if side is None:
        if len(model.sides) != 1:
            raise ValueError("side: the two-arm model has two hands; name one ('right' or 'left')")
        side = model.sides[0]
    names = list(marker_names)
    triangles = [t for t in ([model.find_marker(side, n) for n in triangle] for triangle in PALMS)
                 if all(n in names for n in t)]
    seen = [int(np.isfinite(points[:, [names.index(n) for n in t]]).all(axis=(1, 2)).sum()) for t in triangles]
    if not triangles or max(seen) == 0:
        return Chirality(None, 0.0, 0.0, 0, side)
    palm = triangles[int(np.argmax(seen))]  # (the first of those seen in the most frames)
    fingers = [m for m in (model.find_marker(side, n) for n in FINGER_POINTS) if m in names]
    palmar = _palmar_sign(model, side, palm)
    depth = _finger_depth(points[:, [names.index(n) for n in palm]], points[:, [names.index(n) for n in fingers]])
    depth = palmar * depth
    evaluated = np.isfinite(depth)
    n = int(evaluated.sum())
    if n == 0:
        return Chirality(None, 0.0, 0.0, 0, side)
    palmar_share = float((depth[evaluated] > _MIN_DEPTH_M).mean())
    dorsal_share = float((depth[evaluated] < -_MIN_DEPTH_M).mean())
    shown = None
    if n >= _MIN_FRAMES:
        other = "left" if side == "right" else "right"
        if palmar_share >= _MIN_SHARE and palmar_share >= _DOMINANCE * dorsal_share:
            shown = side
        elif dorsal_share >= _MIN_SHARE and dorsal_share >= _DOMINANCE * palmar_share:
            shown = other
    return Chirality(shown, palmar_share, dorsal_share, n, side)


def _finger_depth(palm: np.ndarray, fingers: np.ndarray) -> np.ndarray:
    """(F, 3, 3) palm triangle a, b, c and (F, P, 3) finger points -> (F,) median signed distance (m)
    of the finger points from the palm plane along (b - a) x (c - a);
    NaN where the palm or fewer than four finger points are missing."""
    normal = np.cross(palm[:, 1] - palm[:, 0], palm[:, 2] - palm[:, 0])
    with np.errstate(invalid="ignore", divide="ignore"):
        normal = normal / np.linalg.norm(normal, axis=-1, keepdims=True)
        signed = np.einsum("fpi,fi->fp", fingers - palm.mean(axis=1, keepdims=True), normal)
    enough = np.isfinite(signed).sum(axis=1) >= 4
    out = np.full(len(palm), np.nan)
    if np.any(enough):
        out[enough] = nanmedian(signed[enough], axis=1)
    return out


def _palmar_sign(model: ArmHandModel, side: str, palm: Sequence[str]) -> float:
    """+1 when the flexed fingers of the model's ``side`` lie along (b - a) x (c - a) for the palm
    triangle of markers ``palm`` = (a, b, c), else -1.

    Every digit coordinate at half its upper limit: flexions at 45-50 degrees, abductions at a
    few degrees (they move the fingers within the palm plane's side, not across it)."""
    q = model.neutral_coordinates()
    digits = model.coordinates_in(*model.digit_groups)
    q[digits] = 0.5 * model.upper_limits[digits]
    names = list(palm) + [model.marker_name(side, n) for n in FINGER_POINTS]
    positions = model.marker_kinematics(q[None], model.default_scales(), model.default_offsets(),
                                        markers=names, with_jacobians=False).positions
    depth = _finger_depth(positions[:, :3], positions[:, 3:])[0]
    return 1.0 if depth > 0 else -1.0
