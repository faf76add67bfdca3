"""Which hand 3D keypoints show: a right hand and a left hand are mirror images.

The palm plane through the wrist, the index MCP and the little-finger MCP has a palmar and a dorsal
side, and which is which flips between a right and a left hand. Fingers flex to the palmar side
(MCP, PIP and DIP flexion reach 90-100 degrees, hyperextension 0-45), so over a recording the
phalanges lie on the palmar side far more often than on the dorsal one. Measured on the model at
a flexed pose, that side is known for the model's hand; a recording whose fingers keep to the other
side shows the other hand (e.g. a left hand fitted with the right model, or a detector's
left/right labels swapped). A flat hand throughout leaves the question open.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from drakehand.model.arm_hand import ArmHandModel

PALM = ("wrist", "index_mcp", "little_mcp")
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
    """

    side: str | None
    palmar_share: float
    dorsal_share: float
    frames: int


def hand_chirality(model: ArmHandModel, points: np.ndarray, marker_names: Sequence[str]) -> Chirality:
    """The hand (F, M, 3) marker positions (m, NaN = missing) show, read against ``model``'s side."""
    names = list(marker_names)
    if not all(n in names for n in PALM):
        return Chirality(None, 0.0, 0.0, 0)
    fingers = [n for n in FINGER_POINTS if n in names]
    palmar = _palmar_sign(model)
    depth = _finger_depth(points[:, [names.index(n) for n in PALM]], points[:, [names.index(n) for n in fingers]])
    depth = palmar * depth
    evaluated = np.isfinite(depth)
    n = int(evaluated.sum())
    if n == 0:
        return Chirality(None, 0.0, 0.0, 0)
    palmar_share = float((depth[evaluated] > _MIN_DEPTH_M).mean())
    dorsal_share = float((depth[evaluated] < -_MIN_DEPTH_M).mean())
    side = None
    if n >= _MIN_FRAMES:
        other = "left" if model.side == "right" else "right"
        if palmar_share >= _MIN_SHARE and palmar_share >= _DOMINANCE * dorsal_share:
            side = model.side
        elif dorsal_share >= _MIN_SHARE and dorsal_share >= _DOMINANCE * palmar_share:
            side = other
    return Chirality(side, palmar_share, dorsal_share, n)


def _finger_depth(palm: np.ndarray, fingers: np.ndarray) -> np.ndarray:
    """(F, 3, 3) wrist, index MCP, little MCP and (F, P, 3) finger points -> (F,) median signed
    distance (m) of the finger points from the palm plane along (index - wrist) x (little - wrist);
    NaN where the palm or fewer than four finger points are missing."""
    normal = np.cross(palm[:, 1] - palm[:, 0], palm[:, 2] - palm[:, 0])
    with np.errstate(invalid="ignore", divide="ignore"):
        normal = normal / np.linalg.norm(normal, axis=-1, keepdims=True)
        signed = np.einsum("fpi,fi->fp", fingers - palm.mean(axis=1, keepdims=True), normal)
    enough = np.isfinite(signed).sum(axis=1) >= 4
    out = np.full(len(palm), np.nan)
    if np.any(enough):
        out[enough] = np.nanmedian(signed[enough], axis=1)
    return out


def _palmar_sign(model: ArmHandModel) -> float:
    """+1 when the model's flexed fingers lie along (index - wrist) x (little - wrist), else -1.

    Every digit coordinate at half its upper limit: flexions at 45-50 degrees, abductions at a
    few degrees (they move the fingers within the palm plane's side, not across it)."""
    q = model.neutral_coordinates()
    digits = model.coordinates_in(*model.digit_groups)
    q[digits] = 0.5 * model.upper_limits[digits]
    names = list(PALM) + list(FINGER_POINTS)
    positions = model.marker_kinematics(q[None], model.default_scales(), model.default_offsets(),
                                        markers=names, with_jacobians=False).positions
    depth = _finger_depth(positions[:, :3], positions[:, 3:])[0]
    return 1.0 if depth > 0 else -1.0
