"""Robust losses rho(s) of a squared residual norm s = |r|^2 (pixels^2), with scale delta (px).

Besides rho and its derivative, each loss gives the factor g(s) = sqrt(rho(s) / s) of the
square-root form r~ = g(|r|^2) r, whose squared norm is exactly rho(|r|^2): least-squares solvers
that see r~ minimise exactly sum rho, one robust term per keypoint observation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np

from drakehand.base.options import check_choice

LossKind = Literal["huber", "cauchy", "none"]
LOSSES = get_args(LossKind)


@dataclass(frozen=True)
class RobustLoss:
    """Attributes:
        kind: "huber" (quadratic below delta, linear above), "cauchy", or "none" (rho(s) = s).
        scale_px: delta, in pixels.
    """

    kind: LossKind = "huber"
    scale_px: float = 10.0

    def __post_init__(self):
        check_choice("robust loss kind", self.kind, LossKind)
        if not self.scale_px > 0:
            raise ValueError(f"robust loss scale_px: expected > 0, got {self.scale_px}")

    def rho(self, s: np.ndarray) -> np.ndarray:
        """rho(s) and d rho / d s, elementwise."""
        d2 = self.scale_px**2
        if self.kind == "none":
            return s, np.ones_like(s)
        if self.kind == "huber":
            root = np.sqrt(np.maximum(s, d2))
            inside = s <= d2
            return np.where(inside, s, 2.0 * self.scale_px * root - d2), np.where(
                inside, 1.0, self.scale_px / root)
        return d2 * np.log1p(s / d2), 1.0 / (1.0 + s / d2)

    def sqrt_factor(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """g(s) = sqrt(rho(s) / s) and d g / d s (g(0) = 1, the quadratic limit)."""
        rho, drho = self.rho(s)
        tiny = s < 1e-12
        safe = np.where(tiny, 1.0, s)
        g = np.where(tiny, 1.0, np.sqrt(np.where(tiny, 1.0, rho) / safe))
        # d/ds sqrt(rho/s) = (drho * s - rho) / (2 s^2 g)
        dg = np.where(tiny, self._dg_at_zero(), (drho * safe - rho) / (2.0 * safe**2 * g))
        return g, dg

    def _dg_at_zero(self) -> float:
        if self.kind == "cauchy":  # rho = s - s^2 / (2 d2) + ...: g = 1 - s / (4 d2)
            return -1.0 / (4.0 * self.scale_px**2)
        return 0.0
