"""Synthetic detections: exact projections of the true markers made realistic (pixel noise,
confidences, occlusion, displaced and swapped labels, dropout, image borders)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from drakehand.camera import CameraRig
from drakehand.keypoints import Keypoints2D
from drakehand.model import ArmHandModel
from drakehand.synthetic.tasks import FINGERS


@dataclass(frozen=True)
class KeypointNoise:
    """How synthetic detections depart from the exact projections.

    Attributes:
        pixel_sigma: Gaussian pixel noise (px, per coordinate).
        confidence_mean, confidence_sd: confidence of a visible keypoint (clipped to [0.3, 0.99]).
        occluded_confidence: (low, high) uniform confidence of a keypoint hidden by the object.
        occluded_displacement_probability: chance an occluded keypoint is also misplaced.
        occluded_displacement_px: (low, high) size of that misplacement (px).
        finger_swap_probability: per camera and frame, two adjacent fingers swap labels.
        hand_swap_probability: per camera and frame, the detector labels each hand as the other
            (the whole hand, with high confidence): with two arms the hands' keypoints trade
            labels; with one, the detector returns the other hand (its mirror image through the
            thorax's sagittal plane).
        arm_swap_probability: two arms only: per camera and frame, every keypoint of one side
            takes the other side's label (a body detector's left-right confusion).
        dropout_probability: a keypoint is simply not detected.
    """

    pixel_sigma: float = 2.0
    confidence_mean: float = 0.85
    confidence_sd: float = 0.06
    occluded_confidence: tuple[float, float] = (0.05, 0.45)
    occluded_displacement_probability: float = 0.5
    occluded_displacement_px: tuple[float, float] = (10.0, 40.0)
    finger_swap_probability: float = 0.01
    hand_swap_probability: float = 0.01
    arm_swap_probability: float = 0.0
    dropout_probability: float = 0.01

    @classmethod
    def none(cls) -> "KeypointNoise":
        """Exact projections: no pixel noise, outliers, displacement or dropout; visible keypoints
        get confidence ``confidence_mean``, occluded ones still get a low confidence."""
        return cls(pixel_sigma=0.0, confidence_sd=0.0, occluded_displacement_probability=0.0,
                   finger_swap_probability=0.0, hand_swap_probability=0.0, arm_swap_probability=0.0,
                   dropout_probability=0.0)


def simulate_detections(rig: CameraRig, markers_W: np.ndarray, marker_names: Sequence[str],
                        occluded: np.ndarray, noise: KeypointNoise, rng, *, mirror_W: np.ndarray,
                        fps: float, base_names: Sequence[str] | None = None,
                        hands: Sequence[np.ndarray] = (), arms: Sequence[np.ndarray] = ()
                        ) -> tuple[Keypoints2D, np.ndarray, np.ndarray]:
    """Detections of ``markers_W`` (F, K, 3) by every camera.

    Args:
        occluded: (C, F, K) hidden by the object or the other arm.
        mirror_W: (F, K, 3) the mirror image (a one-arm model's other hand, used by hand swaps).
        base_names: (K,) the markers' one-arm names (default ``marker_names``).
        hands: per side, the indices (into K) of the hand detector's keypoints, in one order on
            every side (hand swaps: one side's trade labels with the other's, or with the mirror).
        arms: per side, the indices of all that side's keypoints, in one order (arm swaps).

    Returns:
        keypoints, clean_uv (C, F, K, 2) and the outlier mask (C, F, K).
    """
    C, (F, K) = len(rig), markers_W.shape[:2]
    clean = rig.project(markers_W)
    in_front = rig.in_front(markers_W)
    clean[~in_front] = np.nan
    uv = clean.copy()
    conf = np.clip(rng.normal(noise.confidence_mean, noise.confidence_sd, (C, F, K)), 0.3, 0.99)
    tips = np.array([n.endswith("_tip") for n in marker_names])
    conf[..., tips] = np.clip(conf[..., tips] - 0.05, 0.3, 0.99)
    low, high = noise.occluded_confidence
    conf = np.where(occluded, rng.uniform(low, high, (C, F, K)), conf)
    displaced = occluded & (rng.random((C, F, K)) < noise.occluded_displacement_probability)
    angle = rng.uniform(0, 2 * np.pi, (C, F, K))
    size = rng.uniform(*noise.occluded_displacement_px, (C, F, K))
    uv += displaced[..., None] * np.stack([np.cos(angle), np.sin(angle)], -1) * size[..., None]
    outlier = np.zeros((C, F, K), bool)
    hands = [np.asarray(h, int) for h in hands if len(h)]
    if noise.hand_swap_probability > 0 and len(hands) == 1:
        swap = rng.random((C, F)) < noise.hand_swap_probability
        other = rig.project(mirror_W[:, hands[0]])
        for c, f in zip(*np.nonzero(swap)):
            uv[c, f, hands[0]] = other[c, f]
            outlier[c, f, hands[0]] = True
    for probability, groups in ((noise.hand_swap_probability, hands), (noise.arm_swap_probability, arms)):
        if probability > 0 and len(groups) == 2:
            a, b = (np.asarray(g, int) for g in groups)
            swap = rng.random((C, F)) < probability
            for c, f in zip(*np.nonzero(swap)):
                uv[c, f, a], uv[c, f, b] = uv[c, f, b].copy(), uv[c, f, a].copy()
                conf[c, f, a], conf[c, f, b] = conf[c, f, b].copy(), conf[c, f, a].copy()
                outlier[c, f, np.r_[a, b]] = True
    if noise.finger_swap_probability > 0:
        fingers = _finger_chains(list(base_names or marker_names), hands or [np.arange(K)])
        swap = rng.random((C, F)) < noise.finger_swap_probability
        for c, f in zip(*np.nonzero(swap)):
            if not fingers:
                break
            ia, ib = fingers[rng.integers(len(fingers))]
            uv[c, f, ia], uv[c, f, ib] = uv[c, f, ib].copy(), uv[c, f, ia].copy()
            outlier[c, f, ia + ib] = True
    uv += rng.normal(scale=noise.pixel_sigma, size=uv.shape) if noise.pixel_sigma > 0 else 0.0
    w, h = np.array([c.image_size for c in rig.cameras]).T
    inside = (uv[..., 0] >= 0) & (uv[..., 0] <= w[:, None, None] - 1) & (uv[..., 1] >= 0) & (
        uv[..., 1] <= h[:, None, None] - 1)
    dropped = rng.random((C, F, K)) < noise.dropout_probability
    missing = ~inside | ~in_front | dropped | ~np.isfinite(uv).all(-1)
    conf[missing] = 0.0
    data = np.concatenate([uv, conf[..., None]], axis=-1)
    keypoints = Keypoints2D(data, rig.names, tuple(marker_names), fps)
    return keypoints, clean, outlier & ~missing


def _finger_chains(base_names: list[str], hands: Sequence[np.ndarray]) -> list[tuple[list, list]]:
    """Pairs of adjacent fingers of one hand, each as its (mcp, pip, dip, tip) indices."""
    joints = ("mcp", "pip", "dip", "tip")
    pairs = []
    for hand in hands:
        index = {base_names[i]: int(i) for i in hand}
        for a, b in zip(FINGERS[:-1], FINGERS[1:]):
            if all(f"{x}_{j}" in index for x in (a, b) for j in joints):
                pairs.append(([index[f"{a}_{j}"] for j in joints], [index[f"{b}_{j}"] for j in joints]))
    return pairs


def mirror_through_thorax(model: ArmHandModel, q: np.ndarray, points_W: np.ndarray) -> np.ndarray:
    """Reflect points (F, K, 3) through the thorax's sagittal plane (its x-z plane)."""
    i = model.coordinate_index(["thorax_tx", "thorax_ty", "thorax_tz"])
    origin = q[:, i]
    rz = q[:, model.coordinate_index("thorax_rz")]
    normal = np.stack([-np.sin(rz), np.cos(rz), np.zeros_like(rz)], axis=1)  # thorax y, yaw only
    d = np.einsum("fki,fi->fk", points_W - origin[:, None], normal)
    return points_W - 2 * d[..., None] * normal[:, None]
