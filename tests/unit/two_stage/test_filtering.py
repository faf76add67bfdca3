"""Median filter, gap filling and low-pass on hand-made signals."""

import numpy as np
import pytest

from drakehand.two_stage.filtering import (
    FilterConfig,
    fill_gaps,
    filter_trajectories,
    lowpass,
    median_filter_nan,
)


def test_median_removes_a_spike_and_keeps_a_ramp():
    x = np.arange(20.0)[:, None, None] * np.ones((1, 2, 3))
    x[10, 0, 0] = 500.0
    y = median_filter_nan(x, 5)
    assert y[10, 0, 0] == 11.0  # median of 8, 9, 500, 11, 12
    np.testing.assert_allclose(y[2:-2, 1], x[2:-2, 1])  # a ramp is its own median


def test_gaps_short_filled_long_kept_edges_kept():
    x = np.arange(30.0)[:, None, None] * np.ones((1, 1, 3))
    x[5:8] = np.nan  # 3 frames: filled
    x[15:27] = np.nan  # 12 frames: kept
    x[0] = np.nan  # leading edge: kept
    y = fill_gaps(x, max_gap=10)
    np.testing.assert_allclose(y[5:8, 0, 0], [5, 6, 7])
    assert np.isnan(y[15:27]).all() and np.isnan(y[0]).all()


def test_lowpass_attenuates_high_frequency():
    fps = 30.0
    t = np.arange(300) / fps
    slow, fast = np.sin(2 * np.pi * 0.5 * t), 0.5 * np.sin(2 * np.pi * 10 * t)
    x = (slow + fast)[:, None, None] * np.ones((1, 1, 3))
    y = lowpass(x, fps, 3.0)
    assert np.abs(y[30:-30, 0, 0] - slow[30:-30]).max() < 0.02
    with pytest.raises(ValueError, match="Nyquist"):
        lowpass(x, fps, 20.0)


def test_config_validation_and_pipeline_order():
    with pytest.raises(ValueError, match="median_window: expected an odd number"):
        FilterConfig(median_window=4)
    # A spike beside a gap: the median comes first (frame 3 -> median(0, 10) = 5), then the gap is
    # filled between its neighbours (2.5); gap filling first would give 5 and 5.
    x = np.zeros((10, 1, 3))
    x[3] = 10.0
    x[4] = np.nan
    y = filter_trajectories(x, 30.0, FilterConfig(median_window=3, max_gap_frames=2))
    np.testing.assert_allclose(y[:, 0, 0], [0, 0, 0, 5, 2.5, 0, 0, 0, 0, 0])
