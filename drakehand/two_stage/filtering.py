"""Temporal filtering of triangulated marker trajectories: median filter, gap filling, low-pass."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import butter, sosfiltfilt

from drakehand.nan_median import nanmedian


@dataclass(frozen=True)
class FilterConfig:
    """Attributes:
        median_window: frames of the centred median filter (odd; 1 = off; the reference study: 5).
        max_gap_frames: gaps up to this many frames are linearly interpolated; longer stay missing.
        lowpass_hz: optional zero-phase 4th-order Butterworth cut-off (None = off).
    """

    median_window: int = 5
    max_gap_frames: int = 10
    lowpass_hz: float | None = None

    def __post_init__(self):
        if self.median_window < 1 or self.median_window % 2 == 0:
            raise ValueError(f"median_window: expected an odd number >= 1, got {self.median_window}")
        if self.max_gap_frames < 0:
            raise ValueError(f"max_gap_frames: expected >= 0, got {self.max_gap_frames}")
        if self.lowpass_hz is not None and self.lowpass_hz <= 0:
            raise ValueError(f"lowpass_hz: expected > 0 or None, got {self.lowpass_hz}")


def filter_trajectories(points: np.ndarray, fps: float, config: FilterConfig = FilterConfig()
                        ) -> np.ndarray:
    """Filter (F, K, 3) trajectories (NaN = missing): median filter, then gap filling, then the
    optional low-pass on each run of consecutive valid frames. Returns a new (F, K, 3) array."""
    points = np.asarray(points, float)
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"points: expected shape (n_frames, n_keypoints, 3), got {points.shape}")
    out = median_filter_nan(points, config.median_window)
    out = fill_gaps(out, config.max_gap_frames)
    if config.lowpass_hz is not None:
        out = lowpass(out, fps, config.lowpass_hz)
    return out


def median_filter_nan(x: np.ndarray, window: int) -> np.ndarray:
    """Centred median over ``window`` frames along axis 0, ignoring NaN (a frame missing in the
    input stays missing; edges use the frames available)."""
    if window == 1:
        return x.copy()
    half = window // 2
    F = x.shape[0]
    padded = np.concatenate([np.full((half,) + x.shape[1:], np.nan), x,
                             np.full((half,) + x.shape[1:], np.nan)])
    stack = np.stack([padded[i:i + F] for i in range(window)])
    out = nanmedian(stack, axis=0)  # (NaN where a window has no number)
    out[np.isnan(x)] = np.nan
    return out


def fill_gaps(x: np.ndarray, max_gap: int) -> np.ndarray:
    """Linearly interpolate interior NaN runs of at most ``max_gap`` frames along axis 0."""
    out = x.copy()
    if max_gap == 0:
        return out
    flat = out.reshape(x.shape[0], -1)
    frames = np.arange(x.shape[0])
    for j in range(flat.shape[1]):
        column = flat[:, j]
        missing = np.isnan(column)
        if not missing.any() or missing.all():
            continue
        valid = frames[~missing]
        starts = np.nonzero(missing & ~np.r_[False, missing[:-1]])[0]
        ends = np.nonzero(missing & ~np.r_[missing[1:], False])[0]
        for s, e in zip(starts, ends):
            if s == 0 or e == len(column) - 1 or e - s + 1 > max_gap:
                continue
            column[s:e + 1] = np.interp(frames[s:e + 1], valid, column[~missing])
    return out


def lowpass(x: np.ndarray, fps: float, cutoff_hz: float, order: int = 4) -> np.ndarray:
    """Zero-phase Butterworth low-pass along axis 0 on each run of valid frames long enough."""
    if not cutoff_hz < fps / 2:
        raise ValueError(f"lowpass_hz: expected below the Nyquist frequency {fps / 2} Hz, got {cutoff_hz}")
    sos = butter(order, cutoff_hz, fs=fps, output="sos")
    min_length = 3 * (2 * len(sos) + 1)
    out = x.copy()
    flat = out.reshape(x.shape[0], -1)
    for j in range(flat.shape[1]):
        column = flat[:, j]
        valid = np.isfinite(column)
        edges = np.diff(np.r_[0, valid.astype(int), 0])
        for s, e in zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]):
            if e - s > min_length:
                column[s:e] = sosfiltfilt(sos, column[s:e])
    return out
