"""Cameras that were not synchronised: whole-frame time offsets from the keypoints alone, and
keypoints resampled onto the recording's frames.

Convention: a camera's time offset d (frames) means its frame f shows the scene at recording frame
f + d; a camera 3 frames late (its images lag the scene) has d = -3. The recording's clock is the
cameras' majority: the offsets' median is 0.

Whole frames (:func:`coarse_time_offsets`): for every pair of cameras (a, b) and shift s within
+-max_frames, the median Sampson distance (px) of the pairs (a's frame f, b's frame f + s) of a
keypoint seen by both, through the calibration's epipolar geometry. A moving keypoint leaves its
epipolar line unless the frames show the same instant, so each pair's best shift is d_a - d_b; the
offsets are the whole frames that make the pairs' costs at d_a - d_b least (:func:`coarse_time_offsets`).
"""

from __future__ import annotations

import numpy as np

from drakehand.camera import CameraRig
from drakehand.keypoints import Keypoints2D

MIN_PAIRS = 50  # observations a pair of cameras needs at a shift for it to be judged
SAMPLED_FRAMES = 60
#: An offset within this of a whole frame is taken as that frame (frames): resampling a camera's
#: keypoints for less moves them by under 0.1 frame and loses the frames next to each of its gaps
#: (on 8 synchronised cameras, resampling every camera by its estimate, 0.01-0.03 frames, raised
#: the end-to-end error by 0.05 deg).
SUBFRAME_MIN = 0.1  # frames of a camera a pair's costs read at most (the median needs few)


def _essential(rig: CameraRig, a: int, b: int) -> np.ndarray:
    """(3, 3) E with x_b^T E x_a = 0 for normalised image points of cameras a and b."""
    A, B = rig[a], rig[b]
    R = B.R_CW @ A.R_CW.T
    t = B.p_CW - R @ A.p_CW
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    return tx @ R


def normalised_points(rig: CameraRig, keypoints: Keypoints2D, min_confidence: float = 0.25
                      ) -> tuple[np.ndarray, np.ndarray]:
    """(C, F, K, 3) homogeneous normalised image points of the keypoints and (C, F, K) True where
    observed at ``min_confidence``."""
    xy = np.concatenate([rig.undistort(keypoints.uv), np.ones(keypoints.uv.shape[:-1] + (1,))], axis=-1)
    return xy, keypoints.observed(min_confidence) & np.isfinite(xy).all(axis=-1)


