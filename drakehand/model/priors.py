"""What both methods assume of a participant before any keypoint: one record, read by the two-stage
and the end-to-end configs alike (``TwoStageConfig.priors``, ``EndToEndConfig.priors``, by default
the same object, :data:`PARTICIPANT_PRIORS`).

The spreads are where a participant's keypoints sit around the model's markers
(``drakehand.model.keypoint_placement``); the scale and ratio standard deviations how far a
participant's segments are from the model's and from each other (``drakehand.model.anthropometry``).
The two-stage method reads the offset spreads for its standard deviations and the ratio priors for
its scaling; the end-to-end method reads all of them for its standard deviations and the ratio
priors for its objective. How strongly each objective pulls towards them is a weight of that
method's own config, in that objective's units.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

from drakehand.model.anthropometry import RATIO_PRIORS
from drakehand.model.keypoint_placement import TIP_ACROSS_SPREAD_M


@dataclass(frozen=True)
class ParticipantPriors:
    """Attributes:
        offset_sd_m: a marker offset's spread per component (m): 3 mm, where the skin point over a
            joint lies around its centre.
        tip_across_sd_m: a fingertip marker's spread across the finger's axis (m): 1 mm (where
            detectors put fingertip keypoints, ``drakehand.model.keypoint_placement``; the
            synthetic participants' spread too).
        scale_sd: the scales' standard deviation around 1: 8 % (adult heights 1.45-2.00 m around
            the model's 1.69 m read as +-2 sd); read by the end-to-end standard deviations.
        ratio_sd: "group/group" -> standard deviation of the ratio of the two groups' scales around
            1 (``drakehand.model.anthropometry.RATIO_PRIORS``; checked by ``ratio_prior_rows``); {}
            for none.
    """

    offset_sd_m: float = 0.003
    tip_across_sd_m: float = TIP_ACROSS_SPREAD_M
    scale_sd: float = 0.08
    ratio_sd: Mapping[str, float] = field(default_factory=lambda: dict(RATIO_PRIORS))

    def __post_init__(self):
        for name in ("offset_sd_m", "tip_across_sd_m"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name}: expected >= 0, got {getattr(self, name)}")
        if not self.scale_sd > 0:
            raise ValueError(f"scale_sd: expected > 0, got {self.scale_sd}")


#: The default priors, the one object both methods' configs hold unless given others.
PARTICIPANT_PRIORS = ParticipantPriors()
