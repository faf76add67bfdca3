"""What adult proportions say about a participant's segment scales.

The model's segment lengths are those of an average adult (the parameter table's sources: Winter,
Biomechanics and Motor Control of Human Movement, 4th ed. 2009, Table 4.1, for upper arm 0.186 H,
forearm 0.146 H and hand 0.108 H; Buryanov & Kotiuk, Int J Morphol 28:755-758, 2010, for the
phalanges). Segments of one person scale together far more than they scale apart, so a scale far
from its neighbour's is more likely a fitting artefact (noisy detections lengthening short finger
bones, a wrong keypoint convention) than anatomy. :data:`RATIO_PRIORS` states that as a prior on
the ratio of two groups' scales: s_a / s_b ~ 1 with a standard deviation of 5 %, deliberately
looser than the few per cent by which adult proportions vary, so it decides only what the data
leave open.

:func:`dip_pip_pairs` names the joints of the DIP-PIP coupling (in the fingers, DIP flexion about
:data:`DIP_PIP_RATIO` of PIP flexion: Rijpkema & Girard 1991; Hahn et al. 1995).

:data:`ADULT_LENGTHS_M` gives the range of bone lengths an adult's fit may have, for checks: the
fractions of height above over heights 1.45-2.00 m, phalanges in proportion to the hand.
"""

from __future__ import annotations

import re
from typing import Mapping

import numpy as np

from drakehand.model.arm_hand import ArmHandModel

RATIO_PRIORS: Mapping[str, float] = {"fingers/hand": 0.05, "forearm/upper_arm": 0.05}
DIP_PIP_RATIO = 2.0 / 3.0
ADULT_HEIGHT_M = (1.45, 2.00)
# The height the model's default lengths belong to: humerus 0.315 m = 0.186 H, forearm 0.245 m =
# 0.146 H, hand (wrist to middle fingertip) 0.18 m = 0.108 H give 1.67-1.69 m.
MODEL_HEIGHT_M = 1.69


def ratio_prior_rows(model: ArmHandModel, priors: Mapping[str, float]) -> tuple[np.ndarray, np.ndarray]:
    """The ratio priors as linear residuals on the scales, A s - b (b = 0): the row of "a/b" with
    standard deviation sd is (s_a - s_b) / sd, the ratio's deviation from 1 linearised at s = 1.

    Keys name one-arm scale groups ("forearm/upper_arm") or the model's own: on the two-arm model
    a prior holds on each side ("forearm_r/upper_arm_r", "forearm_l/upper_arm_l"), once where both
    groups are shared ("fingers/hand").

    Returns:
        A: (n_rows, n_scale_groups);  b: (n_rows,) zeros.

    Raises:
        ValueError: for a key that is not "group/group" of the model's scale groups, or sd <= 0.
    """
    groups = list(model.scale_group_names)
    rows: dict[tuple[int, int], float] = {}
    for key, sd in priors.items():
        parts = key.split("/")
        if len(parts) != 2 or parts[0] == parts[1]:
            raise ValueError(f"ratio prior '{key}': expected 'group/group' of two of {groups}")
        if not sd > 0:
            raise ValueError(f"ratio prior '{key}': expected a standard deviation > 0, got {sd}")
        for side in model.sides:
            try:
                a, b = (p if p in groups else model.scale_group_name(side, p) for p in parts)
            except ValueError:
                raise ValueError(f"ratio prior '{key}': expected 'group/group' of two of {groups}"
                                 ) from None
            rows.setdefault((groups.index(a), groups.index(b)), float(sd))
    A = np.zeros((len(rows), len(groups)))
    for row, ((a, b), sd) in enumerate(rows.items()):
        A[row, a], A[row, b] = 1.0 / sd, -1.0 / sd
    return A, np.zeros(len(rows))


def adult_scale_range() -> tuple[float, float]:
    """(low, high) scale of any segment group in an adult of 1.45-2.00 m (the model: 1.69 m)."""
    low, high = ADULT_HEIGHT_M
    return low / MODEL_HEIGHT_M, high / MODEL_HEIGHT_M


def adult_length_range(model: ArmHandModel, group: str, length_m: float) -> tuple[float, float]:
    """(low, high) metres a bone of ``length_m`` at the model's default scale may have in an adult:
    the model's lengths belong to a :data:`MODEL_HEIGHT_M` adult, scaled to 1.45-2.00 m."""
    if group not in model.scale_group_names:
        raise ValueError(f"unknown scale group '{group}'")
    low, high = ADULT_HEIGHT_M
    return length_m * low / MODEL_HEIGHT_M, length_m * high / MODEL_HEIGHT_M


def dip_pip_pairs(model: ArmHandModel) -> tuple[np.ndarray, np.ndarray]:
    """(DIP columns, PIP columns) of the model's coordinates, one pair per digit with a middle
    phalanx (the fingers, not the thumb): the joint of each distal phalanx whose parent is a middle
    phalanx (segment ``<digit>_middle`` of the parameter table, ``_r`` / ``_l`` after it in the
    two-arm model's) and that middle phalanx's joint."""
    segments = {s.name: s for s in model.table.segments}
    names = model.coordinate_names
    middle = re.compile(r".+_middle(_[rl])?" if model.table.side == "both" else r".+_middle")
    pairs = [(s.joints[-1], segments[s.parent].joints[-1]) for s in model.table.segments
             if s.joints and middle.fullmatch(s.parent) and s.parent in segments and segments[s.parent].joints]
    pairs = [(dip, pip) for dip, pip in pairs if dip in names and pip in names]
    return (np.array([names.index(d) for d, _ in pairs], int), np.array([names.index(p) for _, p in pairs], int))