def pair_shift_costs(rig: CameraRig, xy: np.ndarray, seen: np.ndarray, a: int, b: int, max_frames: int,
                     max_sampled: int = SAMPLED_FRAMES) -> np.ndarray:
    """(2 max_frames + 1,) the median Sampson distance (px) between camera a's frame f and camera b's
    frame f + s for s = -max_frames..max_frames (NaN where fewer than ``MIN_PAIRS`` observations
    pair up), over at most ``max_sampled`` evenly spaced frames f of a's; xy, seen:
    :func:`normalised_points`'."""
    E = _essential(rig, a, b)
    focal = 0.5 * (rig[a].K[0, 0] + rig[b].K[0, 0])
    F = xy.shape[1]
    shifts = np.arange(-max_frames, max_frames + 1)
    fa = np.arange(F)
    fa = fa[::max(1, int(np.ceil(F / max_sampled)))]
    fb = fa[:, None] + shifts[None, :]  # (n, S)
    inside = (fb >= 0) & (fb < F)
    fb = np.clip(fb, 0, F - 1)
    lines = xy[a, fa] @ E.T  # (n, K, 3): a's epipolar lines in b
    back = xy[b] @ E  # (F, K, 3): b's lines in a
    xb = xy[b][fb]  # (n, S, K, 3)
    numerator = np.abs(np.einsum("nskc,nkc->nsk", xb, lines))
    back_b = back[fb]
    denominator = np.sqrt(lines[:, None, :, 0] ** 2 + lines[:, None, :, 1] ** 2 + back_b[..., 0] ** 2
                          + back_b[..., 1] ** 2)
    both = seen[a, fa][:, None, :] & seen[b][fb] & inside[..., None]
    distance = np.where(both, focal * numerator / np.maximum(denominator, 1e-12), np.inf)
    counts = both.sum(axis=(0, 2))
    ordered = np.sort(np.moveaxis(distance, 1, 0).reshape(len(shifts), -1), axis=1)  # (unobserved last)
    middle = np.take_along_axis(ordered, np.maximum(counts - 1, 0)[:, None] // 2, axis=1)[:, 0]
    upper = np.take_along_axis(ordered, (counts // 2)[:, None], axis=1)[:, 0] if ordered.shape[1] else middle
    return np.where(counts >= MIN_PAIRS, 0.5 * (middle + upper), np.nan)


def coarse_time_offsets(rig: CameraRig, keypoints: Keypoints2D, max_frames: int = 30,
                        min_confidence: float = 0.25, min_gain: float = 0.1) -> np.ndarray:
    """(C,) whole-frame time offsets of the cameras (module docstring), median 0.

    Each pair's costs are divided by their median over the shifts; the offsets minimise the sum of
    the pairs' costs at d_a - d_b, one camera at a time from all zeros, a camera moving only where
    that lowers its pairs' sum by more than ``min_gain`` of it (a camera whose calibration is off
    has flat, noisy costs: it stays on the others' clock rather than following their noise)."""
    C = len(rig)
    max_frames = int(min(max_frames, max(keypoints.n_frames // 3, 0)))
    xy, seen = normalised_points(rig, keypoints, min_confidence)
    costs = np.full((C, C, 2 * max_frames + 1), np.nan)  # costs[a, b, s]: a's frame f with b's f + s
    for a in range(C):
        for b in range(a + 1, C):
            pair = pair_shift_costs(rig, xy, seen, a, b, max_frames)
            if np.isfinite(pair).sum() >= 3:
                pair = pair / np.nanmedian(pair)
                costs[a, b], costs[b, a] = pair, pair[::-1]
    shifts = np.arange(-max_frames, max_frames + 1)
    d = np.zeros(C, int)

    def total(c: int, value: int) -> float:
        s = value - d + max_frames  # (the pair (c, b) at shift d_c - d_b)
        inside = (s >= 0) & (s <= 2 * max_frames)
        picked = costs[c, np.flatnonzero(inside), s[inside]]
        picked = picked[np.isfinite(picked)]
        return float(picked.sum()) if picked.size else np.nan

    for _ in range(3):  # (passes over the cameras: a few settle it)
        changed = False
        for c in range(C):
            values = [total(c, v) for v in shifts]
            if not np.isfinite(values).any():
                continue
            best = int(shifts[np.nanargmin(values)])
            now = total(c, int(d[c]))
            if best != d[c] and np.isfinite(now) and values[best + max_frames] < (1.0 - min_gain) * now:
                d[c], changed = best, True
        if not changed:
            break
    return (d - int(np.round(np.median(d)))).astype(int)


def body_time_shifts(rig: CameraRig, points_W: np.ndarray, keypoints: Keypoints2D, max_frames: int = 30,
                     min_confidence: float = 0.25, max_sampled: int = SAMPLED_FRAMES) -> tuple[np.ndarray, np.ndarray]:
    """Per camera the whole-frame shift s that best matches its keypoints of frame f with a body's
    keypoints (F, K, 3, m) at frame f + s (the time offset it looks to have), and the ratio of its
    median reprojection error there to the one at s = 0 ((C,) each; 0 and 1 where it sees too little);
    over at most ``max_sampled`` evenly spaced frames."""
    C, F = keypoints.n_cameras, keypoints.n_frames
    max_frames = int(min(max_frames, max(F // 3, 0)))
    shifts = np.arange(-max_frames, max_frames + 1)
    frames = np.arange(F)[::max(1, int(np.ceil(F / max_sampled)))]
    target = frames[:, None] + shifts[None, :]  # (n, S)
    inside = (target >= 0) & (target < F)
    target = np.clip(target, 0, F - 1)
    body = rig.project(points_W)  # (C, F, K, 2)
    seen = keypoints.observed(min_confidence)
    best, ratio = np.zeros(C, int), np.ones(C)
    for c in range(C):
        error = np.linalg.norm(body[c][target] - keypoints.uv[c, frames][:, None], axis=-1)  # (n, S, K)
        used = seen[c, frames][:, None, :] & inside[..., None] & np.isfinite(error)
        counts = used.sum(axis=(0, 2))
        ordered = np.sort(np.moveaxis(np.where(used, error, np.inf), 1, 0).reshape(len(shifts), -1), axis=1)
        medians = np.take_along_axis(ordered, (np.maximum(counts - 1, 0) // 2)[:, None], axis=1)[:, 0]
        medians = np.where(counts >= MIN_PAIRS, medians, np.nan)
        zero = medians[max_frames]
        if np.isfinite(medians).any() and np.isfinite(zero) and zero > 0:
            i = int(np.nanargmin(medians))
            best[c], ratio[c] = shifts[i], medians[i] / zero
    return best, ratio


def snapped(offsets: np.ndarray, tolerance: float = SUBFRAME_MIN) -> np.ndarray:
    """Offsets (frames) within ``tolerance`` of a whole frame set to it."""
    offsets = np.asarray(offsets, float)
    whole = np.round(offsets)
    return np.where(np.abs(offsets - whole) < tolerance, whole, offsets)


def shifted(keypoints: Keypoints2D, offsets: np.ndarray) -> Keypoints2D:
    """The keypoints on the recording's frames: camera c's at recording frame g are its own at frame
    g - offsets[c] (frames; fractional offsets interpolate its keypoints linearly between the two
    frames around, both observed, the confidence the smaller). Frames a camera lacks after the shift
    are missing (NaN, confidence 0), never filled."""
    offsets = np.asarray(offsets, float)
    C, F = keypoints.n_cameras, keypoints.n_frames
    if offsets.shape != (C,) or not np.isfinite(offsets).all():
        raise ValueError(f"time offsets: expected {C} finite values (frames), got {offsets.tolist()}")
    data = np.full(keypoints.data.shape, np.nan)
    data[..., 2] = 0.0
    frames = np.arange(F)
    for c, d in enumerate(offsets):
        if d == 0:
            data[c] = keypoints.data[c]
            continue
        t = frames - d
        lo = np.floor(t).astype(int)
        s = (t - lo)[:, None, None]
        exact = np.isclose(s[:, 0, 0], 0.0, atol=1e-9)
        hi = np.where(exact, lo, lo + 1)
        inside = (lo >= 0) & (hi <= F - 1)
        g = frames[inside]
        a, b = keypoints.data[c, lo[inside]], keypoints.data[c, hi[inside]]
        w = s[inside]
        seen = (a[..., 2] > 0) & (b[..., 2] > 0) & np.isfinite(a[..., :2]).all(-1) & np.isfinite(b[..., :2]).all(-1)
        uv = (1.0 - w) * a[..., :2] + w * b[..., :2]
        data[c, g, :, :2] = np.where(seen[..., None], uv, np.nan)
        data[c, g, :, 2] = np.where(seen, np.minimum(a[..., 2], b[..., 2]), 0.0)
    return Keypoints2D(data, keypoints.camera_names, keypoints.keypoint_names, keypoints.fps)
